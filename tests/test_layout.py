"""The layout the README describes: the release's modules on top, no import cycles, one flag helper."""

import ast
import importlib
import os
import re

import pytest

import initialize
from conftest import ROOT
from kpcnlib.errors import KpcnError

RELEASE_MODULES = {"initialize", "utilities", "model", "denoiser", "weighted_average"}
PACKAGES = ("kpcnlib", "renderer", "converters", "reports", "benchmarks", "baselines")
# The machinery beside the release's files: every module of kpcnlib/ (its __init__.py lists them).
MACHINERY = tuple(sorted(n[:-3] for n in os.listdir(os.path.join(ROOT, "kpcnlib"))
                         if n.endswith(".py") and n != "__init__.py"))
COMMAND_MODULES = ["denoiser", "demo", "renderer.render", "renderer.dataset", "renderer.refine", "renderer.contact_sheet",
                   "converters.convert", "reports.compare", "reports.stability", "reports.plot_training", "reports.experiments",
                   "reports.unsplit", "reports.kernels", "reports.convergence", "reports.exposure_rules", "reports.ship",
                   "benchmarks.benchmark_network", "benchmarks.benchmark_renderer", "benchmarks.benchmark_training",
                   "benchmarks.benchmark_evaluation"]
TAKES_ARGUMENTS = {"renderer.contact_sheet", "converters.convert"}   # their files; every other command none


def project_modules() -> dict[str, str]:
    """module name -> file, for the top level and the packages."""
    modules = {n[:-3]: os.path.join(ROOT, n) for n in os.listdir(ROOT) if n.endswith(".py")}
    for package in PACKAGES:
        for name in os.listdir(os.path.join(ROOT, package)):
            if name.endswith(".py"):
                stem = name[:-3]
                modules[package if stem == "__init__" else f"{package}.{stem}"] = os.path.join(ROOT, package, name)
    return modules


def imports_of(path: str, modules: dict[str, str], module_level_only: bool = False) -> set[str]:
    """Project modules imported in a file: anywhere, lazy imports inside functions included, or only
    by the statements at module level."""
    tree = ast.parse(open(path).read())
    found = set()
    for node in tree.body if module_level_only else ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from package import module` depends on the module (the package is its parent)
            names = [f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in modules else node.module
                     for alias in node.names]
        else:
            continue
        found |= {name for name in names if name in modules}
    return found


def test_top_level_holds_the_release_modules_and_at_most_three_others():
    top = {n[:-3] for n in os.listdir(ROOT) if n.endswith(".py")}
    assert RELEASE_MODULES <= top
    assert len(top) <= 8, sorted(top)


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of a module graph {module: modules it imports}, each as a path that ends
    where it starts (a depth-first search)."""
    cycles, done = [], set()

    def visit(node, stack):
        for child in sorted(graph[node]):
            if child in stack:
                cycles.append(stack[stack.index(child):] + [child])
            elif child not in done:
                visit(child, stack + [child])
        done.add(node)

    for name in sorted(graph):
        if name not in done:
            visit(name, [name])
    return cycles


def test_no_module_imports_a_module_that_imports_it_back():
    modules = project_modules()
    graph = {name: imports_of(path, modules) - {name} for name, path in modules.items()}
    assert not import_cycles(graph), import_cycles(graph)


def test_the_machinery_modules_are_the_package_index_and_each_has_its_all():
    import kpcnlib

    indexed = set(re.findall(r"^\| `(\w+)` \|", kpcnlib.__doc__, re.M))
    assert indexed == set(MACHINERY) and {"errors", "exr", "tiling", "export"} <= indexed   # the index is whole
    for name in MACHINERY:
        module = importlib.import_module(f"kpcnlib.{name}")
        assert module.__all__ and all(hasattr(module, n) for n in module.__all__), name
    for name in ("utilities", "denoiser", "metrics"):
        module = importlib.import_module(name)
        assert all(hasattr(module, n) for n in module.__all__), name


def test_the_release_files_hold_the_release_not_the_machinery():
    # what moved out of utilities.py and denoiser.py is not defined there again
    defined = {name: {node.name for node in ast.parse(open(os.path.join(ROOT, f"{name}.py")).read()).body
                      if isinstance(node, (ast.FunctionDef, ast.ClassDef))} for name in ("utilities", "denoiser")}
    moved = {"atomic_output", "read_buffers", "write_buffers", "BufferBands", "band_writer", "check_scanline_chunks",
             "KpcnError", "expose", "exposure_for", "denoise_image", "export_saved_model", "patch_errors", "validate",
             "make_strategy", "resolve_inputs", "file_digest"}
    assert not (defined["utilities"] | defined["denoiser"]) & moved
    assert {"CalcGrad", "ApplyAlbedo", "ConvertExrToTensor", "GenerateTrainingData", "AddDataExr", "InputExr",
            "make_network_inputs"} <= defined["utilities"]
    assert {"Trainer", "train", "load_model", "evaluate", "evaluate_frames", "main"} <= defined["denoiser"]


def function_level_imports(path: str) -> list[tuple[int, str]]:
    """(line, text) of every import inside a function or a block of a file that gives no reason: no
    comment on its line or the line above. A command's prologue (under `if __name__ ==
    "__main__":`) is the one block at module level that may import."""
    lines = open(path).read().split("\n")
    tree = ast.parse("\n".join(lines))
    top = {id(node) for node in tree.body}
    for block in tree.body:   # the command prologue
        if isinstance(block, ast.If) and "__main__" in ast.unparse(block.test):
            top |= {id(node) for node in ast.walk(block)}
    silent = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
            here, above = lines[node.lineno - 1], lines[node.lineno - 2]
            if "#" not in here and "#" not in above:
                silent.append((node.lineno, here.strip()))
    return silent


def test_no_import_inside_a_function_without_a_stated_reason(tmp_path):
    modules = project_modules()
    silent = {name: found for name, path in modules.items() if (found := function_level_imports(path))}
    assert not silent, silent
    fake = tmp_path / "fake.py"
    fake.write_text("def f():\n    import json\n\n\ndef g():\n    import os  # start-up time\n")
    assert function_level_imports(str(fake)) == [(2, "import json")]


def environment_changes_at_import(path: str) -> list[int]:
    """Lines of module-level statements (outside `if __name__ == "__main__":`) that change os.environ."""
    tree = ast.parse(open(path).read())
    changes = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) or (
                isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)):
            continue
        if "os.environ[" in ast.unparse(node) or "os.environ.setdefault" in ast.unparse(node):
            changes.append(node.lineno)
    return changes


def test_no_library_module_changes_the_environment_on_import(tmp_path):
    modules = project_modules()
    assert not {name: found for name, path in modules.items() if (found := environment_changes_at_import(path))}
    fake = tmp_path / "fake.py"
    fake.write_text('import os\nos.environ.setdefault("A", "1")\nif __name__ == "__main__":\n    os.environ["B"] = "2"\n')
    assert environment_changes_at_import(str(fake)) == [2]


def unread_flags(flag_names, sources: dict[str, str]) -> list[str]:
    """The flags no source reads: no `.name` attribute and no "name" key outside the flag's own
    definition (a define/flag call naming it) and its Config field declaration."""
    unread = []
    for name in flag_names:
        definition = re.compile(rf'^\s*(_define|\w+\.flag)\(\s*"\w+",\s*"{name}"|^    {name}: ', re.M)
        use = re.compile(rf'\.{name}\b|["\']{name}["\']')
        if not any(use.search(definition.sub("", text)) for text in sources.values()):
            unread.append(name)
    return unread


def test_every_flag_of_every_command_is_read_somewhere():
    sources = {name: "\n".join(line for line in open(path).read().split("\n")
                               if not re.match(r'\s*(_define|\w+\.flag)\(', line))
               for name, path in project_modules().items()}
    for module_name in COMMAND_MODULES:
        module = importlib.import_module(module_name)
        command = module.DENOISER if module_name == "denoiser" else module.COMMAND
        names = [name for name in command.flags if name not in ("help", "?") and len(name) > 1]
        assert not unread_flags(names, sources), (module_name, unread_flags(names, sources))
    # the check finds a flag that is defined and declared but never read
    fake = {"fake": '_define("boolean", "saveImages", False, "Save debug images.")\nclass C:\n    saveImages: bool\n'}
    assert unread_flags(["saveImages"], fake) == ["saveImages"]
    assert unread_flags(["saveImages"], fake | {"user": "if config.saveImages:\n    pass\n"}) == []


def test_the_cycle_check_finds_a_lazy_cycle(tmp_path):
    # the check must see imports inside functions, which is how the old render <-> scenes loop hid
    a, b, c = (tmp_path / f"{n}.py" for n in "abc")
    a.write_text("def f():\n    import b\n")
    b.write_text("import a\nimport c\n")
    c.write_text("import os\n")
    modules = {"a": str(a), "b": str(b), "c": str(c)}
    assert imports_of(str(a), modules) == {"b"}
    graph = {name: imports_of(path, modules) for name, path in modules.items()}
    assert import_cycles(graph) == [["a", "b", "a"]]
    assert import_cycles(graph | {"b": {"c"}}) == []
    assert import_cycles({"x": {"y"}, "y": {"z"}, "z": {"x"}}) == [["x", "y", "z", "x"]]


@pytest.mark.parametrize("name", COMMAND_MODULES)
def test_every_command_answers_help_from_the_one_helper(name, capsys):
    module = importlib.import_module(name)
    command = module.DENOISER if name == "denoiser" else module.COMMAND
    assert isinstance(command, initialize.Command)
    assert command.run(module.main, [command.program, "--help"]) == 0
    out = capsys.readouterr().out
    assert "flags:" in out and "--[no]help" in out
    assert "(default:" in out


def test_command_modules_lists_every_command():
    declared = {name for name, path in project_modules().items()
                if re.search(r"^(COMMAND|DENOISER) = Command\(", open(path).read(), re.M)}
    assert declared == set(COMMAND_MODULES) - {"denoiser"} | {"initialize"}


@pytest.mark.parametrize("name", COMMAND_MODULES)
def test_a_stray_argument_is_one_line_and_status_2_unless_the_command_takes_files(name, capsys):
    module = importlib.import_module(name)
    command = module.DENOISER if name == "denoiser" else module.COMMAND
    assert command.takes_arguments == (name in TAKES_ARGUMENTS)
    if command.takes_arguments:
        return
    ran = []
    assert command.run(lambda c, a: ran.append(a), [command.program, "--nohelp", "false"]) == 2
    err = capsys.readouterr().err
    assert err == f"{command.program}: unexpected arguments ['false'] (every option is a --flag; a boolean is --name " \
                  "or --noname)\n" and not ran


# the commands that never load TensorFlow (Command(..., tensorflow=False)): no --verbose
WITHOUT_TENSORFLOW = {"renderer.render", "renderer.dataset", "renderer.refine", "renderer.contact_sheet",
                      "converters.convert", "reports.convergence", "benchmarks.benchmark_renderer"}


def test_verbose_exists_exactly_where_the_command_hides_tensorflows_start_up_lines():
    """--verbose is read by Command.start / quiet_start only: a command that calls neither must not offer
    it (a flag nothing reads), and one that loads TensorFlow must call one of them before its imports."""
    for name in COMMAND_MODULES:
        module = importlib.import_module(name)
        command = module.DENOISER if name == "denoiser" else module.COMMAND
        source = open(project_modules()[name]).read()
        hides = bool(re.search(r"quiet_start\(sys\.argv\)|\b[A-Z]+\.start\(sys\.argv\)", source))
        assert ("verbose" in command.flags) == hides == (name not in WITHOUT_TENSORFLOW), name


def test_the_commands_without_verbose_do_not_load_tensorflow():
    import subprocess
    import sys
    code = ("import sys\n" + "".join(f"import {name}\n" for name in sorted(WITHOUT_TENSORFLOW))
            + "print(sorted(m for m in sys.modules if m.split('.')[0] in ('tensorflow', 'keras')))")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"


def make_command():
    command = initialize.Command("prog", "prog --size=N")
    command.flag("integer", "size", 3, "A size.", lower_bound=1)
    command.flag("enum", "kind", "a", ["a", "b"], "A kind.")
    return command


def test_help_lists_meaning_default_and_allowed_values(capsys):
    assert make_command().run(lambda c, a: 0, ["prog", "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("prog --size=N")
    assert "--size: A size." in out and "(default: '3')" in out
    assert "<a|b>: A kind." in out


def test_bad_flag_is_one_line_and_status_2(capsys):
    assert make_command().run(lambda c, a: 0, ["prog", "--size=0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prog: ") and "--size" in err and "\n" not in err
    assert make_command().run(lambda c, a: 0, ["prog", "--nosuch=1"]) == 2


def test_project_errors_are_one_line_and_status_1_and_bugs_keep_their_traceback(capsys):
    def fails(command, arguments):
        raise KpcnError(f"x.exr: broken (size {command.size})")

    assert make_command().run(fails, ["prog", "--size=7"]) == 1
    assert capsys.readouterr().err == "prog: x.exr: broken (size 7)\n"

    def bug(command, arguments):
        raise ZeroDivisionError("a bug")

    with pytest.raises(ZeroDivisionError):
        make_command().run(bug, ["prog"])


def test_a_second_run_in_one_process_starts_from_the_defaults(capsys):
    command, seen = make_command(), []
    assert command.run(lambda c, a: 0, ["prog", "--help"]) == 0
    assert command.run(lambda c, a: seen.append((c.size, c.kind)), ["prog", "--size=5", "--kind=b"]) == 0
    assert command.run(lambda c, a: seen.append((c.size, c.kind)), ["prog"]) == 0
    assert seen == [(5, "b"), (3, "a")]   # neither --help nor the earlier values stay


def test_flags_of_one_command_are_not_anothers():
    # --outputDir means records for denoiser.py and a dataset folder for the renderer
    from renderer import dataset

    assert initialize.FLAGS["outputDir"].default == "data/tfrecords"
    assert dataset.COMMAND.flags["outputDir"].default == "data/train"


# --- requirements by role ----------------------------------------------------------------------

ROLES = {   # requirements file -> the project files of that role
    "denoiser.txt": sorted(RELEASE_MODULES | {"metrics", "converters", "converters.convert", "converters.sources"}
                           | {"kpcnlib"} | {f"kpcnlib.{name}" for name in MACHINERY}),
    "renderer.txt": ["renderer", "renderer.backend", "renderer.integrator", "renderer.scenes", "renderer.random_scenes",
                     "renderer.render",
                     "renderer.dataset", "renderer.contact_sheet", "renderer.__main__"],
    "comparison.txt": ["baselines", "baselines.nfor", "demo", "reports.compare", "reports.stability", "reports.plot_training", "reports.experiments",
                       "reports.unsplit", "reports.kernels", "benchmarks.benchmark_network", "benchmarks.benchmark_renderer", "benchmarks.benchmark_training",
                       "benchmarks.benchmark_evaluation"],
}
EXCLUDED = {"denoiser.txt": {"mitsuba", "drjit", "matplotlib", "pyoidn", "pytest"},
            "renderer.txt": {"tensorflow", "keras", "pyoidn", "pytest"}}


def requirement_names(path: str) -> set[str]:
    """Distribution names a requirements file asks for, through its -r includes (normalised)."""
    names = set()
    for line in open(path):
        line = line.split("#")[0].strip()
        if line.startswith("-r"):
            names |= requirement_names(os.path.join(os.path.dirname(path), line[2:].strip()))
        elif line and not line.startswith("-"):
            names.add(normalise(line.split("==")[0]))
    return names


def normalise(distribution: str) -> str:
    return distribution.lower().replace("_", "-")


def external_imports(path: str, module_level_only: bool = False) -> set[str]:
    """Top-level names of the non-standard, non-project modules a file imports."""
    import sys

    tree = ast.parse(open(path).read())
    nodes = tree.body if module_level_only else ast.walk(tree)
    names = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    tests = {n[:-3] for n in os.listdir(os.path.join(ROOT, "tests")) if n.endswith(".py")}
    project = {name.split(".")[0] for name in project_modules()} | tests
    return {n for n in names if n not in sys.stdlib_module_names and n not in project}


def distributions_needed(role_modules: list[str], modules: dict[str, str]) -> dict[str, set[str]]:
    """distribution -> the files that import it: every import of the role's own files, and the
    module-level imports of the project modules they reach (their lazy imports serve other roles)."""
    import importlib.metadata

    by_import = importlib.metadata.packages_distributions()
    needed: dict[str, set[str]] = {}
    seen, queue = set(), [(m, False) for m in role_modules]
    while queue:
        name, reached = queue.pop()
        if (name, reached) in seen:
            continue
        seen.add((name, reached))
        path = modules[name]
        for module in external_imports(path, module_level_only=reached):
            for distribution in by_import.get(module, [module]):
                needed.setdefault(normalise(distribution), set()).add(os.path.relpath(path, ROOT))
        children = imports_of(path, modules, module_level_only=reached) - {name}
        queue += [(child, child not in role_modules) for child in children]
    return needed


@pytest.mark.parametrize("role", sorted(ROLES))
def test_each_role_imports_only_what_its_requirements_name(role):
    modules = project_modules()
    requirements = requirement_names(os.path.join(ROOT, "requirements", role))
    needed = distributions_needed(ROLES[role], modules)
    missing = {d: sorted(files) for d, files in needed.items() if d not in requirements}
    assert not missing, f"requirements/{role} lacks {missing}"
    assert not requirements & EXCLUDED.get(role, set()), requirements & EXCLUDED[role]


def test_the_tests_role_has_everything_the_tests_import():
    requirements = requirement_names(os.path.join(ROOT, "requirements", "tests.txt"))
    import importlib.metadata

    by_import = importlib.metadata.packages_distributions()
    tests = os.path.join(ROOT, "tests")
    for name in os.listdir(tests):
        if name.endswith(".py"):
            for module in external_imports(os.path.join(tests, name)):
                assert {normalise(d) for d in by_import.get(module, [module])} & requirements, (name, module)
    assert requirement_names(os.path.join(ROOT, "requirements.txt")) == requirements


def test_every_requirement_is_pinned_and_the_role_check_can_fail(tmp_path):
    pins = {}
    for line in open(os.path.join(ROOT, "requirements", "constraints.txt")):
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[normalise(name)] = version
    for role in ("denoiser.txt", "renderer.txt", "comparison.txt", "tests.txt"):
        path = os.path.join(ROOT, "requirements", role)
        assert "-c constraints.txt" in open(path).read(), role
        unpinned = {n for n in requirement_names(path) if not pins.get(n)}
        assert not unpinned, (role, unpinned)
    # a denoiser module that imported matplotlib would be found, also in a lazy import
    fake = tmp_path / "fake.py"
    fake.write_text("import numpy\n\ndef plot():\n    import matplotlib.pyplot\n")
    needed = distributions_needed(["fake"], {"fake": str(fake)})
    assert {"matplotlib", "numpy"} <= set(needed)
    assert "matplotlib" not in requirement_names(os.path.join(ROOT, "requirements", "denoiser.txt"))
