"""Faults: killed jobs resume and lose nothing, unwritable or full outputs and truncated inputs name
the file, bad flags give one line."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT
from helpers import random_layers
from kpcnlib import errors, exr

ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")


def run(*args, timeout=300):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=timeout)


def kill_when(command, ready, delay) -> bool:
    """Start `command`, wait until ready() (or the process ends), wait `delay` s more, SIGKILL it;
    whether it was still running then (else the resume that follows tests nothing)."""
    process = subprocess.Popen([sys.executable, *command], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None and not ready():
        time.sleep(0.02)
    time.sleep(delay)
    running = process.poll() is None
    process.send_signal(signal.SIGKILL)
    process.wait()
    return running


def final_files(folder):
    return sorted(os.path.join(d, n) for d, _, names in os.walk(folder) for n in names if not n.startswith("."))


DATASET = ["-m", "renderer", "dataset", "--families=cornell,studio", "--variants=2", "--spp=2,4", "--passes=2",
           "--referenceSpp=64", "--width=40", "--height=32"]


@pytest.mark.parametrize("after", [2, 5])
def test_killed_dataset_rendering_resumes_to_the_same_files(tmp_path, after):
    killed, whole = str(tmp_path / "killed"), str(tmp_path / "whole")
    # killed as soon as `after` of the 13 files are final: with a random delay of up to 1 s after the second,
    # an idle CI machine had written all 13 before the kill, and the resume then tested nothing
    assert kill_when(DATASET + [f"--outputDir={killed}"], lambda: len(final_files(killed)) >= after, 0.0)
    assert len(final_files(killed)) < 13   # killed part-way
    for path in final_files(killed):             # whatever is under a final name is complete
        if path.endswith(".exr"):
            exr.read_buffers(path, required=())
    assert run(*DATASET, f"--outputDir={killed}").returncode == 0
    assert run(*DATASET, f"--outputDir={whole}").returncode == 0
    names = [os.path.relpath(p, killed) for p in final_files(killed)]
    assert names == [os.path.relpath(p, whole) for p in final_files(whole)] and len(names) == 13
    for name in names:
        if name.endswith(".exr"):
            a, b = exr.read_buffers(f"{killed}/{name}"), exr.read_buffers(f"{whole}/{name}")
            for layer in a.layers:
                # the renderer repeats itself up to float rounding (LLVM's threaded accumulation)
                np.testing.assert_allclose(a.layers[layer], b.layers[layer], rtol=1e-5, atol=1e-7,
                                           err_msg=f"{name} {layer}")


def test_killed_record_writing_resumes_to_the_same_records(tmp_path):
    for i in range(8):
        layers = random_layers(48, 40, seed=i)
        exr.write_buffers(f"{tmp_path}/input/f{i}.exr", layers)
        exr.write_buffers(f"{tmp_path}/gt/f{i}.exr", layers)
    flags = ["denoiser.py", "--mode=data", f"--inputDir={tmp_path}/input", f"--gtDir={tmp_path}/gt",
             "--patchSize=13", "--reconPatchSize=5", "--numPatchSamples=10", "--framesPerShard=1"]
    killed, whole = str(tmp_path / "killed"), str(tmp_path / "whole")
    # the shards came ~40 ms apart, then ~2 s of closing (AMD EPYC, beside a training): killed at the first
    assert kill_when(flags + [f"--outputDir={killed}"],
                     lambda: os.path.isdir(killed) and any(n.endswith(".gz") for n in os.listdir(killed)), 0.0)
    shards_before = [n for n in os.listdir(killed) if n.endswith(".gz")]
    assert 1 <= len(shards_before) < 8   # killed part-way: one shard a frame
    assert run(*flags, f"--outputDir={killed}").returncode == 0
    assert run(*flags, f"--outputDir={whole}").returncode == 0
    names = sorted(n for n in os.listdir(whole) if not n.startswith("."))
    assert names == sorted(n for n in os.listdir(killed) if not n.startswith(".")) and len(names) == 9
    import tensorflow as tf

    def records(path):   # the parsed records: the GZIP header holds a time stamp, and protobuf
        out = []         # map order (the Example's features) differs between processes
        for r in tf.data.TFRecordDataset(path, compression_type="GZIP"):
            features = tf.train.Example.FromString(r.numpy()).features.feature
            out.append({k: features[k].SerializeToString() for k in sorted(features)})
        return out

    for name in names:
        if name.endswith(".gz"):
            assert records(f"{killed}/{name}") == records(f"{whole}/{name}"), name


def test_unwritable_output_names_the_file(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(errors.OutputError, match="a_file/sub/x.exr: cannot write here"):
        exr.write_buffers(str(blocker / "sub" / "x.exr"), random_layers(4, 4))
    result = run("-m", "renderer", "render", "--scene=cornell", "--spp=2", "--passes=2", "--width=4", "--height=4",
                 f"--output={blocker}/sub/x.exr")
    assert result.returncode == 1 and "a_file/sub/x.exr: cannot write here" in result.stderr
    assert "Traceback" not in result.stderr


def test_full_disk_leaves_nothing_and_names_the_file(tmp_path, monkeypatch):
    import OpenEXR

    path = tmp_path / "out.exr"
    exr.write_buffers(str(path), random_layers(4, 4, seed=1))      # the old, complete file
    before = path.read_bytes()

    class FullDisk:
        def __init__(self, *args):
            pass

        def write(self, name):
            with open(name, "wb") as f:
                f.write(b"partial")
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(OpenEXR, "File", FullDisk)
    with pytest.raises(errors.OutputError, match=r"out.exr: cannot write .*No space left on device"):
        exr.write_buffers(str(path), random_layers(4, 4, seed=2))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["out.exr"]                   # no temporary left behind


def test_truncated_exr_names_the_file(tmp_path):
    path = tmp_path / "cut.exr"
    exr.write_buffers(str(path), random_layers(30, 30))
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(errors.BufferFileError, match="cut.exr: cannot be read as OpenEXR"):
        exr.read_buffers(str(path))
    result = run("denoiser.py", "--mode=evaluate", f"--input={path}", f"--output={tmp_path}/o.exr",
                 f"--weights={tmp_path}/none.weights.h5")
    assert result.returncode == 1 and "Traceback" not in result.stderr


@pytest.mark.parametrize("args, message", [
    (["denoiser.py", "--mode=train", "--patchSize=13", "--reconPatchSize=21"],
     "--patchSize (13) must be at least --reconPatchSize (21)"),
    (["denoiser.py", "--mode=train", "--outputDir=/no/such/records"], "/no/such/records/TrainData.json: no TFRecord sidecar"),
    (["denoiser.py", "--mode=evaluate", "--input=/no/such.exr", "--weights=/no/such.weights.h5"],
     "/no/such.weights.h5: no such weights file"),
    (["-m", "renderer", "dataset", "--spp=4,-2"], "--variants, --spp and --referenceSpp must be at least 1"),
    (["-m", "renderer", "dataset", "--families=atlantis"], "unknown scene 'atlantis'"),
    (["-m", "renderer", "render", "--scene=atlantis"], "unknown scene 'atlantis'"),
])
def test_bad_flags_give_one_clear_line(args, message, tmp_path):
    # The run folder is under tmp_path: a failed start must not create it (it once wrote config.json
    # into the repository's runs/kpcn, the default --checkpointDir).
    extra = (f"--outputDir={tmp_path}/o" if args[:3] == ["-m", "renderer", "dataset"]
             else f"--checkpointDir={tmp_path}/run" if args[0] == "denoiser.py" else "--seed=0")
    result = run(*args, extra)
    assert result.returncode in (1, 2), result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip() and "absl::InitializeLog" not in line]
    assert any(message in line for line in lines), result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert not os.path.exists(tmp_path / "run")


def test_weights_of_another_architecture_from_the_command_line(tmp_path):
    import denoiser
    from initialize import Config

    config = Config.defaults(reconPatchSize=5, numLayers=3, numKernels=8, kernelSize=3, patchSize=13,
                             precision="float32", checkpointDir=str(tmp_path))
    weights = denoiser.Trainer(config).export(str(tmp_path / "m.weights.h5"))
    config.replace(numLayers=4).save(denoiser.config_path_for_weights(weights))
    exr.write_buffers(str(tmp_path / "n.exr"), random_layers(8, 8))
    result = run("denoiser.py", "--mode=evaluate", f"--input={tmp_path}/n.exr", f"--weights={weights}",
                 f"--output={tmp_path}/o.exr")
    assert result.returncode == 1 and "m.weights.h5: cannot be loaded into the KPCN" in result.stderr
    assert "Traceback" not in result.stderr


def test_mitsuba_after_tensorflow_is_a_clear_error():
    result = subprocess.run([sys.executable, "-c", "import tensorflow, renderer\ntry:\n    renderer.mitsuba()\n"
                             "except renderer.RenderError as e:\n    print(e)"], cwd=ROOT, capture_output=True,
                            text=True, env=ENV, timeout=120)
    assert "Mitsuba must be initialised before TensorFlow" in result.stdout


# --- long jobs: the records or the disk fail mid-run ---------------------------------------------

def _tiny_run(tmp_path, name, **overrides):
    import test_denoiser as T

    return T.tiny_config(tmp_path, checkpointDir=str(tmp_path / name), validationEvery=1000, summaryEvery=5,
                         **overrides)


@pytest.fixture
def tiny_records(tmp_path):
    import test_denoiser as T
    import utilities as U

    T.write_frames(tmp_path, count=3)
    U.GenerateTrainingData(_tiny_run(tmp_path, "unused"), framesPerShard=1, progress=False)
    return tmp_path


def _weights(path):
    import denoiser

    model, _ = denoiser.load_model(path, "float32")
    return model.get_weights()


def test_a_full_disk_stops_training_with_the_last_good_checkpoint_and_it_resumes(tiny_records, monkeypatch):
    import numpy as np
    import tensorflow as tf

    import denoiser

    config = _tiny_run(tiny_records, "run", numIterations=30, fineTuneIterations=0, checkpointEvery=5)
    real_save, saves = tf.train.CheckpointManager.save, []

    def save(self, *args, **kwargs):
        saves.append(1)
        if len(saves) == 3:   # the disk fills before the third checkpoint
            raise tf.errors.ResourceExhaustedError(None, None, "No space left on device")
        return real_save(self, *args, **kwargs)

    monkeypatch.setattr(tf.train.CheckpointManager, "save", save)
    with pytest.raises(errors.TrainingError, match=r"cannot write the checkpoint of step 15 \(No space left on "
                                                     r"device\); stopped, the last good checkpoint is .*ckpt-10"):
        denoiser.train(config, progress=False)
    monkeypatch.setattr(tf.train.CheckpointManager, "save", real_save)
    assert denoiser.train(config, progress=False)["complete"]          # the same command, space freed
    uninterrupted = _tiny_run(tiny_records, "uninterrupted", numIterations=30, fineTuneIterations=0, checkpointEvery=5)
    denoiser.train(uninterrupted, progress=False)
    for a, b in zip(_weights(f"{config.checkpointDir}/model.weights.h5"),
                    _weights(f"{uninterrupted.checkpointDir}/model.weights.h5"), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_records_that_disappear_mid_run_stop_training_and_it_resumes(tiny_records):
    # ~30 s: a training process whose records folder is moved away after its first checkpoint
    import json as json_
    import time

    import numpy as np

    import denoiser
    import test_denoiser as T

    steps = 200
    config = _tiny_run(tiny_records, "run", numIterations=steps, fineTuneIterations=0, checkpointEvery=10)
    arguments = [sys.executable, "denoiser.py", "--mode=train"] + [
        f"--{k}={getattr(config, k)}" for k in sorted(set(T.TINY) | {"outputDir", "checkpointDir", "numIterations",
                                                                   "fineTuneIterations", "checkpointEvery",
                                                                   "validationEvery", "summaryEvery"})]
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    process = subprocess.Popen(arguments, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    checkpoints = tiny_records / "run" / "checkpoints"
    while not (checkpoints.exists() and any(f.endswith(".index") for f in os.listdir(checkpoints))):
        assert process.poll() is None, process.communicate()[1][-2000:]
        time.sleep(0.02)
    os.rename(config.outputDir, config.outputDir + ".away")
    out, err = process.communicate(timeout=120)
    last = err.strip().splitlines()[-1]
    assert process.returncode == 1 and "Traceback" not in err, err[-3000:]
    assert "the records cannot be read any more" in last and "the last good checkpoint is" in last, last
    assert not os.path.exists(tiny_records / "run" / "training.json")
    os.rename(config.outputDir + ".away", config.outputDir)
    again = subprocess.run(arguments, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "resumed from" in again.stdout, again.stderr[-3000:]
    assert json_.load(open(tiny_records / "run" / "training.json"))["steps"] == steps
    uninterrupted = _tiny_run(tiny_records, "uninterrupted", numIterations=steps, fineTuneIterations=0,
                              checkpointEvery=10)
    denoiser.train(uninterrupted, progress=False)
    for a, b in zip(_weights(f"{config.checkpointDir}/model.weights.h5"),
                    _weights(f"{uninterrupted.checkpointDir}/model.weights.h5"), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
