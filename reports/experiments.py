"""Experiments: named configurations of the real training code, trained at an equal budget.

    python -m reports.experiments [--configs=base,dpcn] [--steps=1000] [--maxSeconds=3600]
    python -m reports.experiments --configs=base,batch-16,cosine --secondsPerConfig=3600 --seeds=0,1
    python -m reports.experiments --reportOnly        (tables and plots from the runs so far)

Each configuration is the base (the denoiser's defaults) plus overrides of its flags. Every one is
trained with phase 1 of the schedule only (each network on its own loss) for the same number of
steps, from the same seeds, on records of the same frames, and validated on the same patches every
`validationEvery` steps. With --secondsPerConfig the budget is wall-clock time instead (issue 28:
a batch of 16 costs more per step than one of 5): each run's steps are its seconds over its
configuration's seconds per step, measured on a few steps of a throw-away copy, every
configuration's at the first call before any run trains (the machine in one state for all), and
kept in budget.json (so a resumed run, on any CPU, keeps its steps, and a learning-rate schedule its
horizon; the seeds of a configuration share its steps). `validationsPerRun` spreads a run's
validations evenly over its steps instead of every `validationEvery`. --seeds trains each
configuration once per seed (weight initialisation and batch order; the records are the same):
run <name> for seed 0, <name>@<seed> (folder <name>-seed<seed>) for the others, and results.md
gives each configuration's mean and the spread of its seeds, the noise floor of every difference.
An entry of --configs that names its seed is that run alone (--configs=base,base@1,cosine --seeds=0:
the base's spread measured once, cosine trained once and compared against it). A configuration
that changes how records are made (the specular variance mode, the kernel size, ...) gets its own record sets, made here from the same buffer files and kept
beside the others (data/records-<name>). Runs live in runsDir/<name> and resume like any training
run; a complete one is not redone. Writes into --output:
  runs.csv     config, network, step, seconds, train loss, validation L1 of the network and of its
               noisy input, validation relMSE of the final image (one row per network and validation)
  curves.png   the validation metrics against steps and against training seconds (suspects)
  claims.png   the same for the paper's claims
  results.md   the final figures of each configuration and the CPUs they ran on
  runs/        <run>.json for each complete run: what the report reads of its folder (figures, logs'
               rows, final and whole-frame errors), so that a report, and the decision not to train it
               again, survive the folder (a new machine); a record of other settings is not used;
               budgets.json, with --secondsPerConfig, each configuration's measured step time and CPU,
               so a new machine trains the runs not yet complete to the steps the others got
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import shutil
import sys
import time
from statistics import median

if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import matplotlib.pyplot as plt  # noqa: E402  (the imports below load TensorFlow)
import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

import denoiser  # noqa: E402
import metrics  # noqa: E402
import utilities  # noqa: E402
import initialize  # noqa: E402
from initialize import Command, Config, UsageError, cpu_description, resolve_precision  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.errors import DivergedError, KpcnError  # noqa: E402
from kpcnlib.files import atomic_output, file_digest, make_folder, read_json, write_text_atomic  # noqa: E402
from kpcnlib.validation import geometric_mean_ratio, median_ratio, patch_errors, worse_share  # noqa: E402
from reports.plot_training import read_scalars  # noqa: E402

# name -> (question it answers, flag overrides). Suspects (a)-(f) and the paper's claims (issue 15).
CONFIGURATIONS: dict[str, tuple[str, dict]] = {
    "base": ("the defaults", {}),
    "float32-logits": ("(a) do bfloat16 kernel logits hurt?", {"logitsPrecision": "float32"}),
    "frame-order": ("(b) reading shards one after another (the first pipeline's order)", {"interleaveShards": 1}),
    # the base's learning rate is the paper's 1e-5; the shipped model was trained at 1e-4
    "lr-1e-4": ("(c) the shipped model's learning rate, 10x the paper's", {"learningRate": 1e-4}),
    "lr-3e-4": ("(c) a larger learning rate", {"learningRate": 3e-4}),
    "lr-split": ("(c) 1e-4 for the diffuse network, the paper's 1e-5 for the specular one",
                 {"learningRate": 1e-4, "specularLearningRate": 1e-5}),
    "delta-variance": ("(d) first-order specular variance instead of the paper's", {"specularVarianceMode": "delta"}),
    "patch-variance": ("(e) patches drawn by the spatial variance of colour and normals over the patch",
                       {"patchSampling": "patch-variance"}),
    "uniform-patches": ("(e) patches drawn uniformly", {"patchSampling": "uniform"}),
    "half-data": ("(f) half the training scenes (20 of 40), the same steps", {}),
    "dpcn": ("claim: kernel prediction converges faster and more stably than direct prediction", {"model": "DPCN"}),
    "kernel-11": ("claim: the kernel size (k = 11)", {"reconPatchSize": 11}),
    "kernel-5": ("claim: the kernel size (k = 5)", {"reconPatchSize": 5}),
    "no-decomposition": ("claim: the diffuse/specular decomposition and albedo demodulation help",
                         {"decomposition": "none"}),
    # issue 28's recipe, compared at equal wall-clock time (--secondsPerConfig)
    "batch-16": ("recipe: batches of 16 patches (the paper's 5 in the base)", {"trainBatchSize": 16}),
    "batch-32": ("recipe: batches of 32 patches", {"trainBatchSize": 32}),
    "cosine": ("recipe: 10x the paper's rate after a 200-step warm-up, then cosine decay",
               {"learningRate": 1e-4, "warmupSteps": 200, "learningRateSchedule": "cosine"}),
    # gradient norms of the shipped weights at 1e-4 (12 steps on held-out patches): diffuse 0.04-17
    # (median 1.3), specular 0.02-0.4 (median 0.1); 0.1 bounds the specular network's spikes
    "clip-1e-4": ("recipe: 10x the paper's rate with gradient-norm clipping at 0.1 (the 1e-4 collapse)",
                  {"learningRate": 1e-4, "clipGradientNorm": 0.1}),
    "no-clip": ("recipe: no gradient-norm clipping (make recipe's base clips at norm 1)", {"clipGradientNorm": 0.0}),
    "no-augmentation": ("recipe: every patch at its rendered exposure (the base exposes by up to 4 stops)",
                        {"exposureAugmentation": 0}),
    # the loss sees the patch less the kernel's margin: 45^2 of 65^2 (48% of the convolutions' pixels)
    # at the paper's size, 77^2 of 97^2 (63%) here (records of its own; 32 positions a side in a 128^2 frame)
    "patch-97": ("recipe: patches of 97x97 (the paper's 65x65 in the base)", {"patchSize": 97}),
    # the claims' base at 2400 steps: colour variances of up to 1e8 at specular fireflies drive its
    # kernel logits to +-1e5, one-hot kernels that copy the firefly onto a neighbour (findings, twelfth session)
    "log-variance": ("recipe: the networks see the colour variance as log(1 + v~) (the paper's v~ in the base)",
                     {"networkInputs": "log-variance"}),
    "log-radiance": ("recipe: the networks see the colour, its gradients and its variance in signed log",
                     {"networkInputs": "log-radiance"}),
}
# Configurations trained on a share of the training scenes (the first of each family, by name).
SCENE_SHARES = {"half-data": 0.5}
DEFAULT_CONFIGS = ("base,float32-logits,frame-order,lr-1e-4,lr-split,delta-variance,patch-variance,half-data,dpcn,"
                   "no-decomposition,kernel-11,kernel-5")
# Flags that change what a patch holds: a configuration changing one gets training and validation
# records of its own (validation patches at the same positions: sampling reads the noisy layers).
RECORD_KEYS = ("reconPatchSize", "specularVarianceMode", "decomposition")
# Flags that change only which patches are drawn, or their size: own training records, the base's
# validation patches (a fully convolutional network validates on patches of any size,
# utilities.config_for_records).
SAMPLING_KEYS = ("patchSampling", "patchSize")
NETWORKS = ("diffuse", "specular")
CSV_COLUMNS = ("config", "network", "step", "seconds", "train_loss", "validation_L1", "noisy_input_L1",
               "validation_relMSE", "validation_relMSE_ratio")

COMMAND = Command("python -m reports.experiments", __doc__)
COMMAND.flag("list", "configs", DEFAULT_CONFIGS, f"Configurations to train, of: {', '.join(CONFIGURATIONS)}; "
             "name@seed for one run of that seed alone.")
COMMAND.flag("integer", "steps", 1000, "Steps (batches of trainBatchSize patches) per configuration.", lower_bound=1)
COMMAND.flag("integer", "validationEvery", 100, "Validate every this many steps.", lower_bound=1)
COMMAND.flag("integer", "validationsPerRun", 0, "Validate this many times a run, evenly over its steps, instead "
             "of every --validationEvery steps (0: --validationEvery). With --secondsPerConfig the runs' steps "
             "differ, so each still gets as many validation points (and a validation pass costs as much "
             "in every configuration).", lower_bound=0)
COMMAND.flag("integer", "secondsPerConfig", 0, "Budget of each run in training seconds instead of --steps (0: "
             "--steps); its steps are fixed at the first call (budget.json).", lower_bound=0)
COMMAND.flag("list", "seeds", ["0"], "Seeds: each configuration trained once per seed (run <name>@<seed>).")
COMMAND.flag("integer", "maxSeconds", 0, "Stop after this many seconds in all (0: no limit); the same command "
             "resumes. A run that would start from nothing is not started when less time is left than the "
             "longest run this call trained from nothing took (with its scoring): it could not complete.",
             lower_bound=0)
COMMAND.flag("string", "trainDir", "data/train", "Buffer files of training (input/, gt/), for new record sets.")
COMMAND.flag("string", "testDir", "data/test", "Buffer files of validation (input/, gt/), for new record sets.")
COMMAND.flag("string", "recordsDir", "data/records", "Training records of the base settings (make records).")
COMMAND.flag("string", "validationDir", "data/val_records", "Validation records of the base settings.")
COMMAND.flag("string", "runsDir", "runs/experiments", "Folder of the runs, one per configuration.")
COMMAND.flag("string", "output", "docs/experiments", "Folder of runs.csv, curves.png and results.md.")
COMMAND.flag("list", "base", [], "Overrides of the base for every configuration, as flag=value pairs "
             "(e.g. numKernels=50 to screen with a narrower network on a CPU without AMX).")
COMMAND.flag("boolean", "reportOnly", False, "Only write the report from the runs so far.")
COMMAND.flag("boolean", "dropRecords", False, "Delete a configuration's own training records once all its "
             "runs are complete (a record set of the random scenes is ~12 GB; its validation records stay).")
COMMAND.flag("string", "backgroundOf", "base", "Configuration whose weights the noise-free background check "
             "runs (results.md); empty: no check.")
COMMAND.flag("boolean", "finalWeights", True, "Also evaluate every configuration's final weights on each "
             "validation patch alike and on the whole frames of --testDir (results.md).")
COMMAND.flag("string", "referenceWeights", "", "Weights (with their config beside) to score in the final weights' "
             "table beside the configurations, on the base's validation patches: e.g. weights/kpcn.weights.h5, "
             "what a configuration's run must beat to be worth shipping; empty: none.")
COMMAND.flag("integer", "backgroundSpp", 16, "Sample count of the test frames of that check.", lower_bound=1)


def split_run(run: str) -> tuple[str, int | None]:
    """A run's configuration and seed: 'kernel-11@1' -> ('kernel-11', 1); 'base' -> ('base', None),
    the seed of the base (the defaults, or --base's seed=)."""
    name, at, seed = run.partition("@")
    if at and not seed.isdigit():
        raise KpcnError(f"run '{run}': a seed is a whole number (name@seed)")
    return name, int(seed) if at else None


def run_names(command) -> list[str]:
    """The runs of --configs x --seeds, each configuration's seeds together; seed 0 is the plain name.
    An entry that names its seed (base@1) is that one run, whatever --seeds says."""
    seeds = [s.strip() for s in command.seeds if s.strip()]
    if not seeds or not all(s.isdigit() for s in seeds):
        raise KpcnError(f"--seeds: whole numbers from 0 (got {','.join(command.seeds)})")
    runs = []
    for entry in (n.strip() for n in command.configs if n.strip()):
        name, seed = split_run(entry)
        for chosen in ([seed] if seed is not None else [int(s) for s in seeds]):
            runs.append(name if chosen == 0 else f"{name}@{chosen}")
    return list(dict.fromkeys(runs))


def run_dir(run: str, command) -> str:
    name, seed = split_run(run)
    return os.path.join(command.runsDir, name if seed is None else f"{name}-seed{seed}")


def checkpoints_dir(run: str, command) -> str:
    """The folder of a run's training checkpoints (denoiser.Trainer's)."""
    return os.path.join(run_dir(run, command), denoiser.CHECKPOINTS_NAME)


def question(run: str) -> str:
    return CONFIGURATIONS[split_run(run)[0]][0]


def configuration(run: str, command, steps: int | None = None) -> Config:
    """The resolved config of one run: the defaults, the experiment's overrides, its seed, and the
    budget (`steps`, else --steps) and folders of this runner."""
    name, seed = split_run(run)
    if name not in CONFIGURATIONS:
        raise KpcnError(f"--configs: unknown configuration '{name}' (known: {', '.join(CONFIGURATIONS)})")
    overrides = base_overrides(command.base) | CONFIGURATIONS[name][1] | ({} if seed is None else {"seed": seed})
    records, validation = record_dirs(name, command)
    steps = steps or command.steps
    every = validation_every(steps, command)
    return Config.defaults(**overrides, numIterations=steps, fineTuneIterations=0,
                           validationEvery=every, summaryEvery=min(25, every),
                           checkpointEvery=every, outputDir=records, validationDir=validation,
                           checkpointDir=run_dir(run, command))


def validation_every(steps: int, command) -> int:
    """Steps between validations (and checkpoints) of a run of `steps` steps: --validationEvery, or
    with --validationsPerRun=n every ceil(steps / n), so the last validation falls on the last step."""
    if not command.validationsPerRun:
        return command.validationEvery
    return max(1, -(-steps // command.validationsPerRun))


# The denoiser flags every run's budget and folders set (configuration()), and the runner's flag for each
RUNNER_KEYS = {"numIterations": "--steps", "fineTuneIterations": "(phase 1 only)", "validationEvery": "--validationEvery",
               "summaryEvery": "--validationEvery", "checkpointEvery": "--validationEvery",
               "outputDir": "--recordsDir", "validationDir": "--validationDir", "checkpointDir": "--runsDir"}


def base_overrides(pairs: list[str]) -> dict:
    """--base's flag=value pairs, each value parsed by its denoiser flag's own parser (absl's: a
    boolean is true/false/1/0, an enum one of its values); a bad pair is a UsageError naming it.
    The values are checked together by Config."""
    fields = {f.name for f in dataclasses.fields(Config)}
    overrides = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in fields or not value:
            raise UsageError(f"--base: '{pair}' is not flag=value of a denoiser flag")
        if key in RUNNER_KEYS:
            raise UsageError(f"--base: '{key}' is set by the runner for every run ({RUNNER_KEYS[key]})")
        try:
            overrides[key] = initialize.FLAGS[key].parser.parse(value)
        except ValueError as e:   # absl's boolean parser gives (message, value)
            raise UsageError(f"--base: '{pair}': {e.args[0] if e.args else e}") from None
    return overrides


def record_dirs(name: str, command) -> tuple[str, str]:
    """Training and validation record folders of a configuration (every seed of it alike): the base
    ones, or its own when it changes how records are made (validation too when it changes what a
    patch holds)."""
    name = split_run(name)[0]
    keys = set(CONFIGURATIONS[name][1])
    own_training = bool(keys & set(RECORD_KEYS + SAMPLING_KEYS)) or name in SCENE_SHARES
    own_validation = bool(keys & set(RECORD_KEYS))
    return (f"{command.recordsDir}-{name}" if own_training else command.recordsDir,
            f"{command.validationDir}-{name}" if own_validation else command.validationDir)


def scene_subset(train_dir: str, share: float, folder: str) -> str:
    """A buffer folder (input/, gt/ of symbolic links) with the first `share` of each family's scenes.

    Frames are named <family>_<index>_<spp>spp.exr (references <family>_<index>.exr); a scene is a
    family and index, so every sample count of a chosen scene comes along. Returns the folder."""
    noisy = sorted(os.listdir(os.path.join(train_dir, "input")))
    scenes: dict[str, list[str]] = {}
    for name in noisy:
        match = re.match(r"(.+)_(\d+)_\d+spp\.exr$", name)
        if match:
            scenes.setdefault(match.group(1), []).append(match.group(2))
    chosen = {(family, index) for family, indices in scenes.items()
              for index in sorted(set(indices))[:max(1, round(share * len(set(indices))))]}
    paths = {}
    for sub in ("input", "gt"):
        names = sorted(os.listdir(os.path.join(train_dir, sub)))
        matches = [(name, re.match(r"(.+)_(\d+)(_\d+spp)?\.exr$", name)) for name in names]
        paths[sub] = [os.path.join(train_dir, sub, name) for name, match in matches
                      if match and (match.group(1), match.group(2)) in chosen]
    return link_buffers(paths, folder)


def link_buffers(paths: dict[str, list[str]], folder: str) -> str:
    """A buffer folder of symbolic links: folder/<sub>/<file name> to each path of paths[sub] (sub is
    input or gt); links already there are kept, so a second call resumes. Returns the folder."""
    for sub, sources in paths.items():
        make_folder(os.path.join(folder, sub))
        for path in sources:
            link = os.path.join(folder, sub, os.path.basename(path))
            if not os.path.lexists(link):
                os.symlink(os.path.abspath(path), link)
    return folder


def patches_per_frame(records_dir: str, config: Config, fallback: int) -> int:
    """The numPatchSamples a record set was made with (its sidecar), else `fallback` (4 for
    validation, as `make records`)."""
    samples = utilities.records_setting(records_dir, config.dataName, "numPatchSamples")
    return fallback if samples is None else int(samples)


def ensure_records(name: str, config: Config, command, train_dir: str | None = None,
                   validation: bool = True) -> None:
    """Make the record sets of a configuration that needs its own (resumable, like --mode=data):
    its training records from `train_dir` (default --trainDir, or its share of the scenes) and,
    with `validation`, its validation records where they are not the base's."""
    if train_dir is None:
        train_dir = command.trainDir
        if name in SCENE_SHARES:
            train_dir = scene_subset(command.trainDir, SCENE_SHARES[name], f"{command.trainDir}-{name}")
    # as many patches a frame as the base's record sets hold, so a configuration sees as much data
    sets = [(config.outputDir, train_dir, patches_per_frame(command.recordsDir, config, config.numPatchSamples))]
    if validation and config.validationDir != command.validationDir:
        sets.append((config.validationDir, command.testDir, patches_per_frame(command.validationDir, config, 4)))
    # the records of every seed are the base seed's: seeds differ in initialisation and batch order only
    seed = base_overrides(command.base).get("seed", Config.defaults().seed)
    for folder, source, samples in sets:
        data = config.replace(outputDir=folder, inputDir=os.path.join(source, "input"),
                              gtDir=os.path.join(source, "gt"), numPatchSamples=samples, seed=seed)
        # resumable and quick when complete: only frames not yet in a shard are read
        utilities.GenerateTrainingData(data, framesPerShard=data.framesPerShard, progress=False, wait=True)


def has_own_records(config: Config, command) -> bool:
    return config.outputDir != command.recordsDir


def drop_records(name: str, command) -> None:
    """--dropRecords: delete the training records of a configuration whose runs (every seed) are all
    complete, when they are its own (never the base's, never validation records: the report reads
    those). A larger budget later makes them again (resumable)."""
    import shutil   # only here

    config = configuration(name, command)
    if has_own_records(config, command) and os.path.isdir(config.outputDir):
        shutil.rmtree(config.outputDir)
        print(f"{name}: its runs are complete; its training records {config.outputDir} deleted (--dropRecords)",
              flush=True)


CALIBRATION_STEPS = (2, 6)   # steps of the throw-away copy: warm-up (tracing, the shuffle buffer), then timed


def seconds_per_step(config: Config) -> float:
    """A configuration's training seconds per step on this machine: CALIBRATION_STEPS of a copy of
    the run in a temporary folder (its records, its batch size, its precision), data wait included."""
    import tempfile   # only here: the calibration's folder

    with tempfile.TemporaryDirectory(prefix="kpcn-calibration-") as folder:
        copy = config.replace(checkpointDir=folder, validationDir=None, checkpointEvery=10 ** 9)
        trainer = denoiser.Trainer(copy)
        dataset, _ = utilities.InputExr(copy.outputDir, copy, training=True, shuffleBuffer=copy.shuffleBuffer)
        return trainer.seconds_per_step(dataset, *CALIBRATION_STEPS)[0]


def budget_steps(run: str, config: Config, command) -> int:
    """The steps of a run: --steps, or with --secondsPerConfig its seconds over the seconds per step
    of its configuration, measured once (budget.json in the folder of the configuration's first seed,
    copied to each other seed's: the seeds of a configuration train the same steps, so their spread
    is the seeds' alone; a new --secondsPerConfig rescales the same measurement)."""
    if not command.secondsPerConfig:
        return command.steps
    measured = measured_budget(run, command)
    if measured is None:
        measured = with_steps({"secondsPerStep": measure_step_seconds(run, config, command), "cpu": cpu_description()},
                              command)
    keep_budget(split_run(run)[0], measured, command)
    text = json.dumps(measured, indent=2) + "\n"
    for folder in dict.fromkeys((run_dir(split_run(run)[0], command), config.checkpointDir)):
        budget = os.path.join(folder, "budget.json")
        if not os.path.exists(budget) or open(budget).read() != text:   # written once per new budget
            make_folder(folder)
            write_text_atomic(budget, text)
    return measured["steps"]


BUDGETS = "budgets.json"   # in --output's RECORDS: each configuration's measured step time, kept


def kept_budgets(command) -> dict[str, dict]:
    """BUDGETS in --output's RECORDS: {configuration: {"secondsPerStep", "cpu"}}, or {}."""
    path = os.path.join(command.output, RECORDS, BUDGETS)
    return read_json(path) if os.path.exists(path) else {}


def keep_budget(configuration_name: str, measured: dict, command) -> None:
    """Add a configuration's step time to BUDGETS (beside the run records, committed with them), so
    that a configuration whose runs had not completed when the machine went is given the same steps
    on the next one, measured where the others were, instead of the new machine's seconds' worth."""
    budgets = kept_budgets(command)
    entry = {key: measured[key] for key in ("secondsPerStep", "cpu")}
    if budgets.get(configuration_name) != entry:
        budgets[configuration_name] = entry
        make_folder(os.path.join(command.output, RECORDS))
        write_text_atomic(os.path.join(command.output, RECORDS, BUDGETS),
                          json.dumps(dict(sorted(budgets.items())), indent=2) + "\n")


def measured_budget(run: str, command) -> dict | None:
    """The budget.json of a run's configuration at --secondsPerConfig, without measuring: its first
    seed's folder's, or where that folder is gone, its record's, or else the configuration's entry in
    BUDGETS; None where none has one."""
    first_seed = split_run(run)[0]
    path = os.path.join(run_dir(first_seed, command), "budget.json")
    measured = read_json(path) if os.path.exists(path) else recorded_file(first_seed, command, "budget.json")
    if measured is None:
        measured = kept_budgets(command).get(first_seed)
    return None if measured is None else with_steps(measured, command)


def with_steps(measured: dict, command) -> dict:
    """A measured step time with the budget it gives: --secondsPerConfig over the seconds per step."""
    return measured | {"secondsPerConfig": command.secondsPerConfig,
                       "steps": max(1, round(command.secondsPerConfig / measured["secondsPerStep"]))}


CALIBRATION_FRAMES = 8   # frames of the records a configuration is timed on before its own are made


def frame_sample(train_dir: str, count: int, folder: str) -> str:
    """A buffer folder (input/, gt/ of symbolic links) with the first `count` noisy frames of
    train_dir by name and their references. Returns the folder."""
    frames = utilities.list_frames(os.path.join(train_dir, "input"), os.path.join(train_dir, "gt"))[:count]
    return link_buffers({"input": [noisy for noisy, _ in frames],
                         "gt": list(dict.fromkeys(reference for _, reference in frames))}, folder)


def measure_step_seconds(run: str, config: Config, command) -> float:
    """seconds_per_step of a run's configuration: on its records, or where it needs its own and they
    are not made yet, on records of the same settings from CALIBRATION_FRAMES frames in a temporary
    folder (the step time depends on the patches' shapes, not on which scenes they show; the full
    set is made when the run trains, so only one configuration's own records are on disk at a time)."""
    if not has_own_records(config, command) or os.path.exists(
            os.path.join(config.outputDir, f"{config.dataName}.json")):
        return seconds_per_step(config)
    import tempfile   # only here: the calibration's records

    with tempfile.TemporaryDirectory(prefix="kpcn-calibration-records-") as folder:
        subset = frame_sample(command.trainDir, CALIBRATION_FRAMES, os.path.join(folder, "buffers"))
        sample = config.replace(outputDir=os.path.join(folder, "records"))
        ensure_records(split_run(run)[0], sample, command, train_dir=subset, validation=False)
        return seconds_per_step(sample)


def measure_budgets(names: list[str], command) -> None:
    """With --secondsPerConfig, every configuration's step time measured before any run trains, so
    all are measured on the machine in the same state (a later first call could share the CPU with
    other work and get fewer steps)."""
    if not command.secondsPerConfig:
        return
    for name in names:
        budget_steps(name, configuration(name, command), command)


def run_is_complete(name: str, command) -> bool:
    """Whether a run has trained its whole budget (--steps, or its budget.json's steps), in its folder
    or, where the folder is gone, by its record (run_json)."""
    if run_json(name, command, DIVERGED) is not None:
        return True   # a result: trained again from its last good checkpoint it would diverge again
    done = run_json(name, command, "training.json") or {}
    if command.secondsPerConfig:
        budget = run_json(name, command, "budget.json")
        steps = budget["steps"] if budget is not None else None
    else:
        steps = command.steps
    return bool(done.get("complete")) and steps is not None and done.get("steps", 0) >= steps


DIVERGED = "diverged.json"   # in a run's folder: the step at which its training diverged, and the error


def finished(name: str, command) -> bool:
    """Complete and not diverged: the runs that the tables by seed compare and whose final weights
    and checkpoints are scored (a partial run's weights would be scored again at every call)."""
    return run_is_complete(name, command) and run_json(name, command, DIVERGED) is None

# The dtype policy weights are scored in (final weights, whole frames, reference, background check):
# float32 on every machine, so that two seeds scored on different CPUs (mixed bfloat16 is what `auto`
# picks on an AMX Xeon) differ by their weights alone. Validation during training stays in the run's own.
SCORING_PRECISION = "float32"


def checkpoint_step(path: str | None) -> int:
    """The step of a trainer checkpoint path (ckpt-<step>); 0 for None (no checkpoint yet)."""
    return int(path.rsplit("-", 1)[1]) if path else 0


def run(name: str, command, deadline: float | None) -> bool:
    """Train one run to its budget (or until `deadline`, a time.monotonic() value: the time its
    records take to make counts). True when it is complete, or diverged (DIVERGED in its folder)."""
    config = configuration(name, command)
    steps = budget_steps(name, config, command)
    if steps != config.numIterations:   # a wall-clock budget: the same run at its measured steps
        config = configuration(name, command, steps)
    if run_is_complete(name, command):
        return True   # complete for this budget; a larger one continues the run from its last checkpoint
    if has_own_records(config, command):
        ensure_records(split_run(name)[0], config, command)
    if deadline is not None:
        left = deadline - time.monotonic()
        if left < 1:
            return False
        config = config.replace(maxTrainSeconds=int(left))
    print(f"== {name}: {question(name)} ({config.numIterations} steps)", flush=True)
    # which CPU and dtype policy trained which steps: a line as the call starts (a call that its
    # session ends writes no other) and one as it returns
    call = {"cpu": cpu_description(), "precision": resolve_precision(config.precision)}
    make_folder(config.checkpointDir)
    hardware = os.path.join(config.checkpointDir, "hardware.jsonl")
    append_line(hardware, json.dumps(call | {"fromStep": checkpoint_step(tf.train.latest_checkpoint(
        checkpoints_dir(name, command)))}))
    try:
        summary = denoiser.train(config)
    except DivergedError as e:
        # a configuration that diverges is a finding (the paper's claim about DPCN is one), not the
        # end of the other runs: recorded, reported, and not trained again (delete the file to retry)
        write_text_atomic(os.path.join(config.checkpointDir, DIVERGED),
                          json.dumps({"step": e.step, "error": str(e), "cpu": cpu_description()}, indent=2) + "\n")
        print(f"{name}: diverged at step {e.step}; recorded in {DIVERGED}, the other runs go on", flush=True)
        return True
    append_line(hardware, json.dumps(call | {"steps": summary["steps"], "seconds": summary["seconds"]}))
    return bool(summary["complete"])


def append_line(path: str, line: str) -> None:
    """Add a line to a small text file atomically (the file rewritten whole): a kill leaves the old
    lines or all of them, never a partial last one."""
    old = open(path).read() if os.path.exists(path) else ""
    write_text_atomic(path, old + ("" if not old or old.endswith("\n") else "\n") + line + "\n")


# --- the report ---------------------------------------------------------------------------------

def rows_of_run(name: str, run_dir: str) -> list[dict]:
    """runs.csv rows of one run, from its TensorBoard logs (the last value of a step wins, as a
    resumed run rewrites the steps after its checkpoint)."""
    log_dir = os.path.join(run_dir, "logs")
    if not os.path.isdir(log_dir):
        return []
    scalars = {tag: dict(points) for tag, points in read_scalars(log_dir).items()}
    seconds = sorted(scalars.get("time/train_seconds", {}).items())
    rows = []
    ratios = scalars.get("validation/relMSE_ratio_to_noisy", {})
    for step, relmse in sorted(scalars.get("validation/relMSE", {}).items()):
        # seconds at the step: the time logged at the last summary at or before it
        elapsed = max((s for t, s in seconds if t <= step), default=float("nan"))
        for network in NETWORKS:
            rows.append({"config": name, "network": network, "step": step, "seconds": round(elapsed, 1),
                         "train_loss": scalars.get(f"loss/{network}", {}).get(step, float("nan")),
                         "validation_L1": scalars[f"validation/{network}_L1"][step],
                         "noisy_input_L1": scalars[f"validation/{network}_L1_noisy_input"][step],
                         "validation_relMSE": relmse,
                         # the geometric mean over patches of the final image's relMSE over the noisy
                         # one's (kpcnlib.validation; logged since the ratio existed, NaN before)
                         "validation_relMSE_ratio": ratios.get(step, float("nan"))})
    return rows


def write_report(names: list[str], command) -> list[dict]:
    make_folder(command.output)
    rows = [row for name in names for row in run_rows(name, command)]
    text = io.StringIO()
    writer = csv.DictWriter(text, CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(os.path.join(command.output, "runs.csv"), text.getvalue())
    # one figure for the suspects of the stall, one for the paper's claims; the base in both
    for figure_name, kind in (("curves.png", "suspect"), ("claims.png", "claim")):
        group = [r for r in rows if split_run(r["config"])[0] == "base" or kind_of(r["config"]) == kind]
        if group:
            plot(group, os.path.join(command.output, figure_name))
    write_text_atomic(os.path.join(command.output, "results.md"), results_table(rows, names, command))
    return rows


def kind_of(name: str) -> str:
    """'claim' for a configuration testing one of the paper's claims, 'suspect' for the others."""
    return "claim" if question(name).startswith("claim") else "suspect"


def plot(rows: list[dict], path: str) -> None:
    """The validation curves of the runs in `rows`: one colour a configuration, its seeds 1, 2, ...
    dotted beside seed 0's solid line."""
    names = list(dict.fromkeys(row["config"] for row in rows))
    configurations = list(dict.fromkeys(split_run(name)[0] for name in names))
    colours = {name: f"C{configurations.index(split_run(name)[0]) % 10}" for name in names}
    metrics = [("validation_L1", "diffuse", "diffuse network: validation L1"),
               ("validation_L1", "specular", "specular network: validation L1"),
               ("validation_relMSE", "diffuse", "final image: validation relMSE"),
               ("validation_relMSE_ratio", "diffuse", "final image: relMSE ratio to noisy (geometric mean)")]
    figure, axes = plt.subplots(2, 4, figsize=(22, 8))
    for column, (metric, network, title) in enumerate(metrics):
        for row_index, x_key in enumerate(("step", "seconds")):
            ax = axes[row_index][column]
            for name in names:
                points = [(r[x_key], r[metric]) for r in rows if r["config"] == name and r["network"] == network
                          and r[metric] > 0]   # no-decomposition's diffuse component is zero
                if points:
                    ax.semilogy(*zip(*points), "o-" if split_run(name)[1] is None else "o:", color=colours[name],
                                markersize=3, label=name)
            if metric == "validation_L1":   # what an identity kernel scores: the noisy input, once per
                # set of validation patches (a kernel size crops its own region: its noisy L1 is its own)
                shown = set()
                for name in names:
                    noisy = [(r[x_key], r["noisy_input_L1"]) for r in rows if r["network"] == network
                             and r["config"] == name]
                    level = round(noisy[0][1], 6) if noisy else None
                    if level is None or level in shown or level <= 0:
                        continue
                    first = not shown
                    shown.add(level)
                    ax.semilogy(*zip(*noisy), "--", color="k" if first else colours[name], linewidth=0.8,
                                label="noisy input" + ("" if first else f" ({split_run(name)[0]})"))
            ax.set_xlabel("step (batch of 5 patches)" if x_key == "step" else "training seconds")
            ax.set_title(title)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    figure.tight_layout()
    with atomic_output(path, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=100)
    plt.close(figure)


# (config, network) pairs whose network trains exactly alike (same data, seed and learning rate;
# phase 1 trains the networks independently): their difference is the run-to-run spread of
# TensorFlow's CPU training (oneDNN's reductions are not bitwise reproducible), the noise floor.
REPLICATES = ((("base", "diffuse"), ("delta-variance", "diffuse")),
              (("base", "specular"), ("lr-split", "specular")),
              (("lr-1e-4", "diffuse"), ("lr-split", "diffuse")))

SMOOTHING = 3   # validations summarised in the table by their median: one validation's relMSE can be 10x the next


def figures_at(rows: list[dict], step: int) -> dict | None:
    """Median over the SMOOTHING validations up to `step` of each network's L1 and of relMSE."""
    steps = sorted({r["step"] for r in rows if r["step"] <= step})[-SMOOTHING:]
    if not steps or steps[-1] != step:
        return None
    figures = {"seconds": max(r["seconds"] for r in rows if r["step"] == step),
               "relMSE": median([r["validation_relMSE"] for r in rows if r["step"] in steps and r["network"] == "diffuse"]),
               "relMSERatio": median([r["validation_relMSE_ratio"] for r in rows
                                      if r["step"] in steps and r["network"] == "diffuse"])}
    for network in NETWORKS:
        mine = [r for r in rows if r["step"] in steps and r["network"] == network]
        figures[network] = median([r["validation_L1"] for r in mine])
        figures[network + "_noisy"] = median([r["noisy_input_L1"] for r in mine])
    return figures


def mean_and_spread(values: list[float]) -> tuple[float, float] | None:
    """The mean of the seeds' figures and their spread, (largest - smallest) / smallest; None where
    every figure is 0: a network the configuration does not have (no-decomposition's diffuse one)."""
    if all(value == 0 for value in values):
        return None
    low = min(values)
    return float(np.mean(values)), (max(values) - low) / low if low > 0 else float("inf")


def seed_lines(runs: dict[str, list[dict]], last_steps: dict[str, int], title: str | None = None,
               what: str = "At each run's last step") -> list[str]:
    """Each configuration trained with several seeds: the mean of its runs' validation figures at
    the given steps (their last ones) and the spread of the seeds (seed_table)."""
    figures = {run: figures_at(runs[run], step) for run, step in last_steps.items()}
    keys = (("diffuse", "diffuse L1"), ("specular", "specular L1"), ("relMSE", "relMSE"),
            ("relMSERatio", "relMSE ratio"))
    return seed_table(title or "Seeds: each configuration's mean and the spread of its seeds",
                      what, {run: f for run, f in figures.items() if f is not None}, keys,
                      incomparable=lambda name, key: key in NETWORKS and other_l1(name))


# Overrides whose networks' L1 is not the base's figure: of other pixels (a kernel size crops its
# patches to a region of its own) or of another space (one network on the whole colour). DPCN's
# networks predict the base's targets (albedo-divided diffuse, log specular) on the base's crop, so
# their L1 is the base's figure (the paper compares the two networks' training losses).
OTHER_L1 = ("reconPatchSize", "decomposition")


def other_l1(name: str) -> bool:
    """Whether a configuration's validation L1 measures other pixels or another space than the base's."""
    return overrides_any(name, OTHER_L1)


def overrides_any(name: str, keys) -> bool:
    """Whether configuration `name` (a CONFIGURATIONS key, not a run name) overrides any of the flags `keys`."""
    return name in CONFIGURATIONS and any(key in CONFIGURATIONS[name][1] for key in keys)


def other_component(name: str) -> bool:
    """Whether a configuration's networks denoise other components than the base's (one network on
    the whole colour): their ratios to the noisy input, normalised as they are, are of another
    image, and only the final image's compares with the base."""
    return overrides_any(name, ("decomposition",))


def early_step(runs: dict[str, list[dict]], names) -> int | None:
    """The validation step that every run of `names` has nearest a third of the shortest of them
    (how fast a configuration learns: the paper's KPCN-against-DPCN claim), None where there is
    none before their last."""
    if not names:
        return None
    common = set.intersection(*({r["step"] for r in runs[name]} for name in names))
    ends = min(max(r["step"] for r in runs[name]) for name in names)
    earlier = sorted(step for step in common if step < ends)
    return min(earlier, key=lambda step: abs(step - ends / 3)) if earlier else None


def seed_groups(figures: dict) -> dict[str, list]:
    """Run name -> value, grouped by configuration (its seeds' runs): configuration -> [value, ...]."""
    groups: dict[str, list] = {}
    for run, values in figures.items():
        groups.setdefault(split_run(run)[0], []).append(values)
    return groups


def separation(difference: float, bracket: float) -> str:
    """A difference of means against its bracket (the larger spread): the table's verdict; none where
    either is not finite (a mean beyond float32's range: a diverging DPCN's relMSE of 1e74)."""
    if not (math.isfinite(difference) and math.isfinite(bracket)):
        return "not finite, no verdict"
    return "separates" if abs(difference) > bracket else "inside the spread"


def change(difference: float) -> str:
    """A relative difference of means: a percentage, or as a factor from 10x up (+1294614% is 1.29e+04x)."""
    return f"{difference:+.0%}" if abs(difference) < 9 or not math.isfinite(difference) else f"{difference + 1:.3g}x"


def figure(value: float, decimals: int) -> str:
    """A table's figure: `decimals` places below 1e4, three significant digits above (a diverging
    run's 1e10 frame ratios and 1e74 relMSE stay one short cell)."""
    return f"{value:.{decimals}f}" if abs(value) < 1e4 or not math.isfinite(value) else f"{value:.2e}"


def seed_table(title: str, what: str, figures: dict[str, dict], keys: tuple[tuple[str, str], ...],
               incomparable=lambda name, key: False) -> list[str]:
    """A markdown table of the configurations among `figures` (run name -> {key: value}) once one of
    them has more than one seed: each key's mean over the seeds and their spread, (largest - smallest)
    / smallest ("—" for one seed); then each configuration against the base: the relative difference
    of the means beside the larger of the two spreads, a configuration of one seed beside the base's
    (a difference inside it is not a finding), "not comparable" where incomparable(configuration,
    key). [] where no configuration has two seeds."""
    groups = seed_groups(figures)
    if not any(len(group) > 1 for group in groups.values()):
        return []
    summary = {name: {key: mean_and_spread([f[key] for f in group]) for key, _ in keys}
               for name, group in groups.items()}
    lines = [f"## {title}", "",
             f"{what}; spread = (largest - smallest) / smallest over the seeds (— for one seed). Against "
             "the base: the relative difference of the means, and in brackets the larger of the two "
             "configurations' spreads (for a configuration of one seed, the base's); a difference inside its "
             "bracket does not separate the two. \"not comparable\": an L1 of other pixels or of another space than "
             "the base's (a kernel size's own crop, one network on the whole colour): the relMSE ratio "
             "compares those (DPCN's networks predict the base's targets on its crop: their L1 compares). "
             "\"not finite, no verdict\": a mean beyond float32's range (a diverging run's).", "",
             "| config | seeds | " + " | ".join(f"{label} mean (spread)" for _, label in keys) + " | "
             + " | ".join(f"{label} vs base" for _, label in keys) + " |",
             "|---|---|" + "---|" * (2 * len(keys))]
    for name, means in summary.items():
        single = len(groups[name]) == 1   # one seed: no spread of its own (mean_and_spread gives 0)
        cells = ["—" if means[key] is None else f"{figure(means[key][0], 4)} ({'—' if single else f'{means[key][1]:.0%}'})"
                 for key, _ in keys]
        if "base" in summary and name != "base":
            base = summary["base"]
            for key, _ in keys:
                if means[key] is None or base[key] is None:
                    cells.append("—")
                    continue
                if incomparable(name, key):
                    cells.append("not comparable")
                    continue
                difference, bracket = means[key][0] / base[key][0] - 1, max(means[key][1], base[key][1])
                cells.append(f"{change(difference)} ({bracket:.0%}): {separation(difference, bracket)}")
        else:
            cells += [""] * len(keys)
        lines.append(f"| {name} | {len(groups[name])} | " + " | ".join(cells) + " |")
    return lines + [""]


def replicate_lines(runs: dict[str, list[dict]]) -> list[str]:
    """The run-to-run spread: each REPLICATES pair's validation L1 at the steps both reached."""
    lines = ["## Run-to-run spread", "",
             "Pairs of runs in which one network trains exactly alike (same records, seeds and learning rate), "
             "so that they differ only by the non-reproducible rounding of TensorFlow's CPU kernels. Their "
             "difference is the noise floor of every comparison above.", "",
             "| network | runs | validation L1 at each step (first / second) | largest relative difference |",
             "|---|---|---|---|"]
    found = False
    for (a, network), (b, _) in REPLICATES:
        if a not in runs or b not in runs:
            continue
        first = {r["step"]: r["validation_L1"] for r in runs[a] if r["network"] == network}
        second = {r["step"]: r["validation_L1"] for r in runs[b] if r["network"] == network}
        steps = sorted(set(first) & set(second))
        if not steps:
            continue
        found = True
        shown = [t for t in steps if t % 500 == 0] or steps[-1:]
        spread = max(abs(first[t] - second[t]) / min(first[t], second[t]) for t in steps if t >= 500) \
            if steps[-1] >= 500 else float("nan")
        lines.append(f"| {network} | {a}, {b} | " + ", ".join(f"{t}: {first[t]:.4f} / {second[t]:.4f}" for t in shown)
                     + f" | {spread:.0%} (steps 500+) |")
    return lines + [""] if found else []


def validation_schedule(command) -> str:
    if command.validationsPerRun:
        return f"{command.validationsPerRun} validations a run, evenly over its steps"
    return f"every {command.validationEvery} steps"


def results_table(rows: list[dict], names: list[str], command) -> str:
    runs = {name: [r for r in rows if r["config"] == name] for name in names}
    last_steps = {name: max(r["step"] for r in mine) for name, mine in runs.items() if mine}
    common = min(last_steps.values(), default=0)
    lines = ["# Experiments at an equal budget", "",
             f"Phase 1 only, batches of {Config.defaults().trainBatchSize} patches, the same seeds and validation "
             "patches for every configuration (`python -m reports.experiments`; CPU below). Validation L1 of each "
             "network in its own space (the noisy input's in brackets: what an identity kernel scores), relMSE "
             "of the final image, and its relMSE ratio (the geometric mean over patches of the final image's "
             "relMSE over the noisy image's: 1 = no denoising; every patch weighs alike, and it is the one figure "
             "comparable across KPCN, DPCN, kernel sizes and no decomposition, whose networks work in other "
             f"spaces), each the median of the last {SMOOTHING} validations ({validation_schedule(command)}) "
             "up to the step shown. The relMSE of one validation pass is "
             "dominated by a few dark, noisy pixels and can change tenfold from one pass to the next (see "
             "runs.csv): relMSE differences under a factor of two are not findings; the L1s and the ratio decide.", ""]
    if command.base:   # what every configuration, the base included, changes from the denoiser's defaults
        lines += ["Every configuration here is the denoiser's defaults with " + ", ".join(
            f"`{key}={value}`" for key, value in base_overrides(command.base).items())
            + " (`--base`), then its own overrides.", ""]
    for title, at_step in ((f"At {common} steps (every configuration)", lambda name: common),
                           ("At the last step of each run", lambda name: last_steps[name])):
        lines += [f"## {title}", "",
                  "| config | question | steps | seconds | diffuse L1 (noisy) | specular L1 (noisy) | relMSE | "
                  "relMSE ratio |", "|---|---|---|---|---|---|---|---|"]
        for name in names:
            figures = figures_at(runs[name], at_step(name)) if name in last_steps else None
            if figures is None:
                lines.append(f"| {name} | {question(name)} | not run | | | | | |")
                continue
            lines.append(f"| {name} | {question(name)} | {at_step(name)} | {figures['seconds']:.0f} | "
                         f"{figure(figures['diffuse'], 4)} ({figures['diffuse_noisy']:.4f}) | "
                         f"{figure(figures['specular'], 4)} ({figures['specular_noisy']:.4f}) | "
                         f"{figure(figures['relMSE'], 4)} | {figure(figures['relMSERatio'], 4)} |")
        lines.append("")
    diverged = {name: record for name in names if (record := run_json(name, command, DIVERGED)) is not None}
    if diverged:
        lines += ["## Runs that diverged", "",
                  "Their optimised loss or a gradient norm became non-finite; the tables above show them at their "
                  "last validation before it, and they are not trained again.", ""]
        lines += [f"- {name}: at step {record['step']}" for name, record in diverged.items()] + [""]
    finished_runs = {name: step for name, step in last_steps.items() if finished(name, command)}
    lines += seed_lines(runs, finished_runs)
    if (early := early_step(runs, list(finished_runs))) is not None:
        lines += seed_lines(runs, {name: early for name in finished_runs},
                            f"Seeds at step {early}: how fast each configuration learns",
                            f"At step {early}, a third of the way (the same step for every run)")
    if len(finished_runs) < len(last_steps) and any(len(group) > 1 for group in seed_groups(last_steps).values()):
        lines += ["Left out of the tables by seed (not complete, or diverged): "
                  + ", ".join(f"{name} (step {step})" for name, step in last_steps.items() if name not in finished_runs),
                  ""]
    lines += replicate_lines(runs)
    # precision: with --precision=auto a run trains in mixed bfloat16 on an AMX Xeon and in float32 on
    # an AVX2-only CPU (where bfloat16's gradients are ~20x slower); a comparison across them says so here
    lines += ["Hardware (per training call: its steps, CPU and the dtype policy it trained in; \"?\" where the "
              "call ended with its session, after its last checkpoint):", ""]
    policies = {}
    for name in names:
        calls = training_calls(run_hardware(name, command))
        if calls:
            described = [f"{c.get('fromStep', '?')}–{c.get('steps', '?')} {c['cpu']}"
                         + (f" ({c['precision']})" if "precision" in c else "") for c in calls]
            policies[name] = {c["precision"] for c in calls if "precision" in c}
            lines.append(f"- {name}: {'; '.join(described)} ({len(calls)} call(s))"
                         + (" **trained in more than one dtype policy**" if len(policies[name]) > 1 else ""))
    confounds = precision_confounds(policies)
    if confounds:
        lines += ["", "Configurations that trained in another dtype policy than the base (their difference from the "
                  "base may be the dtype's as well as the configuration's):", ""] + confounds
    return "\n".join(lines) + "\n"


def precision_confounds(policies: dict[str, set[str]]) -> list[str]:
    """Run name -> the dtype policies its training calls used: a line for each configuration (its
    seeds together) whose policies are not the base's, [] where all agree or the base is unknown.
    A configuration trained wholly in mixed bfloat16 beside a float32 base is flagged here, which the
    per-run "more than one dtype policy" cannot see."""
    groups: dict[str, set[str]] = {}
    for run, used in policies.items():
        groups.setdefault(split_run(run)[0], set()).update(used)
    base = groups.get("base")
    if not base:
        return []
    return [f"- **{name}: {', '.join(sorted(used))}; the base: {', '.join(sorted(base))}**"
            for name, used in groups.items() if name != "base" and used and used != base]


def training_calls(entries: list[dict]) -> list[dict]:
    """The training calls of a run's hardware.jsonl: a call writes a line with its fromStep as it
    starts and one with its steps as it returns (an older call only the second); a start line
    without its end is a call that ended with its session."""
    calls = []
    for entry in entries:
        if "fromStep" in entry:
            calls.append(dict(entry))
        elif calls and "fromStep" in calls[-1] and "steps" not in calls[-1]:
            calls[-1].update(entry)
        else:
            calls.append(dict(entry))
    return calls


def final_weights_lines(names: list[str], command) -> list[str]:
    """A table of every configuration's final weights by the patch-weighted ratio of its L1 to the noisy input's,
    and of the --backgroundOf configuration's validation L1 per family (where the run's L1 comes from)."""
    lines = ["## The final weights, every validation patch alike", "",
             "Each configuration's final weights on the validation patches: the geometric mean over patches "
             "of the network's L1 divided by the noisy input's L1 (1 = no denoising, lower is better), and the "
             "same of the final image's relMSE (eq. 4's output against the reference, over the noisy image's: "
             "the one figure comparable across KPCN, DPCN, kernel sizes and no decomposition, whose networks "
             "work in other spaces). Unlike the validation L1 above, which the brightest frames decide, this "
             "weighs every patch alike. Beside it the median over patches of the final image's ratio: the "
             "typical patch, which the few patches whose firefly a one-hot kernel copies onto a neighbour "
             "(ratios of 1e7 and more) cannot move, while they can move the geometric mean 2.5x "
             "(docs/experiments/findings.md, eleventh session). Last, the share of patches whose final "
             "image is worse than their noisy input (ratio above 1): that tail, counted.", "",
             "| config | steps | diffuse ratio | specular ratio | final relMSE ratio | final relMSE median ratio "
             "| patches worse than noisy |",
             "|---|---|---|---|---|---|---|"]
    columns = NETWORKS + ("final",)

    def row(label: str, steps, result: dict) -> dict:
        """The table's row of one set of weights; returns its geometric-mean ratios (the ratio
        validation and shipping use: a component absent from a patch counts 1) and, as "finalMedian",
        the median over patches of the final image's ratio."""
        geometric = {n: geometric_mean_ratio(result[n], result[n + "Noisy"]) for n in columns}
        geometric["finalMedian"] = median_ratio(result["final"], result["finalNoisy"])
        lines.append(f"| {label} | {steps} | {figure(geometric['diffuse'], 3)} | {figure(geometric['specular'], 3)} | "
                     f"{figure(geometric['final'], 3)} | {figure(geometric['finalMedian'], 3)} | "
                     f"{worse_share(result['final'], result['finalNoisy']):.1%} |")
        return geometric

    if command.referenceWeights:   # its row first, outside the seeds' table, at the base's stops as the runs
        try:
            result = reference_errors(command)
            row(f"`{command.referenceWeights}` (--referenceWeights)", "—", result)
        except KpcnError as e:   # weights of other settings than the base's validation patches
            lines.append(f"(--referenceWeights not scored: {e})")
    errors, ratios = {}, {}
    for name in names:
        if not finished(name, command):   # partial weights are scored once the run completes, never twice
            continue
        result = absolute_errors(name, command)
        if result is None:
            continue
        errors[name] = result
        steps = run_json(name, command, "training.json")["steps"]
        geometric = row(name, steps, result)
        # a network the configuration does not have (no-decomposition's diffuse one) has ratio 1 on every
        # patch: 0 in the seeds' table, which shows it as "—"
        ratios[name] = {n: geometric[n] if any(np.array(result[n + "Noisy"]) > 0) else 0.0 for n in columns}
        ratios[name]["finalMedian"] = geometric["finalMedian"]
    lines += [""] + seed_table(
        "The final weights by seed: each configuration's mean and the spread of its seeds",
        "The ratios of the table above", ratios,
        (("diffuse", "diffuse ratio"), ("specular", "specular ratio"), ("final", "final relMSE ratio"),
         ("finalMedian", "final relMSE median ratio")),
        incomparable=lambda name, key: key in NETWORKS and other_component(name))[:-1]
    chosen = command.backgroundOf
    if chosen in errors and len(set(errors[chosen]["family"])) > 1:   # one family (the random scenes): nothing to split
        lines += ["", f"Where the validation L1 of `{chosen}` comes from: its mean absolute error per family "
                  "(the noisy input's in brackets) and each family's share of the mean over all patches.", "",
                  "| family | patches | diffuse L1 (noisy) | share | specular L1 (noisy) | share |",
                  "|---|---|---|---|---|---|"]
        absolute = errors[chosen]
        families = sorted(set(absolute["family"]))
        total = {n: sum(absolute[n]) for n in NETWORKS}
        for family in families:
            mine = [i for i, f in enumerate(absolute["family"]) if f == family]
            cells = []
            for network in NETWORKS:
                error = np.mean([absolute[network][i] for i in mine])
                noisy = np.mean([absolute[network + "Noisy"][i] for i in mine])
                share = sum(absolute[network][i] for i in mine) / total[network]
                cells.append(f"{error:.4f} ({noisy:.4f}) | {share:.0%}")
            lines.append(f"| {family} | {len(mine)} | " + " | ".join(cells) + " |")
    return lines + [""]


WHOLE_FRAMES = "whole_frames.json"   # in a run's folder: whole_frame_errors of each checkpoint, kept


def checkpoint_weights(name: str, command, folder: str, wanted=lambda step, written: True
                       ) -> list[tuple[int, str | None, float]]:
    """The run's last SMOOTHING checkpoints at its checkpointEvery and its last step (the steps of the
    curves' last validations, the same steps in every run of a budget, whose last step need not be a
    multiple of checkpointEvery: 4,001 steps validate at 801, ..., 3204 and 4001; not the one a
    time-limited call saves at its own step, which the trainer keeps too, with four others):
    [(step, weights path, the checkpoint's modification time)], oldest first. Those
    for which wanted(step, written) is true are written as weights files into `folder`, each with
    the run's config beside it; the others get None for a path (the model is loaded only if one is
    wanted)."""
    run = run_dir(name, command)
    final = os.path.join(run, denoiser.WEIGHTS_NAME)
    state = tf.train.get_checkpoint_state(checkpoints_dir(name, command))
    if state is None or not os.path.exists(final):
        return []
    flags = read_json(os.path.join(run, "config.json"))["flags"]
    every, last = flags["checkpointEvery"], flags.get("numIterations", 0) + flags.get("fineTuneIterations", 0)
    regular = [path for path in state.all_model_checkpoint_paths
               if checkpoint_step(path) % every == 0 or checkpoint_step(path) == last]
    model, chosen = None, []
    for path in regular[-SMOOTHING:]:
        step, written = checkpoint_step(path), os.path.getmtime(path + ".index")
        weights = None
        if wanted(step, written):
            model = model or denoiser.load_model(final, SCORING_PRECISION)[0]
            tf.train.Checkpoint(model=model).restore(path).expect_partial()   # the weights, not the optimisers
            weights = os.path.join(folder, f"ckpt-{step}.weights.h5")
            model.save_weights(weights)
            shutil.copy(denoiser.config_path_for_weights(final), denoiser.config_path_for_weights(weights))
        chosen.append((step, weights, written))
    return chosen


def whole_frame_errors(name: str, command) -> dict | None:
    """A run's weights at each of its last SMOOTHING checkpoints on every whole frame of --testDir (the
    frames the validation patches come from), at each of its spp, denoised as the command line does
    (reports.compare.results_table: tiles, auto exposure, converged passthrough): {step: {"spp": [...],
    "relMSE": [...], "relMSENoisy": [...]}}, one entry a frame. Unlike the patches, every configuration
    is scored on the same pixels (a kernel size crops its patches to a region of its own). Kept in the
    run's WHOLE_FRAMES, so a report scores only checkpoints it has not seen. None without
    checkpoints or frames."""
    import tempfile   # only here: the checkpoints' weights and results_table's images, not kept

    from reports.compare import results_table   # only here: a report's tables import nothing of it at load
    if not is_local(name, command):   # the folder gone: what its record kept, for the same frames
        kept = run_json(name, command, WHOLE_FRAMES)
        if kept is None or kept["testDir"] != command.testDir:
            return None
        return {int(step): entry for step, entry in kept["checkpoints"].items()}
    input_dir, gt_dir = os.path.join(command.testDir, "input"), os.path.join(command.testDir, "gt")
    if not os.path.isdir(input_dir):
        return None
    spps = sorted({int(found.group(1)) for noisy, _ in utilities.list_frames(input_dir, gt_dir)
                   if (found := re.search(r"_(\d+)spp\.exr$", noisy))})
    cache_path = os.path.join(run_dir(name, command), WHOLE_FRAMES)
    cache = read_json(cache_path) if os.path.exists(cache_path) else {}
    if cache.get("testDir") != command.testDir:
        cache = {"testDir": command.testDir, "checkpoints": {}}
    def known(step: int, written: float) -> dict | None:   # scored before, and not written again since by a resumed run
        entry = cache["checkpoints"].get(str(step))
        return entry if entry is not None and entry["written"] == written else None

    scored = {}
    with tempfile.TemporaryDirectory(prefix="kpcn-whole-frames-") as folder:
        for step, weights, written in checkpoint_weights(name, command, folder,
                                                         lambda step, written: known(step, written) is None):
            entry = known(step, written)
            if entry is None:
                rows = results_table(input_dir, gt_dir, spps, weights, os.path.join(folder, str(step)),
                                     methods=["KPCN"], seen_families=[], pngs=False, precision=SCORING_PRECISION)
                noisy = {(r["scene"], r["spp"]): r["relMSE"] for r in rows if r["method"] == "noisy"}
                mine = [r for r in rows if r["method"] == "KPCN"]   # the run's weights, whatever their model
                entry = {"written": written, "spp": [r["spp"] for r in mine], "relMSE": [r["relMSE"] for r in mine],
                         "relMSENoisy": [noisy[(r["scene"], r["spp"])] for r in mine]}
            scored[str(step)] = entry
    if not scored:
        return None
    if scored != cache["checkpoints"]:   # written when a checkpoint was scored (or dropped), not every report
        write_text_atomic(cache_path, json.dumps({"testDir": command.testDir, "checkpoints": scored}) + "\n")
    return {int(step): entry for step, entry in scored.items()}


def whole_frame_lines(names: list[str], command) -> list[str]:
    """The table of whole_frame_errors: per run and spp the geometric mean over frames of the final
    image's relMSE over the noisy input's, the median over its last checkpoints; then all frames
    together, their median frame and the share of frames worse than noisy (issue 28's "no frame
    worse than the noisy input"); the same figures at each checkpoint; and its seeds' table."""
    results = {name: result for name in names
               if finished(name, command) and (result := whole_frame_errors(name, command)) is not None}
    if not results:
        return []
    spps = sorted({spp for result in results.values() for entry in result.values() for spp in entry["spp"]})
    lines = ["## The weights on whole validation frames", "",
             f"Every frame of `{command.testDir}` denoised whole by each run's weights at its last {SMOOTHING} "
             "checkpoints (the steps of its last validations), as `denoiser.py` denoises a file (tiles, auto "
             "exposure, converged passthrough): the geometric mean over frames of the final image's relMSE over "
             "the noisy input's, per spp and over all frames, each the median over those checkpoints (a run at a "
             "constant rate moves between them). Every configuration is scored on the same pixels here (a "
             "kernel size crops its validation patches to a region of its own). Beside all frames' geometric "
             "mean, their median frame (which the few frames a firefly tail makes 1e5 times worse cannot move; "
             "it moves the geometric mean) and the share of frames worse than their noisy input, each also the "
             "median over the checkpoints.", ""]

    def header(second: str) -> list[str]:   # both tables' columns: config, `second`, frames, each spp, all frames
        return ["| config | " + second + " | frames | " + " | ".join(f"{spp} spp" for spp in spps)
                + " | all frames | median frame | frames worse than noisy |",
                "|---|---|---|" + "---|" * (len(spps) + 3)]
    lines += header("checkpoints")
    overall = {}

    def ratio(entry: dict, spp: int | None) -> float:
        chosen = [i for i, s in enumerate(entry["spp"]) if spp is None or s == spp]
        return geometric_mean_ratio([entry["relMSE"][i] for i in chosen], [entry["relMSENoisy"][i] for i in chosen])

    def tail(entry: dict) -> tuple[float, float]:   # all frames' median ratio and share worse than noisy
        return median_ratio(entry["relMSE"], entry["relMSENoisy"]), worse_share(entry["relMSE"], entry["relMSENoisy"])

    by_checkpoint = ["### Each checkpoint", "",
                     "The same ratios before the median, one row a checkpoint. Where a run's rows differ by more "
                     "than the configurations do, the median alone decides nothing at these frames (in the claims: "
                     "specular fireflies that a one-hot kernel keeps in place at one checkpoint and copies onto a "
                     "neighbour at the next, docs/experiments/findings.md, eleventh session).", ""] + header("checkpoint")
    for name, result in results.items():
        cells = [figure(median([ratio(e, spp) for e in result.values()]), 3)
                 if any(spp in e["spp"] for e in result.values()) else "—" for spp in spps]
        tails = {step: tail(entry) for step, entry in result.items()}
        overall[name] = {"frames": median([ratio(e, None) for e in result.values()]),
                         "framesMedian": median([median_frame for median_frame, _ in tails.values()])}
        worse = median([share for _, share in tails.values()])
        frames = len(next(iter(result.values()))["spp"])
        lines.append(f"| {name} | {', '.join(str(step) for step in result)} | {frames} | " + " | ".join(cells)
                     + f" | {figure(overall[name]['frames'], 3)} | {figure(overall[name]['framesMedian'], 3)} | {worse:.1%} |")
        for step, entry in result.items():
            cells = [figure(ratio(entry, spp), 3) if spp in entry["spp"] else "—" for spp in spps]
            median_frame, worse = tails[step]
            by_checkpoint.append(f"| {name} | ckpt-{step} | {len(entry['spp'])} | " + " | ".join(cells)
                                 + f" | {figure(ratio(entry, None), 3)} | {figure(median_frame, 3)} | {worse:.1%} |")
    return lines + [""] + by_checkpoint + [""] + seed_table(
        "The whole frames by seed: each configuration's mean and the spread of its seeds",
        "The all-frames ratios of the table above", overall,
        (("frames", "whole-frame ratio"), ("framesMedian", "median frame ratio")))


def absolute_errors(name: str, command) -> dict | None:
    """A configuration's final weights on every validation patch: {"family", "diffuse", "specular",
    "diffuseNoisy", "specularNoisy", "final", "finalNoisy"}, lists of the patch's family, the mean
    absolute errors of each network and of its noisy input, and the relMSE of the final image and
    of the noisy one (kpcnlib.validation.patch_errors); None when the run has no weights yet.
    Kept in the run's FINAL_WEIGHTS (for these weights and validation records), and so in its
    record: a report scores the weights once."""
    validation = record_dirs(name, command)[1]
    kept = run_json(name, command, FINAL_WEIGHTS)
    if not is_local(name, command):   # the folder gone: what its record kept, for the same patches
        return kept["errors"] if kept is not None and kept["validationDir"] == validation else None
    weights = os.path.join(run_dir(name, command), denoiser.WEIGHTS_NAME)
    if not os.path.exists(weights):
        return None
    written = os.path.getmtime(weights)
    if kept is not None and kept["written"] == written and kept["validationDir"] == validation:
        return kept["errors"]
    errors = as_kept(weights_errors(weights, validation))
    write_text_atomic(os.path.join(run_dir(name, command), FINAL_WEIGHTS),
                      json.dumps({"written": written, "validationDir": validation, "errors": errors}) + "\n")
    return errors


REFERENCE = "reference.json"   # in --output's RECORDS: absolute_errors of --referenceWeights, kept


def reference_errors(command) -> dict:
    """weights_errors of --referenceWeights on the base's validation patches at the base's stops, kept in
    --output (REFERENCE in RECORDS) for those weights (their SHA-256), patches and stops, like a run's
    record: scored once, and shown where the validation records are gone with the machine."""
    exposures = configuration("base", command).validationExposures
    key = {"weights": command.referenceWeights, "sha256": file_digest(command.referenceWeights),
           "validationDir": command.validationDir, "exposures": exposures}
    path = os.path.join(command.output, RECORDS, REFERENCE)
    kept = read_json(path) if os.path.exists(path) else {}
    if kept.get("key") == key:
        return kept["errors"]
    errors = as_kept(weights_errors(command.referenceWeights, command.validationDir, exposures))
    make_folder(os.path.dirname(path))
    write_text_atomic(path, json.dumps({"key": key, "errors": errors}) + "\n")
    return errors


def as_kept(errors: dict) -> dict:
    """weights_errors as JSON keeps them (each float32 by its shortest repr), so that a report from
    a kept file prints what the first one printed."""
    return {key: values if key == "family" else [float(str(np.float32(v))) for v in values]
            for key, values in errors.items()}


def weights_errors(weights: str, validation: str, exposures: str | None = None) -> dict:
    """absolute_errors of any weights file on the validation records `validation`, at the stops of its
    own config or `exposures` (validationExposures: weights validated at other stops than the runs')."""
    model, config = denoiser.load_model(weights, SCORING_PRECISION)
    if exposures is not None:
        config = config.replace(validationExposures=exposures)
    config = utilities.config_for_records(validation, config)   # patch-97 validates on the base's patches
    sidecar = utilities.load_sidecar(validation, config.dataName, config)
    frames = {f["id"]: f["noisy"] for shard in sidecar["shards"] for f in shard["frames"]}
    dataset, _ = utilities.InputExr(validation, config, training=False)
    keys = {"diffuse": "diffuse", "specular": "specular", "diffuseNoisy": "diffuseNoisy",
            "specularNoisy": "specularNoisy", "final": "relMSE", "finalNoisy": "relMSENoisy"}
    out = {"family": []} | {key: [] for key in keys}
    for batch in dataset:
        errors, _ = patch_errors(model, config, batch)
        for key, name_ in keys.items():
            out[key] += list(errors[name_])
        out["family"] += [frames[int(i)].split("_")[0] for i in batch["frame"].numpy()]
    return out


def background_check(command) -> str:
    """What a configuration's networks do to noise-free pixels: a markdown section for results.md.

    A kernel is a convex combination (softmax weights), so a constant noise-free region stays
    constant, but a kernel reaching across an edge, or a noise-free region that is not constant (an
    environment map seen directly), is changed. Every test frame at --backgroundSpp with converged
    pixels (kpcnlib.tiling.converged_pixels: colour, diffuse and specular variance exactly 0) is denoised
    with and without the converged passthrough; reported: the relMSE, at those pixels, of the output
    against the noisy value (which is the exact value there), and the largest relative change."""
    name = command.backgroundOf
    weights = os.path.join(run_dir(name, command), denoiser.WEIGHTS_NAME)
    if not is_local(name, command):   # the folder gone: the check its record kept, of the same frames
        kept = (kept_record(name, command) or {}).get("background")
        if kept is not None and kept["testDir"] == command.testDir and kept["spp"] == command.backgroundSpp:
            return kept["text"]
    if not os.path.exists(weights):
        return f"(no noise-free background check: {weights} does not exist yet)\n"
    model, config = denoiser.load_model(weights, SCORING_PRECISION)
    lines = [f"## Noise-free pixels through the `{name}` networks", "",
             f"Test frames at {command.backgroundSpp} spp with pixels whose colour, diffuse and specular variances "
             "are exactly zero (seen emitters and environment, every sample agreed). At those pixels the noisy "
             "value is exact: the table gives the relMSE against it and the largest relative change, without "
             "and with the converged passthrough (the default of `denoiser.py`).", "",
             "| frame | noise-free pixels | relMSE there, networks | largest change, networks | "
             "relMSE there, passthrough |", "|---|---|---|---|---|"]
    for noisy_path, _ in utilities.list_frames(os.path.join(command.testDir, "input"), None):
        if not noisy_path.endswith(f"_{command.backgroundSpp}spp.exr"):
            continue
        layers = exr.read_buffers(noisy_path).layers   # defaultVariance too, where the file has it
        converged = tiling.converged_pixels(layers)
        if not converged.any():
            continue
        exact = layers["default"][converged]
        figures = []
        for passthrough in (False, True):
            out = tiling.denoise_image(model, config, layers, converged_passthrough=passthrough)["default"]
            figures.append((metrics.relmse(out[converged], exact),
                            float(np.max(np.abs(out[converged] - exact) / (np.abs(exact) + 1e-2)))))
        lines.append(f"| {os.path.basename(noisy_path)} | {converged.mean():.2%} | {figures[0][0]:.2e} | "
                     f"{figures[0][1]:.1%} | {figures[1][0]:.1e} |")
    return "\n".join(lines) + "\n"


# --- a run's record: the report's view of a complete run, kept with the report -------------------
# A run's folder (checkpoints, logs: some 100 MB) lives on the machine that trained it; a machine
# can be replaced between sessions with all of runs/. So each complete run's figures are also kept
# in --output (committed with results.md): where its folder is gone, the report reads the record and
# the run is not trained again, as long as its configuration is the same.

RECORDS = "runs"   # folder in --output: <run>.json for each complete run
FINAL_WEIGHTS = "final_weights.json"   # in a run's folder: absolute_errors of its final weights, kept
RECORD_FILES = ("config.json", "training.json", "budget.json", DIVERGED, WHOLE_FRAMES, FINAL_WEIGHTS)


def record_path(name: str, command) -> str:
    return os.path.join(command.output, RECORDS, f"{name}.json")


def is_local(name: str, command) -> bool:
    """Whether the run has its folder here: trained or started here (config.json, training.json or
    DIVERGED in it; a budget.json alone may come from the record)."""
    return any(os.path.exists(os.path.join(run_dir(name, command), f)) for f in ("config.json", "training.json", DIVERGED))


def recorded_file(name: str, command, filename: str) -> dict | None:
    """One file (RECORD_FILES) of a run's record as it is, of whatever configuration, or None."""
    path = record_path(name, command)
    return read_json(path)["files"].get(filename) if os.path.exists(path) else None


def same_flags(recorded: dict, config: Config, policies: set[str] = frozenset()) -> bool:
    """Whether a recorded run's flags are `config`'s: all of them but maxTrainSeconds (one call's
    limit); a flag added since the record takes its default. `policies`: the dtype policies the
    record's training calls resolved --precision to; a run recorded with --precision=auto that
    resolved to float32 in every call trained as --precision=float32 does (the claims' base did)."""
    defaults = dataclasses.asdict(Config.defaults())
    now = json.loads(json.dumps(dataclasses.asdict(config)))   # as JSON keeps them (tuples as lists)

    def same(key: str, value) -> bool:
        was = recorded.get(key, defaults[key])
        return was == value or (key == "precision" and was == "auto" and value != "auto" and set(policies) == {value})
    return all(same(key, value) for key, value in now.items() if key != "maxTrainSeconds")


def kept_record(name: str, command) -> dict | None:
    """The run's record in --output when it was trained as the command would train it now (its flags,
    its budget); None when there is none, or it is of other settings (then the run trains again)."""
    path = record_path(name, command)
    if not os.path.exists(path):
        return None
    record = read_json(path)
    steps = command.steps
    if command.secondsPerConfig:
        budget = measured_budget(name, command)
        if budget is None:
            return None
        steps = budget["steps"]
    policies = {call["precision"] for call in record.get("hardware", []) if "precision" in call}
    return record if same_flags(record["files"]["config.json"]["flags"], configuration(name, command, steps),
                                policies) else None


def run_json(name: str, command, filename: str) -> dict | None:
    """A JSON file of a run's folder (RECORD_FILES), or where the folder is gone, the same file from
    the run's record; None where neither has it."""
    if is_local(name, command):
        path = os.path.join(run_dir(name, command), filename)
        return read_json(path) if os.path.exists(path) else None
    record = kept_record(name, command)
    return None if record is None else record["files"].get(filename)


def run_rows(name: str, command) -> list[dict]:
    """rows_of_run from the run's logs, or where its folder is gone, from its record."""
    if is_local(name, command):
        return rows_of_run(name, run_dir(name, command))
    return (kept_record(name, command) or {}).get("rows", [])


def run_hardware(name: str, command) -> list[dict]:
    """The run's hardware.jsonl, one entry per training call (its folder's, or its record's)."""
    if is_local(name, command):
        path = os.path.join(run_dir(name, command), "hardware.jsonl")
        if not os.path.exists(path):
            return []
        calls = []
        for line in open(path):   # appended a call at a time: a kill mid-append leaves a partial last line
            try:
                calls.append(json.loads(line))
            except ValueError:
                continue
        return calls
    return (kept_record(name, command) or {}).get("hardware", [])


def keep_record(name: str, command, background: str | None = None) -> None:
    """Write the record of a run complete in its folder: its RECORD_FILES, runs.csv rows and hardware
    (and `background`, its noise-free check, for the --backgroundOf run); rewritten only on a change."""
    if not is_local(name, command) or not run_is_complete(name, command):
        return
    folder = run_dir(name, command)
    record = {"files": {f: read_json(os.path.join(folder, f)) for f in RECORD_FILES
                        if os.path.exists(os.path.join(folder, f))},
              "rows": rows_of_run(name, folder), "hardware": run_hardware(name, command)}
    path = record_path(name, command)
    if background is not None:
        record["background"] = {"testDir": command.testDir, "spp": command.backgroundSpp, "text": background}
    elif os.path.exists(path) and "background" in (earlier := read_json(path)):
        record["background"] = earlier["background"]   # recorded after its training: the report's check kept
    text = json.dumps(record, sort_keys=True) + "\n"
    if not os.path.exists(path) or open(path).read() != text:
        make_folder(os.path.dirname(path))
        write_text_atomic(path, text)


def main(command: Command, arguments: list[str]) -> int:
    names = run_names(command)
    for name in names:
        configuration(name, command)   # unknown names fail before anything runs
    if not command.reportOnly:
        start = time.monotonic()
        measure_budgets(names, command)
        longest = 0.0   # wall seconds of the longest run this call trained from nothing to complete
        for name in names:
            left = None if not command.maxSeconds else command.maxSeconds - (time.monotonic() - start)
            if left is not None and left <= 0:
                print("time limit reached; the same command resumes", flush=True)
                break
            fresh = not run_is_complete(name, command) and not tf.train.latest_checkpoint(checkpoints_dir(name, command))
            if fresh and left is not None and left < longest:
                # it could not complete: a session's machine may not be there to resume it, and the
                # steps of a run that never completes are not in any record
                print(f"{name}: not started, {left:.0f} s left and a run of this call took {longest:.0f} s; "
                      "the same command resumes", flush=True)
                continue   # a later run with a checkpoint may still go on
            run_start = time.monotonic()
            complete = run(name, command, None if left is None else start + command.maxSeconds)
            if complete:   # its figures scored and recorded now, not at the report: a lost machine keeps them
                if command.finalWeights:
                    absolute_errors(name, command)
                    whole_frame_errors(name, command)
                keep_record(name, command)
                if fresh:
                    longest = max(longest, time.monotonic() - run_start)
            configuration_name = split_run(name)[0]
            if complete and command.dropRecords and all(
                    run_is_complete(other, command) for other in names if split_run(other)[0] == configuration_name):
                drop_records(configuration_name, command)
    rows = write_report(names, command)
    results = os.path.join(command.output, "results.md")
    extra = "\n".join(final_weights_lines(names, command) + whole_frame_lines(names, command)) \
        if command.finalWeights else ""
    background = background_check(command) if command.backgroundOf else None
    if background is not None:
        extra += "\n" + background
    if extra:
        write_text_atomic(results, open(results).read() + "\n" + extra)
    for name in names:   # after the report, whose figures the records keep
        keep_record(name, command, background if name == command.backgroundOf else None)
    print(f"{command.output}: {len(rows)} rows of {len(names)} configurations")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
