import dataclasses
import json
import os

import pytest

import initialize
from initialize import Config


def test_defaults_are_the_release_values():
    config = Config.defaults()
    assert (config.patchSize, config.reconPatchSize, config.inputChannels, config.outputChannels) == (65, 21, 27, 3)
    assert config.numPatchSamples == 400 and config.dataName == "TrainData"
    assert config.finalLayerSize == 441
    assert config.layers == [27] + [100] * 8 + [441]
    assert config.cropSize == 45


def test_dpcn_final_layer_is_rgb():
    config = Config.defaults(model="DPCN")
    assert config.finalLayerSize == 3 and config.layers[-1] == 3


def test_derived_values_follow_their_inputs():
    config = Config.defaults(reconPatchSize=5, numLayers=3, numKernels=8, patchSize=17)
    assert config.finalLayerSize == 25
    assert config.layers == [27, 8, 8, 25]
    assert config.cropSize == 13


def test_config_save_load_round_trip(tmp_path):
    config = Config.defaults(model="DPCN", learningRate=3e-4, numKernels=12)
    path = tmp_path / "run" / "config.json"
    config.save(str(path))
    assert Config.load(str(path)) == config
    saved = json.loads(path.read_text())
    assert saved["derived"]["finalLayerSize"] == 3
    assert not [p for p in path.parent.iterdir() if p.name != "config.json"]  # no temporary left


def test_load_refuses_inconsistent_derived_values(tmp_path):
    path = tmp_path / "config.json"
    data = Config.defaults().to_dict()
    data["derived"]["finalLayerSize"] = 3
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="config.json.*disagree"):
        Config.load(str(path))


def test_load_names_the_file_of_a_broken_config(tmp_path):
    path = tmp_path / "config.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="config.json"):
        Config.load(str(path))


@pytest.mark.parametrize("changes, message", [
    ({"patchSize": 15}, "patchSize"),
    ({"reconPatchSize": 20}, "odd"),
    ({"kernelSize": 4}, "odd"),
    ({"trainBatchSize": 0}, "trainBatchSize"),
    ({"learningRate": -1.0}, "learning rate"),
    ({"inputChannels": 30}, "inputChannels must be 27"),   # the release's flags: eq. 6 gives 27 channels
    ({"outputChannels": 4}, "outputChannels must be 3"),
    ({"model": "dpcn"}, r"^--model must be one of KPCN, DPCN \(got 'dpcn'\)$"),   # not trained as KPCN silently
    ({"errorFunc": "l1"}, r"^--errorFunc must be one of L1, L2, relL2 \(got 'l1'\)$"),
    ({"precision": "bf16"}, "--precision must be one of auto, float32, mixed_bfloat16"),
    ({"seed": -1}, r"^--seed must not be negative \(got -1\)$"),
    ({"model": "DPCN", "patchSize": 15}, r"^--patchSize \(15\) must be at least --reconPatchSize \(21\)$"),
    ({"numLayers": 0}, r"^--numLayers must be at least 2 \(got 0\)$"),   # once, not also "at least 1"
    ({"numLayers": 9.0}, r"^--numLayers must be a whole number \(got 9.0\)$"),   # as a hand-edited config has it
    ({"seed": True}, r"^--seed must be a whole number \(got True\)$"),
    ({"discardBlackPatches": 1}, r"^--discardBlackPatches must be true or false \(got 1\)$"),
    ({"learningRate": "1e-4"}, r"^--learningRate must be a number \(got '1e-4'\)$"),
    ({"initWeights": 3}, r"^--initWeights must be a string \(got 3\)$"),
])
def test_invalid_values_are_refused_with_the_flag_name(changes, message):
    with pytest.raises(ValueError, match=message):
        Config.defaults(**changes)


def test_every_enum_field_is_checked_against_its_flags_values():
    enums = [f.name for f in dataclasses.fields(Config) if hasattr(initialize.FLAGS[f.name].parser, "enum_values")]
    assert len(enums) >= 10
    for name in enums:
        with pytest.raises(ValueError, match=f"^--{name} must be one of "):
            Config.defaults(**{name: "not-a-value"})


def test_unknown_override_is_refused():
    with pytest.raises(ValueError, match="unknown"):
        Config.defaults(notAFlag=1)


def test_from_flags_reads_parsed_command_line():
    flag_values = initialize.FLAGS
    saved = {name: flag_values[name].value for name in ("model", "patchSize")}
    try:
        flag_values(["prog", "--model=DPCN", "--patchSize=33"])
        config = Config.from_flags(flag_values)
        assert config.model == "DPCN" and config.patchSize == 33
    finally:
        for name, value in saved.items():
            flag_values[name].value = value
        flag_values.unparse_flags()


def test_config_of_an_older_run_loads_new_values_as_defaults(tmp_path):
    path = tmp_path / "old.json"
    Config.defaults(numKernels=16).save(str(path))
    data = json.loads(path.read_text())
    del data["flags"]["initWeights"]                 # written before that flag existed
    path.write_text(json.dumps(data))
    config = Config.load(str(path))
    assert config.numKernels == 16 and config.initWeights is None
    data["flags"]["noSuchFlag"] = 1
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="old.json: not a valid run config .*noSuchFlag"):
        Config.load(str(path))


def test_a_config_saved_with_retired_settings_loads_and_says_so_in_one_line(tmp_path, capsys):
    path = tmp_path / "old.json"
    Config.defaults(numKernels=16).save(str(path))
    data = json.loads(path.read_text())
    data["flags"].update(saveImages=False, debugDir="data/debug")   # flags that never did anything
    path.write_text(json.dumps(data))
    assert Config.load(str(path)).numKernels == 16
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "old.json" in err and "saveImages" in err and "debugDir" in err
    assert set(initialize.RETIRED_KEYS) == {"saveImages", "debugDir"}
    assert not set(initialize.RETIRED_KEYS) & set(initialize.FLAGS)   # retired: no flag of that name


def test_the_channel_counts_are_the_features_own():
    import utilities

    assert utilities.INPUT_CHANNELS == initialize.INPUT_CHANNELS == Config.defaults().inputChannels
    assert initialize.OUTPUT_CHANNELS == Config.defaults().outputChannels == 3


def test_auto_precision_is_bfloat16_only_where_the_hardware_has_it():
    resolve = initialize.resolve_precision
    assert resolve("auto", {"avx2", "fma"}, gpu=False) == "float32"                     # the AVX2 EPYC
    assert resolve("auto", {"avx2", "avx512f", "amx_bf16"}, gpu=False) == "mixed_bfloat16"  # Sapphire Rapids
    assert resolve("auto", {"avx512_bf16"}, gpu=False) == "mixed_bfloat16"
    assert resolve("auto", set(), gpu=True) == "mixed_bfloat16"
    assert resolve("float32", {"amx_bf16"}, gpu=True) == "float32"                    # explicit wins
    assert resolve("mixed_bfloat16", set(), gpu=False) == "mixed_bfloat16"


def test_the_cpu_flags_are_read_from_proc_cpuinfo(monkeypatch):
    """cpu_flags: the first "flags" line of /proc/cpuinfo as a set; none where it cannot be read or
    has no such line; and what resolve_precision reads where no flags are given."""
    import io
    texts = {"/proc/cpuinfo": "processor\t: 0\nmodel name\t: Xeon\nflags\t\t: fpu avx2 amx_bf16 avx2\n"
                              "bogomips\t: 4000\n\nprocessor\t: 1\nflags\t\t: fpu\n"}

    def fake_open(path, *args, **kwargs):
        if path not in texts:
            raise FileNotFoundError(path)
        return io.StringIO(texts[path])
    monkeypatch.setattr(initialize, "open", fake_open, raising=False)
    assert initialize.cpu_flags() == {"fpu", "avx2", "amx_bf16"}
    assert initialize.resolve_precision("auto", gpu=False) == "mixed_bfloat16"
    texts["/proc/cpuinfo"] = "processor\t: 0\nflags\t\t: fpu avx2 fma\n"
    assert initialize.resolve_precision("auto", gpu=False) == "float32"
    texts["/proc/cpuinfo"] = "processor\t: 0\n"
    assert initialize.cpu_flags() == set()
    del texts["/proc/cpuinfo"]   # not Linux
    assert initialize.cpu_flags() == set()


def test_the_cpu_description_names_a_model_without_a_number_by_its_family(monkeypatch):
    """A virtual machine's "AMD EPYC" stood for two CPUs of 3x each other's training speed: its
    family and model numbers tell them apart; a model name with a number is left as it is."""
    import io
    text = {"cpuinfo": ""}
    monkeypatch.setattr(initialize, "open", lambda path, *a, **k: io.StringIO(text["cpuinfo"]), raising=False)
    monkeypatch.setattr(initialize.os, "cpu_count", lambda: 2)
    block = "processor\t: {n}\ncpu family\t: {family}\nmodel\t\t: 2\nmodel name\t: {name}\nflags\t\t: {flags}\n\n"
    text["cpuinfo"] = (block.format(n=0, family=26, name="AMD EPYC", flags="avx2 avx512_bf16")
                       + block.format(n=1, family=25, name="other", flags="avx2"))
    assert initialize.cpu_description() == "AMD EPYC (family 26, model 2), 2 cores, AVX512-BF16"
    text["cpuinfo"] = block.format(n=0, family=6, name="Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz",
                                   flags="avx2 amx_bf16")
    assert initialize.cpu_description() == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz, 2 cores, AMX-BF16"
    text["cpuinfo"] = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: avx2\n"   # no family line
    assert initialize.cpu_description() == "AMD EPYC, 2 cores, no AMX"


def test_a_ctrl_c_while_the_imports_load_is_one_line_not_a_traceback():
    """Before Command.run can catch it, a KeyboardInterrupt (Ctrl-C during `import tensorflow`) still
    ends as the line "<program>: interrupted"; any other exception keeps its traceback."""
    import subprocess
    import sys

    def run(exception):
        code = ("import initialize; initialize.interrupted_in_one_line('python tool.py'); "
                f"raise {exception}")
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    interrupted = run("KeyboardInterrupt")
    assert interrupted.returncode == -2  # ended by SIGINT, as Python ends on an uncaught Ctrl-C
    assert interrupted.stderr.strip().splitlines() == ["python tool.py: interrupted"]
    other = run("ValueError('kept')")
    assert "Traceback" in other.stderr and "ValueError: kept" in other.stderr


def test_quiet_start_loads_tensorflow_quietly_unless_verbose(monkeypatch, capfd):
    """quiet_start: TensorFlow loaded with fd 2 silenced, unless --verbose asks for its start-up lines;
    stderr works again afterwards (what the process writes later is not lost)."""
    import sys
    loads = []
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)   # quiet_start installs its Ctrl-C hook: undone after
    monkeypatch.setattr(initialize, "load_tensorflow_quietly", lambda: loads.append(True))
    for on in (["--verbose"], ["--verbose=true"], ["--verbose=True"], ["--verbose=1"], ["-verbose"],
               ["--noverbose", "--verbose"]):
        initialize.quiet_start(["denoiser.py", *on])
    assert loads == []
    for off in ([], ["--mode=train"], ["--verbose=false"], ["--verbose", "--noverbose"], ["--verbose=0"],
                ["--", "--verbose"], ["--verboseness"]):
        initialize.quiet_start(["denoiser.py", *off])
    assert loads == [True] * 7
    monkeypatch.undo()
    initialize.load_tensorflow_quietly()
    os.write(2, b"stderr is back\n")
    assert "stderr is back" in capfd.readouterr().err

