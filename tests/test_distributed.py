"""Two training workers on this machine (MultiWorkerMirroredStrategy through TF_CONFIG): the chief
alone writes the run folder, the result equals one process with the same global batch, and a
killed worker stops the other with one line; restarting both resumes to the same weights."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

import denoiser
import utilities as U
from conftest import ROOT
from test_denoiser import TINY, tiny_config, write_frames

# float32 all-reduce sums the two replicas' gradients in another order than one process sums its batch
TOLERANCE = dict(rtol=1e-4, atol=1e-6)


def free_ports(count):
    sockets = [socket.socket() for _ in range(count)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


def flags(config):
    keys = set(TINY) | {"outputDir", "checkpointDir", "numIterations", "fineTuneIterations", "seed",
                        "exposureAugmentation"}
    return [f"--{k}={getattr(config, k)}" for k in sorted(keys)]


def start_workers(config):
    ports = free_ports(2)
    cluster = {"worker": [f"127.0.0.1:{p}" for p in ports]}
    workers = []
    for index in range(2):
        env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3",
                   TF_CONFIG=json.dumps({"cluster": cluster, "task": {"type": "worker", "index": index}}))
        workers.append(subprocess.Popen([sys.executable, "denoiser.py", "--mode=train", *flags(config)], cwd=ROOT,
                                        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    return workers


def finish(workers, timeout=240):
    results = []
    for worker in workers:
        out, err = worker.communicate(timeout=timeout)
        results.append((worker.returncode, out, err))
    return results


def weights(path):
    model, _ = denoiser.load_model(path, "float32")
    return model.get_weights()


@pytest.fixture
def records(tmp_path):
    write_frames(tmp_path, count=3)
    # as rendered: the test is of distribution; exposures of 2^±4 only widen the float32 rounding between the two
    config = tiny_config(tmp_path, validationEvery=1000, summaryEvery=5, exposureAugmentation=0)
    U.GenerateTrainingData(config, framesPerShard=1, progress=False)
    return config


@pytest.mark.slow
def test_two_workers_write_one_run_folder_and_train_as_one_process(records, tmp_path):
    # ~30 s: two TensorFlow processes and a one-process run of 9 steps
    config = records.replace(checkpointDir=str(tmp_path / "two"))
    results = finish(start_workers(config))
    for code, out, err in results:
        assert code == 0, err[-3000:]
    assert "weights" in results[0][1] and "weights" not in results[1][1]   # only the chief exports
    run = tmp_path / "two"
    assert sorted(os.listdir(run)) == ["checkpoints", "config.json", "logs", "model.config.json", "model.weights.h5",
                                       "training.json"]
    assert len(os.listdir(run / "logs")) == 1                               # one TensorBoard writer
    files = os.listdir(run / "checkpoints")
    assert "checkpoint" in files and not [f for f in files if "temp" in f or f.startswith(".")], files
    assert json.load(open(run / "training.json"))["steps"] == 9

    one = records.replace(checkpointDir=str(tmp_path / "one"))
    denoiser.train(one, progress=False)
    for a, b in zip(weights(str(run / "model.weights.h5")), weights(str(tmp_path / "one" / "model.weights.h5")),
                    strict=True):
        np.testing.assert_allclose(a, b, **TOLERANCE)


@pytest.mark.slow
def test_a_killed_worker_stops_the_other_and_both_resume(records, tmp_path):
    # ~60 s: a two-worker run killed mid-way, its restart, and the uninterrupted two-worker run it must equal
    schedule = dict(numIterations=300, fineTuneIterations=0, checkpointEvery=20)
    config = records.replace(checkpointDir=str(tmp_path / "run"), **schedule)
    workers = start_workers(config)
    checkpoints = tmp_path / "run" / "checkpoints"
    deadline = time.time() + 180
    while not (checkpoints.exists() and any(f.endswith(".index") for f in os.listdir(checkpoints))):
        assert time.time() < deadline and workers[0].poll() is None, "no checkpoint was written"
        time.sleep(0.05)
    workers[1].send_signal(signal.SIGKILL)
    code, out, err = finish(workers[:1], timeout=180)[0]   # no hang (TimeoutExpired): the collective ops
    workers[1].wait()                                        # fail when their peer is gone
    last = err.strip().splitlines()[-1]
    assert code == 1 and "Traceback" not in err, err[-3000:]
    assert "a worker of the cluster stopped" in last and "restart every worker" in last, last
    # it stopped mid-run: no training.json and no exported weights, a checkpoint to resume from
    assert not os.path.exists(tmp_path / "run" / "training.json")
    assert not os.path.exists(tmp_path / "run" / "model.weights.h5")

    restarted = finish(start_workers(config))
    for code, out, err in restarted:
        assert code == 0, err[-3000:]
    assert "resumed from" in restarted[0][1] and "ckpt-" in restarted[0][1]
    assert json.load(open(tmp_path / "run" / "training.json"))["steps"] == 300
    uninterrupted = records.replace(checkpointDir=str(tmp_path / "uninterrupted"), **schedule)
    for code, out, err in finish(start_workers(uninterrupted)):
        assert code == 0, err[-3000:]
    for a, b in zip(weights(str(tmp_path / "run" / "model.weights.h5")),
                    weights(str(tmp_path / "uninterrupted" / "model.weights.h5")), strict=True):
        np.testing.assert_allclose(a, b, **TOLERANCE)
