"""The layout the README describes: the release's modules on top, no import cycles, one flag helper."""

import ast
import importlib
import os

import pytest

import initialize
from conftest import ROOT
from utilities import KpcnError

RELEASE_MODULES = {"initialize", "utilities", "model", "denoiser", "weighted_average"}
PACKAGES = ("renderer", "reports", "benchmarks")
COMMAND_MODULES = ["denoiser", "demo", "renderer.render", "renderer.dataset", "renderer.contact_sheet",
                   "reports.compare", "reports.stability", "reports.plot_training",
                   "benchmarks.benchmark_network", "benchmarks.benchmark_renderer", "benchmarks.benchmark_training"]


def project_modules() -> dict[str, str]:
    """module name -> file, for the top level and the packages."""
    modules = {n[:-3]: os.path.join(ROOT, n) for n in os.listdir(ROOT) if n.endswith(".py")}
    for package in PACKAGES:
        for name in os.listdir(os.path.join(ROOT, package)):
            if name.endswith(".py"):
                stem = name[:-3]
                modules[package if stem == "__init__" else f"{package}.{stem}"] = os.path.join(ROOT, package, name)
    return modules


def imports_of(path: str, modules: dict[str, str]) -> set[str]:
    """Project modules imported anywhere in a file, lazy imports inside functions included."""
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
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


def test_no_module_imports_a_module_that_imports_it_back():
    modules = project_modules()
    graph = {name: imports_of(path, modules) - {name} for name, path in modules.items()}
    cycles = []

    def visit(node, stack):
        for child in graph[node]:
            if child in stack:
                cycles.append(stack[stack.index(child):] + [child])
            elif child not in done:
                visit(child, stack + [child])
        done.add(node)

    done: set[str] = set()
    for name in graph:
        if name not in done:
            visit(name, [name])
    assert not cycles, cycles


def test_the_cycle_check_finds_a_lazy_cycle(tmp_path):
    # the check must see imports inside functions, which is how the old render <-> scenes loop hid
    a = tmp_path / "a.py"
    a.write_text("def f():\n    import b\n")
    assert imports_of(str(a), {"a": str(a), "b": "b.py"}) == {"b"}


@pytest.mark.parametrize("name", COMMAND_MODULES)
def test_every_command_answers_help_from_the_one_helper(name, capsys):
    module = importlib.import_module(name)
    command = module.DENOISER if name == "denoiser" else module.COMMAND
    assert isinstance(command, initialize.Command)
    assert command.run(module.main, [command.program, "--help"]) == 0
    out = capsys.readouterr().out
    assert "flags:" in out and "--[no]help" in out
    assert "(default:" in out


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


def test_flags_of_one_command_are_not_anothers():
    # --outputDir means records for denoiser.py and a dataset folder for the renderer
    from renderer import dataset

    assert initialize.FLAGS["outputDir"].default == "data/tfrecords"
    assert dataset.COMMAND.flags["outputDir"].default == "data/train"
