"""The experiment runner: configurations of the real training code at an equal budget, resumable."""

import csv
import dataclasses
import json
import math
import re
import os

import numpy as np
import pytest

import denoiser
import initialize
import utilities as U
from reports import experiments
from test_denoiser import TINY, tiny_config, write_frames

TINY_BASE = [f"{k}={v}" for k, v in TINY.items() if k not in ("validationEvery", "checkpointEvery", "summaryEvery")]


@pytest.fixture
def data(tmp_path):
    for name in ("train", "test"):
        write_frames(tmp_path / name, count=2, seed=0 if name == "train" else 10)
    config = tiny_config(tmp_path)
    U.GenerateTrainingData(config.replace(inputDir=f"{tmp_path}/train/input", gtDir=f"{tmp_path}/train/gt",
                                          outputDir=f"{tmp_path}/records", numPatchSamples=5), progress=False)
    U.GenerateTrainingData(config.replace(inputDir=f"{tmp_path}/test/input", gtDir=f"{tmp_path}/test/gt",
                                          outputDir=f"{tmp_path}/val", numPatchSamples=3), progress=False)
    return tmp_path


def run_experiments(tmp_path, *flags):
    argv = ["experiments", "--configs=base,delta-variance", "--steps=4", "--validationEvery=2",
            f"--base={','.join(TINY_BASE)}", f"--trainDir={tmp_path}/train", f"--testDir={tmp_path}/test",
            f"--recordsDir={tmp_path}/records", f"--validationDir={tmp_path}/val", f"--runsDir={tmp_path}/runs",
            f"--output={tmp_path}/report", *flags]
    return experiments.COMMAND.run(experiments.main, argv)


def test_configurations_train_alike_and_are_reported(data, monkeypatch):
    assert run_experiments(data) == 0
    rows = list(csv.DictReader(open(data / "report" / "runs.csv")))
    assert tuple(rows[0]) == experiments.CSV_COLUMNS
    assert {(r["config"], r["network"], int(r["step"])) for r in rows} == {
        (c, n, s) for c in ("base", "delta-variance") for n in ("diffuse", "specular") for s in (2, 4)}
    for row in rows:
        assert float(row["validation_L1"]) > 0 and float(row["noisy_input_L1"]) > 0
        assert float(row["seconds"]) > 0 and float(row["train_loss"]) > 0
    # every configuration is the tiny base, trained for the budget, only what it names differs
    for name, mode in (("base", "paper"), ("delta-variance", "delta")):
        config = json.load(open(data / "runs" / name / "config.json"))["flags"]
        assert config["numKernels"] == 8 and config["numIterations"] == 4 and config["fineTuneIterations"] == 0
        assert config["specularVarianceMode"] == mode
    # a configuration that changes the records gets its own, of the same frames, made with its settings
    sidecar = json.load(open(data / "records-delta-variance" / "TrainData.json"))
    assert sidecar["config"]["specularVarianceMode"] == "delta" and sidecar["counts"]["frames"] == 2
    # as many patches a frame as the base's sets (5 and 3 here; the flags' default is another)
    assert sidecar["config"]["numPatchSamples"] == 5
    assert json.load(open(data / "val-delta-variance" / "TrainData.json"))["config"]["numPatchSamples"] == 3
    # the validation inputs are the same patches: the noisy input's diffuse L1 is the same in both
    noisy = {r["config"]: r["noisy_input_L1"] for r in rows if r["network"] == "diffuse"}
    assert noisy["base"] == noisy["delta-variance"]
    table = open(data / "report" / "results.md").read()
    assert "| base | the defaults | 4 |" in table and "delta-variance" in table and "cores" in table
    # each training call's steps and CPU, with the dtype policy --precision resolved to there
    hardware = [line for line in table.splitlines() if line.startswith("- base: ")]
    precision = json.load(open(data / "runs" / "base" / "config.json"))["flags"]["precision"]
    assert hardware == [f"- base: 0–4 {initialize.cpu_description()} ({initialize.resolve_precision(precision)}) "
                        "(1 call(s))"]
    base_line = next(line for line in table.splitlines() if line.endswith("(`--base`), then its own overrides."))
    assert "`numKernels=8`" in base_line   # the --base every configuration shares
    assert os.path.getsize(data / "report" / "curves.png") > 10_000
    # the final weights on every validation patch alike: three positive ratios per configuration
    final = [line for line in table.splitlines() if line.startswith("| base | 4 |")]
    cells = final[0].strip("|").split("|")
    assert len(final) == 1 and all(float(v) > 0 for v in cells[2:6])   # ratios, then the share worse than noisy
    assert cells[6].strip().endswith("%") and 0 <= float(cells[6].strip().rstrip("%")) <= 100
    # the curves' relMSE ratio at the last step is the final weights' (the same patches and figure)
    last = next(r for r in rows if r["config"] == "base" and r["step"] == "4" and r["network"] == "diffuse")
    assert float(last["validation_relMSE_ratio"]) == pytest.approx(float(final[0].strip("|").split("|")[4]), abs=1e-3)

    # the weights at the last checkpoints (steps 2 and 4 here) on the whole test frames: each frame
    # denoised as the command line does, its relMSE over the noisy input's, geometric mean over
    # frames, median over the checkpoints (the same pixels for every configuration)
    import metrics
    from kpcnlib import exr, tiling
    whole = next(line for line in table.splitlines() if line.startswith("| base | 2, 4 | 2 |"))
    # config, checkpoints, frames, 4 spp, all frames, median frame, frames worse than noisy
    cells = [c.strip() for c in whole.strip("|").split("|")]
    means, frame_ratios = [], []
    for step in (2, 4):
        folder = data / f"ckpt{step}"
        folder.mkdir()
        weights = dict((s_, w) for s_, w, _ in experiments.checkpoint_weights("base", parsed(data), str(folder)))[step]
        model, config = denoiser.load_model(weights, experiments.SCORING_PRECISION)   # on every machine alike
        ratios = []
        for noisy_path, reference_path in U.list_frames(str(data / "test" / "input"), str(data / "test" / "gt")):
            noisy = exr.read_buffers(noisy_path)
            layers, reference = noisy.layers, exr.read_buffers(reference_path).layers["default"]
            out = tiling.denoise_image(model, config, layers, exposure="auto", converged_passthrough=tiling.passthrough_applies(
                True, noisy.attributes))["default"]
            ratios.append(metrics.relmse(out, reference) / metrics.relmse(layers["default"], reference))
        means.append(np.exp(np.mean(np.log(ratios))))
        frame_ratios.append(ratios)
    assert means[0] != pytest.approx(means[1], rel=1e-2)   # two checkpoints, two figures: their median is the mean
    # (within float32 rounding: eager on a model's first call and traced after fuse differently)
    assert cells[3] == cells[4] and float(cells[4]) == pytest.approx(np.mean(means), rel=1e-3), (cells, means)
    # the median frame (of two frames: their mean, not the geometric mean) and the share worse than
    # noisy, each the median over the two checkpoints
    assert float(cells[5]) == pytest.approx(np.mean([np.median(r) for r in frame_ratios]), rel=1e-3, abs=1e-3)
    assert float(cells[6].rstrip("%")) == pytest.approx(100 * np.mean([np.mean(np.array(r) > 1) for r in frame_ratios]))
    for step, mean, ratios in zip((2, 4), means, frame_ratios):   # and each checkpoint's own figures, before the median
        row = next(line for line in table.splitlines() if line.startswith(f"| base | ckpt-{step} | 2 |"))
        cells = [c.strip() for c in row.strip("|").split("|")]   # as above, one checkpoint
        assert cells[3] == cells[4] and float(cells[4]) == pytest.approx(mean, rel=1e-3), (row, means)
        assert float(cells[5]) == pytest.approx(np.median(ratios), rel=1e-3, abs=1e-3), (row, ratios)
        assert float(cells[6].rstrip("%")) == pytest.approx(100 * np.mean(np.array(ratios) > 1)), (row, ratios)
    assert "## The weights on whole validation frames" in table
    # kept in the run's folder: a second report scores nothing again
    from reports import compare
    monkeypatch.setattr(compare, "results_table", lambda *a, **k: pytest.fail("scored again"))
    monkeypatch.setattr(denoiser, "load_model", lambda *a, **k: pytest.fail("a scored checkpoint exported again"))
    kept = os.stat(data / "runs" / "base" / experiments.WHOLE_FRAMES).st_mtime_ns
    again = experiments.whole_frame_lines(["base"], parsed_with_test(data))
    assert next(line for line in again if line.startswith("| base |")) == whole
    assert os.stat(data / "runs" / "base" / experiments.WHOLE_FRAMES).st_mtime_ns == kept   # nothing new: not rewritten
    monkeypatch.undo()

    # complete runs are not trained again
    monkeypatch.setattr(denoiser, "train", lambda *a, **k: pytest.fail("a complete run was trained again"))
    assert run_experiments(data) == 0
    assert list(csv.DictReader(open(data / "report" / "runs.csv"))) == rows

    # weights from elsewhere (the shipped ones, say) scored beside them, at the runs' stops whatever
    # their own config validates at: here the base's weights, validated at other stops, so the same
    # ratios as the base's row
    import shutil
    reference = str(data / "elsewhere.weights.h5")
    shutil.copy(data / "runs" / "base" / denoiser.WEIGHTS_NAME, reference)
    own = json.load(open(denoiser.config_path_for_weights(str(data / "runs" / "base" / denoiser.WEIGHTS_NAME))))
    own["flags"]["validationExposures"] = "-4,0,4"
    json.dump(own, open(data / "elsewhere.config.json", "w"))
    assert run_experiments(data, "--reportOnly", f"--referenceWeights={reference}") == 0
    table = open(data / "report" / "results.md").read().splitlines()
    scored = next(line for line in table if line.startswith(f"| `{reference}` (--referenceWeights) | — |"))
    assert scored.split("|")[3:] == final[0].split("|")[3:]


def test_unknown_configuration_or_base_flag_is_one_line(data, capsys):
    assert run_experiments(data, "--configs=base,nonsense") == 1
    assert "unknown configuration 'nonsense'" in capsys.readouterr().err
    for base, status, message in [
            ("numKernelz=3", 2, "'numKernelz=3' is not flag=value of a denoiser flag"),
            ("numIterations=500", 2, "'numIterations' is set by the runner for every run (--steps)"),
            ("numKernels=5e1", 2, "'numKernels=5e1': invalid literal for int()"),
            ("exposureNormalizedLoss=yes", 2, "'exposureNormalizedLoss=yes': Non-boolean argument to boolean flag"),
            ("model=dpcn", 2, "'model=dpcn': value should be one of <KPCN|DPCN>"),
            ("numKernels=0", 1, "--numKernels must be at least 1 (got 0)")]:   # parsed, then refused by Config
        assert run_experiments(data, f"--base={base}") == status, base
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(data / "runs")


def test_base_values_are_parsed_by_their_flags_parsers():
    assert experiments.base_overrides(["learningRate=1e-4", "clipGradientNorm=1", "precision=float32",
                                       "discardBlackPatches=false", "exposureNormalizedLoss=True", "numKernels=8"]) == {
        "learningRate": 1e-4, "clipGradientNorm": 1.0, "precision": "float32", "discardBlackPatches": False,
        "exposureNormalizedLoss": True, "numKernels": 8}


def test_a_larger_budget_continues_a_complete_run(data, monkeypatch):
    assert run_experiments(data, "--configs=base") == 0
    calls = []
    real = denoiser.train
    monkeypatch.setattr(denoiser, "train", lambda config, **k: calls.append(config.numIterations) or real(config, **k))
    assert run_experiments(data, "--configs=base", "--steps=6") == 0
    assert calls == [6]
    steps = {int(r["step"]) for r in csv.DictReader(open(data / "report" / "runs.csv"))}
    assert steps == {2, 4, 6}
    assert json.load(open(data / "runs" / "base" / "training.json"))["steps"] == 6


def test_sampling_and_data_configurations_keep_the_base_validation_patches(tmp_path):
    command = experiments.COMMAND
    command.parse(["experiments", f"--recordsDir={tmp_path}/records", f"--validationDir={tmp_path}/val"])
    assert experiments.record_dirs("base", command) == (f"{tmp_path}/records", f"{tmp_path}/val")
    for name in ("patch-variance", "half-data"):   # which patches are drawn, or from which scenes
        assert experiments.record_dirs(name, command) == (f"{tmp_path}/records-{name}", f"{tmp_path}/val")
    for name in ("delta-variance", "no-decomposition", "kernel-11"):   # what a patch holds
        assert experiments.record_dirs(name, command) == (f"{tmp_path}/records-{name}", f"{tmp_path}/val-{name}")


def test_half_the_scenes_of_each_family(tmp_path):
    for family, count in (("cornell", 4), ("studio", 3)):
        for index in range(count):
            (tmp_path / "train" / "gt").mkdir(parents=True, exist_ok=True)
            (tmp_path / "train" / "input").mkdir(parents=True, exist_ok=True)
            (tmp_path / "train" / "gt" / f"{family}_{index:04d}.exr").write_bytes(b"x")
            for spp in (4, 16):
                (tmp_path / "train" / "input" / f"{family}_{index:04d}_{spp}spp.exr").write_bytes(b"x")
    folder = experiments.scene_subset(str(tmp_path / "train"), 0.5, str(tmp_path / "half"))
    assert sorted(os.listdir(f"{folder}/gt")) == ["cornell_0000.exr", "cornell_0001.exr", "studio_0000.exr",
                                                 "studio_0001.exr"]
    assert len(os.listdir(f"{folder}/input")) == 8
    assert os.path.realpath(f"{folder}/gt/studio_0001.exr") == str(tmp_path / "train" / "gt" / "studio_0001.exr")
    experiments.scene_subset(str(tmp_path / "train"), 0.5, str(tmp_path / "half"))   # again: nothing changes
    assert len(os.listdir(f"{folder}/input")) == 8


def test_frame_sample_links_the_first_frames_and_their_references(tmp_path):
    for sub in ("input", "gt"):
        (tmp_path / "train" / sub).mkdir(parents=True)
    for index in range(3):
        (tmp_path / "train" / "gt" / f"random_{index:04d}.exr").write_bytes(b"x")
        for spp in (1, 4):
            (tmp_path / "train" / "input" / f"random_{index:04d}_{spp}spp.exr").write_bytes(b"x")
    folder = experiments.frame_sample(str(tmp_path / "train"), 3, str(tmp_path / "sample"))
    assert sorted(os.listdir(f"{folder}/input")) == ["random_0000_1spp.exr", "random_0000_4spp.exr",
                                                    "random_0001_1spp.exr"]
    assert sorted(os.listdir(f"{folder}/gt")) == ["random_0000.exr", "random_0001.exr"]
    assert os.path.realpath(f"{folder}/input/random_0001_1spp.exr") == str(
        tmp_path / "train" / "input" / "random_0001_1spp.exr")


def test_seeds_train_each_configuration_again_on_the_same_records(data):
    """--seeds=0,1: run `base` (seed 0) and `base@1` (folder base-seed1, seed 1) on the same records;
    other initial weights; results.md has the seeds' mean and spread."""
    assert run_experiments(data, "--configs=base", "--seeds=0,1") == 0
    first = json.load(open(data / "runs" / "base" / "config.json"))["flags"]
    second = json.load(open(data / "runs" / "base-seed1" / "config.json"))["flags"]
    assert (first["seed"], second["seed"]) == (0, 1) and first["outputDir"] == second["outputDir"]
    rows = list(csv.DictReader(open(data / "report" / "runs.csv")))
    assert {r["config"] for r in rows} == {"base", "base@1"}
    a, b = (denoiser.load_model(str(data / "runs" / run / denoiser.WEIGHTS_NAME))[0] for run in ("base", "base-seed1"))
    assert any(abs(x - y).max() > 1e-3 for x, y in zip(a.get_weights(), b.get_weights()))
    table = open(data / "report" / "results.md").read()
    seeds = table.split("## Seeds")[1].split("##")[0]
    row = next(line for line in seeds.splitlines() if line.startswith("| base | 2 |"))
    # each run's figure: the median of its validations up to step 4 (steps 2 and 4); then mean and spread
    l1 = [np.median([float(r["validation_L1"]) for r in rows if r["config"] == run and r["network"] == "diffuse"])
          for run in ("base", "base@1")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == f"{np.mean(l1):.4f} ({(max(l1) - min(l1)) / min(l1):.0%})"
    assert run_experiments(data, "--configs=base", "--seeds=0,x") == 1


def test_the_seconds_per_step_count_the_data_wait_and_leave_out_the_shuffle_buffers_refill():
    """Trainer.seconds_per_step: `warm` steps, then timed + 1 steps whose data wait is counted whole
    and whose compute is counted for `timed` of them (the first, refilling the shuffle buffer, not)."""
    calls = []

    class Trainer:
        def train(self, dataset, progress, stop_after_steps):
            calls.append(stop_after_steps)
            return {"dataWaitSeconds": 2.0, "computeSeconds": 12.0, "steps": stop_after_steps}

    seconds, summary = denoiser.Trainer.seconds_per_step(Trainer(), "dataset", 2, 3)
    assert calls == [2, 4] and summary["steps"] == 4
    assert seconds == pytest.approx((2.0 + 12.0 * 3 / 4) / 3)


def test_a_seconds_budget_fixes_each_runs_steps_from_its_measured_step_time(data, monkeypatch):
    """--secondsPerConfig: steps = seconds / the seconds per step measured at the first call, kept in
    budget.json; a larger budget rescales the same measurement and continues the run."""
    measured = experiments.seconds_per_step(experiments.configuration("base", parsed(data)))
    assert measured > 0   # a real calibration runs (its formula: the test below)
    monkeypatch.setattr(experiments, "seconds_per_step", lambda config: 0.25 if config.trainBatchSize == 2 else 0.5)
    assert run_experiments(data, "--configs=base,batch-16", "--secondsPerConfig=1") == 0
    budget = json.load(open(data / "runs" / "base" / "budget.json"))
    assert budget["steps"] == 4 and budget["secondsPerStep"] == 0.25 and "cores" in budget["cpu"]
    assert json.load(open(data / "runs" / "batch-16" / "budget.json"))["steps"] == 2   # 16 patches a step: 0.5 s
    assert json.load(open(data / "runs" / "base" / "training.json"))["steps"] == 4
    written = os.stat(data / "runs" / "base" / "budget.json").st_mtime_ns
    monkeypatch.setattr(experiments, "seconds_per_step", lambda config: pytest.fail("measured again"))
    assert run_experiments(data, "--configs=base", "--secondsPerConfig=1") == 0   # complete: nothing to do
    assert os.stat(data / "runs" / "base" / "budget.json").st_mtime_ns == written   # the same budget: not rewritten
    assert run_experiments(data, "--configs=base", "--secondsPerConfig=2") == 0
    assert json.load(open(data / "runs" / "base" / "training.json"))["steps"] == 8


def test_a_seconds_budget_outlives_the_runs_folder_in_the_records(data, monkeypatch):
    """The step times measured at the first call are kept beside the run records (budgets.json in
    --output's runs/): on a new machine (runs/ gone, none of the runs complete) a configuration
    trains to the steps measured on the first one, not to the new machine's seconds' worth."""
    monkeypatch.setattr(experiments, "seconds_per_step", lambda config: 0.25 if config.trainBatchSize == 2 else 0.5)
    real_run = experiments.run
    monkeypatch.setattr(experiments, "run", lambda *a: pytest.fail("the session ended"))   # before any run trains
    with pytest.raises(pytest.fail.Exception):
        run_experiments(data, "--configs=base,batch-16", "--secondsPerConfig=1")
    monkeypatch.setattr(experiments, "run", real_run)
    kept = json.load(open(data / "report" / "runs" / experiments.BUDGETS))
    assert {name: entry["secondsPerStep"] for name, entry in kept.items()} == {"base": 0.25, "batch-16": 0.5}
    assert all("cores" in entry["cpu"] for entry in kept.values())
    os.rename(data / "runs", data / "runs-of-the-first-machine")
    monkeypatch.setattr(experiments, "seconds_per_step", lambda config: pytest.fail("measured again"))
    assert run_experiments(data, "--configs=base,batch-16", "--secondsPerConfig=1") == 0
    assert {name: json.load(open(data / "runs" / name / "training.json"))["steps"]
            for name in ("base", "batch-16")} == {"base": 4, "batch-16": 2}


def parsed_with_test(data):
    command = parsed(data)
    command.testDir = f"{data}/test"
    return command


def parsed(data):
    command = experiments.COMMAND
    command.parse(["experiments", f"--base={','.join(TINY_BASE)}", f"--recordsDir={data}/records",
                   f"--validationDir={data}/val", f"--runsDir={data}/runs", "--steps=4"])
    return command


def test_validations_per_run_spread_evenly_over_runs_of_different_lengths(data, monkeypatch):
    """--validationsPerRun=2 with a seconds budget: a 4-step run validates at steps 2 and 4, a 2-step
    run (a batch twice as slow) at 1 and 2, so each configuration's curve has as many points."""
    monkeypatch.setattr(experiments, "seconds_per_step", lambda config: 0.25 if config.trainBatchSize == 2 else 0.5)
    assert run_experiments(data, "--configs=base,batch-16", "--secondsPerConfig=1", "--validationsPerRun=2") == 0
    rows = list(csv.DictReader(open(data / "report" / "runs.csv")))
    steps = {name: sorted({int(r["step"]) for r in rows if r["config"] == name}) for name in ("base", "batch-16")}
    assert steps == {"base": [2, 4], "batch-16": [1, 2]}, steps
    assert "2 validations a run" in open(data / "report" / "results.md").read()


def test_a_seconds_budget_is_measured_once_per_configuration_before_any_run_trains(data, monkeypatch):
    """--secondsPerConfig with --seeds=0,1: each configuration's step time measured once, all before
    the first run trains; both seeds of a configuration get its steps (budget.json in each folder)."""
    events = []

    def measured(config):
        events.append(("measure", config.trainBatchSize))
        return 0.25 if config.trainBatchSize == 2 else 0.5

    train = denoiser.train
    monkeypatch.setattr(experiments, "seconds_per_step", measured)
    monkeypatch.setattr(denoiser, "train", lambda config: events.append(("train", config.checkpointDir)) or train(config))
    assert run_experiments(data, "--configs=base,batch-16", "--seeds=0,1", "--secondsPerConfig=1") == 0
    assert [e[0] for e in events] == ["measure", "measure"] + ["train"] * 4, events
    steps = {run: json.load(open(data / "runs" / run / "budget.json"))["steps"]
             for run in ("base", "base-seed1", "batch-16", "batch-16-seed1")}
    assert steps == {"base": 4, "base-seed1": 4, "batch-16": 2, "batch-16-seed1": 2}, steps
    assert json.load(open(data / "runs" / "batch-16-seed1" / "training.json"))["steps"] == 2


def test_own_records_are_made_when_their_run_trains_and_dropped_when_every_seed_is_done(data, monkeypatch):
    """--secondsPerConfig: a configuration with records of its own (delta-variance) is timed before
    any run trains on a small record set of the same settings in a temporary folder, so its full set
    is only made when it trains; --dropRecords deletes that training set once both seeds are
    complete (the base's records and every validation set stay), and a repeated call trains nothing
    and makes nothing again."""
    timed = []

    def measured(config):
        sidecar = os.path.join(config.outputDir, f"{config.dataName}.json")
        timed.append((config.outputDir, json.load(open(sidecar))["config"]["specularVarianceMode"]))
        return 0.5

    monkeypatch.setattr(experiments, "seconds_per_step", measured)
    own = f"{data}/records-delta-variance"
    flags = ("--seeds=0,1", "--secondsPerConfig=2", "--dropRecords")
    assert run_experiments(data, *flags) == 0
    assert [mode for _, mode in timed] == ["paper", "delta"] and timed[0][0] == f"{data}/records"
    assert timed[1][0] != own and not os.path.exists(timed[1][0])   # a temporary set, gone
    for run in ("delta-variance", "delta-variance-seed1"):
        assert json.load(open(data / "runs" / run / "training.json"))["steps"] == 4
    assert not os.path.exists(own) and os.path.isdir(f"{data}/val-delta-variance")
    assert os.path.isdir(f"{data}/records") and (data / "report" / "results.md").exists()
    monkeypatch.setattr(experiments.denoiser, "train", lambda config: pytest.fail("trained again"))
    assert run_experiments(data, *flags) == 0 and not os.path.exists(own)


def test_seed_table_of_a_configuration_without_a_diffuse_network():
    """no-decomposition has one network: its diffuse L1 is 0 for every seed. The seeds' table gives
    "—" there (no division by zero) and still compares its relMSE with the base's."""
    def rows(config, diffuse, specular, relmse):
        return [{"config": config, "network": network, "step": 10, "seconds": 5.0, "validation_L1": l1,
                 "noisy_input_L1": 2 * l1, "validation_relMSE": relmse, "validation_relMSE_ratio": relmse / 4}
                for network, l1 in (("diffuse", diffuse), ("specular", specular))]

    runs = {"base": rows("base", 0.2, 0.1, 0.5), "base@1": rows("base@1", 0.3, 0.1, 0.4),
            "no-decomposition": rows("no-decomposition", 0.0, 0.12, 0.6),
            "no-decomposition@1": rows("no-decomposition@1", 0.0, 0.12, 0.8)}
    lines = experiments.seed_lines(runs, {name: 10 for name in runs})
    row = next(line for line in lines if line.startswith("| no-decomposition |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "—" and cells[6] == "—", cells   # diffuse L1, and against the base's
    assert cells[7] == "not comparable", cells   # its specular network sees the whole colour: another space
    # relMSE, and its ratio: +56% against a spread of 33%, which separates
    assert cells[4] == "0.7000 (33%)" and cells[8] == f"{0.7 / 0.45 - 1:+.0%} (33%): separates", cells
    assert cells[5] == "0.1750 (33%)" and cells[9] == f"{0.7 / 0.45 - 1:+.0%} (33%): separates", cells


def test_a_configuration_of_one_seed_is_compared_with_the_base_against_the_bases_spread():
    """--configs=base,base@1,cosine --seeds=0: the base twice, cosine once; cosine's row has no spread
    of its own and its difference to the base stands beside the base's spread."""
    command = experiments.COMMAND
    command.parse(["experiments", "--configs=base,base@1,cosine,base@0", "--seeds=0"])
    assert experiments.run_names(command) == ["base", "base@1", "cosine"]
    command.parse(["experiments", "--configs=base@1,cosine", "--seeds=0,2"])
    assert experiments.run_names(command) == ["base@1", "cosine", "cosine@2"]
    figures = {"base": {"final": 0.2}, "base@1": {"final": 0.25}, "cosine": {"final": 0.18}}
    lines = experiments.seed_table("t", "w", figures, (("final", "final"),))
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
             for line in lines if line.startswith("| ")}
    assert cells["base"][1:3] == ["2", "0.2250 (25%)"], cells
    assert cells["cosine"][1:4] == ["1", "0.1800 (—)", f"{0.18 / 0.225 - 1:+.0%} (25%): inside the spread"], cells
    assert experiments.seed_table("t", "w", {"base": {"final": 0.2}, "cosine": {"final": 0.1}},
                                  (("final", "final"),)) == []   # no spread measured: no verdicts


def test_final_weights_by_seed_compare_the_final_image_with_the_base(tmp_path, monkeypatch):
    """The final-image ratio (the one figure comparable across kernel sizes, DPCN and no
    decomposition) gets each configuration's mean over its seeds, their spread and the difference to
    the base: geometric means over patches, per run."""
    command = experiments.COMMAND
    command.parse(["experiments", f"--runsDir={tmp_path}/runs", "--backgroundOf=", "--steps=10"])
    final = {"base": (0.2, 0.8), "base@1": (0.25, 1.0), "no-decomposition": (0.3, 1.2), "no-decomposition@1": (0.3, 1.2)}

    def errors(name, command):
        low, high = final[name]   # two patches; the noisy input's relMSE is 1 on both
        diffuse = [0.0, 0.0] if name.startswith("no-decomposition") else [0.1, 0.4]
        return {"family": ["random", "random"], "diffuse": diffuse, "diffuseNoisy": [d * 2 for d in diffuse],
                "specular": [0.1, 0.1], "specularNoisy": [0.4, 0.4], "final": [low, high], "finalNoisy": [1.0, 1.0]}

    monkeypatch.setattr(experiments, "absolute_errors", errors)
    for name in (*final, "dpcn"):   # dpcn: a run not complete yet, neither scored (errors has no entry) nor shown
        folder = experiments.run_dir(name, command)
        os.makedirs(folder)
        json.dump({"steps": 10 if name in final else 4, "complete": name in final},
                  open(os.path.join(folder, "training.json"), "w"))
    lines = experiments.final_weights_lines([*final, "dpcn"], command)
    assert not any(line.startswith("| dpcn |") for line in lines)
    at = lines.index(next(line for line in lines if line.startswith("## The final weights by seed")))
    base = next(line for line in lines[at:] if line.startswith("| base |"))
    other = next(line for line in lines[at:] if line.startswith("| no-decomposition |"))
    base_final = (0.4 + 0.5) / 2   # geometric means sqrt(0.2 * 0.8) and sqrt(0.25 * 1.0)
    cells = [c.strip() for c in other.strip("|").split("|")]
    assert cells[1] == "2" and cells[2] == "—" and cells[6] == "—", cells
    assert cells[7] == "not comparable", cells   # its "specular" network denoises the whole colour
    assert cells[4] == f"{math.sqrt(0.36):.4f} (0%)", cells
    assert cells[8] == f"{math.sqrt(0.36) / base_final - 1:+.0%} (25%): separates", cells
    base_cells = [c.strip() for c in base.strip("|").split("|")]
    assert base_cells[4] == f"{base_final:.4f} (25%)"
    # the median over patches of the final ratio: (0.2 + 0.8) / 2 and (0.25 + 1.0) / 2 for the base
    base_median = (0.5 + 0.625) / 2
    assert base_cells[5] == f"{base_median:.4f} (25%)", base_cells
    assert cells[5] == "0.7500 (0%)" and cells[9] == f"{0.75 / base_median - 1:+.0%} (25%): separates", cells
    assert any(line.startswith("| base | 10 | ") and line.endswith(" | 0.500 | 0.0% |") for line in lines), lines
    # patches worse than noisy (ratio above 1): base@1's 1.0 is not, no-decomposition's 1.2 is
    assert any(line.startswith("| base@1 | 10 | ") and line.endswith(" | 0.0% |") for line in lines), lines
    assert any(line.startswith("| no-decomposition | 10 | ") and line.endswith(" | 50.0% |") for line in lines), lines
    # the split of the base's L1 by family: only where the patches come from more than one
    command.parse(["experiments", f"--runsDir={tmp_path}/runs", "--backgroundOf=base", "--steps=10"])
    assert not any("per family" in line for line in experiments.final_weights_lines(list(final), command))
    one_family = errors
    monkeypatch.setattr(experiments, "absolute_errors",
                        lambda name, command: one_family(name, command) | {"family": ["gallery", "studio"]})
    lines = experiments.final_weights_lines(list(final), command)
    assert any("per family" in line for line in lines) and any(line.startswith("| studio | 1 |") for line in lines)


def test_a_run_that_diverges_is_recorded_and_the_others_go_on(data, monkeypatch):
    """A non-finite loss in one run (DPCN's, say) is a result: recorded in its folder and in
    results.md, the next configuration trains, and a second call trains neither again."""
    train = denoiser.train

    def diverging(config):
        if "delta-variance" in config.checkpointDir:
            raise experiments.DivergedError("non-finite loss or gradient at step 3", 3)
        return train(config)

    monkeypatch.setattr(experiments.denoiser, "train", diverging)
    assert run_experiments(data, "--configs=delta-variance,base") == 0
    record = json.load(open(data / "runs" / "delta-variance" / experiments.DIVERGED))
    assert record["step"] == 3 and "non-finite" in record["error"]
    assert json.load(open(data / "runs" / "base" / "training.json"))["complete"]
    assert "- delta-variance: at step 3" in open(data / "report" / "results.md").read()
    monkeypatch.setattr(experiments.denoiser, "train", lambda config: pytest.fail("trained again"))
    assert run_experiments(data, "--configs=delta-variance,base") == 0


def test_a_run_whose_folder_is_gone_is_reported_from_its_record_and_not_trained_again(data, monkeypatch):
    """A machine replaced between sessions takes runs/ with it: each complete run's figures are kept in
    --output (report/runs/<run>.json), so the report is the same without the folders and nothing
    trains or scores again; a record of other settings is not used."""
    import shutil
    from reports import compare
    # recorded as each run completes, scored on its final weights and whole frames, before the report
    real_report = experiments.write_report
    monkeypatch.setattr(experiments, "write_report", lambda *a: pytest.fail("the session ended"))
    with pytest.raises(pytest.fail.Exception):
        run_experiments(data)
    report = data / "report"
    assert sorted(os.listdir(report / experiments.RECORDS)) == ["base.json", "delta-variance.json"]
    record = json.load(open(report / experiments.RECORDS / "base.json"))
    assert {experiments.FINAL_WEIGHTS, experiments.WHOLE_FRAMES, "training.json"} <= set(record["files"])
    assert [row["step"] for row in record["rows"]] == [2, 2, 4, 4] and "background" not in record
    monkeypatch.setattr(experiments, "write_report", real_report)
    assert run_experiments(data) == 0
    assert "background" in json.load(open(report / experiments.RECORDS / "base.json"))   # the report's check added
    # weights scored beside the runs (--referenceWeights: the shipped ones, say) are kept too
    reference = str(data / "elsewhere.weights.h5")
    shutil.copy(data / "runs" / "base" / denoiser.WEIGHTS_NAME, reference)
    shutil.copy(data / "runs" / "base" / "model.config.json", data / "elsewhere.config.json")
    assert run_experiments(data, "--reportOnly", f"--referenceWeights={reference}") == 0
    written = {name: open(report / name).read() for name in ("runs.csv", "results.md")}
    assert f"| `{reference}` (--referenceWeights) | — |" in written["results.md"]
    kept = [os.stat(report / experiments.RECORDS / name).st_mtime_ns for name in ("base.json", experiments.REFERENCE)]
    assert run_experiments(data, "--reportOnly", f"--referenceWeights={reference}") == 0   # nothing new: not rewritten
    assert [os.stat(report / experiments.RECORDS / name).st_mtime_ns
            for name in ("base.json", experiments.REFERENCE)] == kept
    shutil.move(data / "runs", data / "lost")   # the new machine
    for module, function in ((denoiser, "train"), (denoiser, "load_model"), (experiments, "weights_errors"),
                             (compare, "results_table")):
        monkeypatch.setattr(module, function, lambda *a, _f=function, **k: pytest.fail(f"{_f} called"))
    assert run_experiments(data, f"--referenceWeights={reference}") == 0
    assert {name: open(report / name).read() for name in written} == written
    assert "| base | 2, 4 | 2 |" in written["results.md"] and "Noise-free pixels through the `base`" in written["results.md"]
    monkeypatch.undo()
    # other settings (a larger budget): the run trains again, from scratch, as its checkpoints are gone
    calls = []
    real = denoiser.train
    monkeypatch.setattr(denoiser, "train", lambda config, **k: calls.append(config.numIterations) or real(config, **k))
    assert run_experiments(data, "--configs=base", "--steps=6") == 0
    assert calls == [6] and json.load(open(data / "runs" / "base" / "training.json"))["steps"] == 6
    assert not os.path.exists(data / "runs" / "delta-variance")


def test_a_run_that_could_not_complete_in_the_time_left_is_not_started(data, monkeypatch, capsys):
    """--maxSeconds: a run that would start from nothing is not started when less time is left than a
    run of this call took (its steps would be lost with the machine); a run with a checkpoint resumes."""
    import types
    clock = [0.0]
    monkeypatch.setattr(experiments, "time", types.SimpleNamespace(monotonic=lambda: clock[0]))
    real = denoiser.train

    def train(config, **k):   # every call of training takes 100 s of the fake clock
        clock[0] += 100
        return real(config, **k)

    monkeypatch.setattr(denoiser, "train", train)
    assert run_experiments(data, "--maxSeconds=150", "--finalWeights=false", "--backgroundOf=") == 0
    assert "delta-variance: not started, 50 s left and a run of this call took 100 s" in capsys.readouterr().out
    assert not os.path.exists(data / "runs" / "delta-variance")
    # a run with a checkpoint goes on whatever is left: its steps stay in its folder
    assert run_experiments(data, "--configs=delta-variance", "--steps=2", "--finalWeights=false",
                           "--backgroundOf=") == 0
    clock[0] = 0.0
    assert run_experiments(data, "--configs=frame-order,dpcn,delta-variance", "--maxSeconds=150",
                           "--finalWeights=false", "--backgroundOf=") == 0   # frame-order: 100 s, 50 s are left
    assert json.load(open(data / "runs" / "frame-order" / "training.json"))["steps"] == 4
    assert not os.path.exists(data / "runs" / "dpcn")   # from nothing: skipped, and the run after it still goes on
    assert json.load(open(data / "runs" / "delta-variance" / "training.json"))["steps"] == 4


def test_a_training_call_that_its_session_ended_still_says_where_it_trained():
    """hardware.jsonl: a call writes a line as it starts (fromStep) and one as it returns (steps); a
    call killed with its session leaves the first only, and an older record holds the second only."""
    cpu = {"cpu": "AMD EPYC, 2 cores, no AMX", "precision": "float32"}
    xeon = {"cpu": "Xeon, 2 cores, AMX", "precision": "mixed_bfloat16"}
    entries = [cpu | {"steps": 300, "seconds": 1.0},                    # an older call: its end only
               cpu | {"fromStep": 300}, xeon | {"fromStep": 600}, xeon | {"steps": 900, "seconds": 2.0}]
    calls = experiments.training_calls(entries)
    assert calls == [cpu | {"steps": 300, "seconds": 1.0}, cpu | {"fromStep": 300},
                     xeon | {"fromStep": 600, "steps": 900, "seconds": 2.0}]


def test_a_record_trained_with_precision_auto_is_kept_where_it_resolved_to_the_policy_now_asked():
    """The claims ask for float32 everywhere; their base was recorded with --precision=auto on an EPYC,
    where every call resolved to float32: the same training, so its record stands. A call that trained
    in mixed bfloat16 makes it another run, and any other flag still does."""
    auto = json.loads(json.dumps(dataclasses.asdict(initialize.Config.defaults())))
    assert auto["precision"] == "auto"
    float32 = initialize.Config.defaults().replace(precision="float32")
    assert experiments.same_flags(auto, float32, {"float32"})
    assert not experiments.same_flags(auto, float32, {"float32", "mixed_bfloat16"})
    assert not experiments.same_flags(auto, float32, {"mixed_bfloat16"})
    assert not experiments.same_flags(auto, float32)   # an old record: no policy written
    assert experiments.same_flags(auto, initialize.Config.defaults(), {"mixed_bfloat16"})   # auto asked: as before
    assert experiments.same_flags(auto | {"precision": "float32"}, float32)
    assert not experiments.same_flags(auto | {"seed": 1}, float32, {"float32"})


def test_a_configuration_trained_in_another_dtype_policy_than_the_base_is_flagged():
    """On an AMX Xeon --precision=auto trains in mixed bfloat16, on an AVX2 EPYC in float32: a
    configuration whose seeds trained wholly in the other policy is named, with both policies."""
    policies = {"base": {"float32"}, "base@1": {"float32"}, "kernel-11": {"float32"},
                "kernel-11@1": {"float32", "mixed_bfloat16"}, "dpcn": {"mixed_bfloat16"}, "dpcn@1": {"mixed_bfloat16"},
                "kernel-5": set()}   # an older record: no policy written
    assert experiments.precision_confounds(policies) == [
        "- **kernel-11: float32, mixed_bfloat16; the base: float32**", "- **dpcn: mixed_bfloat16; the base: float32**"]
    assert experiments.precision_confounds({name: {"float32"} for name in ("base", "dpcn", "kernel-5@1")}) == []
    assert experiments.precision_confounds({"dpcn": {"mixed_bfloat16"}}) == []   # no base to compare with


def test_the_seeds_are_also_compared_a_third_of_the_way():
    """How fast a configuration learns (the paper's claim for KPCN against DPCN): the tables by seed
    again at the validation step every run has nearest a third of the way."""
    def rows(name, ratio_at):
        return [{"config": name, "network": network, "step": step, "seconds": float(step), "validation_L1": 0.1,
                 "noisy_input_L1": 0.2, "validation_relMSE": 1.0, "validation_relMSE_ratio": ratio_at(step)}
                for step in range(300, 3001, 300) for network in ("diffuse", "specular")]
    runs = {"base": rows("base", lambda s: 0.2), "base@1": rows("base@1", lambda s: 0.21),
            "dpcn": rows("dpcn", lambda s: 0.8 if s < 1500 else 0.2), "dpcn@1": rows("dpcn@1", lambda s: 0.2)}
    assert experiments.early_step(runs, list(runs)) == 900
    assert experiments.early_step({"base": rows("base", lambda s: 0.2)[:2]}, ["base"]) is None   # one step only
    lines = experiments.seed_lines(runs, {name: 900 for name in runs}, "at 900", "w")
    dpcn = next(line for line in lines if line.startswith("| dpcn |"))
    # the median of the validations at 300, 600 and 900 of the seeds: 0.8 and 0.2, mean 0.5
    assert "0.5000 (300%)" in dpcn and "+144% (300%): inside the spread" in dpcn, dpcn
    # DPCN's networks predict the base's targets on its crop: their L1s are compared, not left out
    cells = [c.strip() for c in dpcn.strip("|").split("|")]
    assert cells[6] == cells[7] == "+0% (0%): inside the spread", cells


def test_a_mean_beyond_float32_gets_no_verdict_and_a_short_cell():
    """A diverging DPCN's validation relMSE (1e74) is kept as float32: inf, and so is its seeds'
    spread. Its comparison with the base is "not finite", not "inside the spread"; a large finite figure
    is one short cell."""
    def rows(name, relmse):
        return [{"config": name, "network": network, "step": 300, "seconds": 1.0, "validation_L1": 0.1,
                 "noisy_input_L1": 0.2, "validation_relMSE": relmse, "validation_relMSE_ratio": 0.2}
                for network in ("diffuse", "specular")]
    runs = {"base": rows("base", 0.5), "base@1": rows("base@1", 0.6), "dpcn": rows("dpcn", float("inf")),
            "dpcn@1": rows("dpcn@1", 6354489.46)}
    row = next(line for line in experiments.seed_lines(runs, {name: 300 for name in runs}) if line.startswith("| dpcn |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[4] == "inf (inf%)" and cells[8] == "+inf% (inf%): not finite, no verdict", cells
    assert experiments.separation(float("nan"), 0.1) == experiments.separation(0.5, float("inf")) == "not finite, no verdict"
    assert experiments.separation(0.5, 0.2) == "separates" and experiments.separation(-0.1, 0.2) == "inside the spread"
    assert experiments.change(12946.14) == "1.29e+04x" and experiments.change(9.5) == "10.5x"
    assert experiments.change(-0.23) == "-23%" and experiments.change(8.5) == "+850%"
    assert experiments.figure(6354489.46, 3) == "6.35e+06" and experiments.figure(9999.5, 1) == "9999.5"
    assert experiments.figure(0.1234, 3) == "0.123" and experiments.figure(float("inf"), 3) == "inf"


def test_whole_frames_score_the_regular_checkpoints_not_a_time_limited_calls(tmp_path):
    """A call ended by --maxSeconds saves a checkpoint at its own step (750 here); the whole-frame
    table scores the last three at checkpointEvery and the run's last step (600, 900 and 1000, where
    the last validation is), the same steps in every run."""
    import tensorflow as tf
    command = experiments.COMMAND
    command.parse(["experiments", f"--runsDir={tmp_path}/runs"])
    folder = experiments.run_dir("base", command)
    os.makedirs(folder)
    json.dump({"flags": {"checkpointEvery": 300, "numIterations": 1000, "fineTuneIterations": 0}},
              open(os.path.join(folder, "config.json"), "w"))
    open(os.path.join(folder, denoiser.WEIGHTS_NAME), "w").close()
    checkpoint = tf.train.Checkpoint(v=tf.Variable(1.0))
    manager = tf.train.CheckpointManager(checkpoint, experiments.checkpoints_dir("base", command), max_to_keep=5)
    for step in (300, 600, 750, 900, 1000):
        manager.save(checkpoint_number=step)
    chosen = experiments.checkpoint_weights("base", command, str(tmp_path), wanted=lambda step, written: False)
    assert [step for step, weights, _ in chosen] == [600, 900, 1000]
    assert all(weights is None for _, weights, _ in chosen)


def test_a_damaged_record_is_one_line_naming_it_and_a_partial_hardware_line_is_skipped(data, capsys):
    assert run_experiments(data, "--configs=base") == 0
    hardware = data / "runs" / "base" / "hardware.jsonl"
    calls = experiments.run_hardware("base", experiments.COMMAND)
    assert len(calls) >= 1
    with open(hardware, "a") as f:
        f.write('{"cpu": "AMD EP')   # a kill mid-append
    assert experiments.run_hardware("base", experiments.COMMAND) == calls
    record = data / "report" / experiments.RECORDS / "base.json"
    record.write_text("<<<<<<< HEAD\n" + record.read_text())   # a merge conflict in the committed record
    os.rename(data / "runs", data / "lost")   # a new machine: the report reads the records
    capsys.readouterr()
    assert run_experiments(data, "--configs=base", "--reportOnly") == 1
    err = capsys.readouterr().err
    assert f"{record}: not JSON (" in err and len(err.strip().splitlines()) == 1, err


def test_read_json_names_the_file_of_what_is_not_a_json_object(tmp_path):
    from kpcnlib.errors import KpcnError
    from kpcnlib.files import read_json

    for text, message in (('{"a": 1}', None), ("[1]", "not a JSON object"), ('{"a":', "not JSON"),
                          (b"\xff\xfe", "not JSON")):
        path = tmp_path / "x.json"
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        if message is None:
            assert read_json(str(path)) == {"a": 1}
        else:
            with pytest.raises(KpcnError, match=f"^{re.escape(str(path))}: {message}"):
                read_json(str(path))
    with pytest.raises(KpcnError, match="missing.json: cannot be read"):
        read_json(str(tmp_path / "missing.json"))


def test_append_line_keeps_every_line_and_adds_one_whole(tmp_path, monkeypatch):
    path = str(tmp_path / "hardware.jsonl")
    experiments.append_line(path, '{"a": 1}')
    experiments.append_line(path, '{"b": 2}')
    assert open(path).read() == '{"a": 1}\n{"b": 2}\n'
    real = experiments.write_text_atomic

    def killed(target, text):   # killed while the new file is written: the old one stays
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "write_text_atomic", killed)
    with pytest.raises(KeyboardInterrupt):
        experiments.append_line(path, '{"c": 3}')
    assert open(path).read() == '{"a": 1}\n{"b": 2}\n'
    monkeypatch.setattr(experiments, "write_text_atomic", real)
