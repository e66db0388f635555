"""Comparisons with Open Image Denoise, the results table and the error-against-time report."""

import csv
import os

import numpy as np
import pytest

from reports import compare
import denoiser
import utilities as U
from helpers import random_layers
from initialize import Config

TINY = dict(reconPatchSize=5, numLayers=3, numKernels=8, kernelSize=3, patchSize=13, precision="float32")


@pytest.fixture
def tiny_weights(tmp_path):
    trainer = denoiser.Trainer(Config.defaults(**TINY, checkpointDir=str(tmp_path / "run")))
    return trainer.export(str(tmp_path / "tiny.weights.h5"))


def test_oidn_removes_most_noise_from_a_noisy_constant_image():
    rng = np.random.default_rng(0)
    layers = random_layers(32, 32, seed=1)
    layers["albedo"][:] = 0.5
    layers["normal"][:] = [0, 0, 1]
    layers["default"] = (0.5 + rng.normal(0, 0.1, (32, 32, 3))).astype(np.float32)
    image, seconds = compare.oidn_denoise(layers)
    assert image.shape == (32, 32, 3) and image.dtype == np.float32 and seconds > 0
    assert np.std(image - 0.5) < 0.5 * np.std(layers["default"] - 0.5)


def test_results_table_lists_every_scene_and_method(tmp_path, tiny_weights):
    for name in ("a_0001", "b_0002"):
        layers = random_layers(20, 24, seed=len(name) + ord(name[0]))
        U.write_buffers(f"{tmp_path}/input/{name}_16spp.exr", layers)
        U.write_buffers(f"{tmp_path}/input/{name}_4spp.exr", layers)
        U.write_buffers(f"{tmp_path}/gt/{name}.exr", layers)
    rows = compare.results_table(f"{tmp_path}/input", f"{tmp_path}/gt", 16, tiny_weights, f"{tmp_path}/out")
    assert [(r["scene"], r["method"]) for r in rows] == [(s, m) for s in ("a_0001", "b_0002") for m in compare.METHODS]
    assert all(r["relMSE"] == 0 for r in rows if r["method"] == "noisy")   # noisy == reference here
    table = open(f"{tmp_path}/out/results.md").read()
    assert "| **mean** |" in table and table.count("\n") == 2 + 2 + 1
    with open(f"{tmp_path}/out/results.csv") as f:
        assert len(list(csv.DictReader(f))) == 6
    assert os.path.exists(f"{tmp_path}/out/a_0001.png")


def test_error_against_time_report(tmp_path, tiny_weights):
    rows = compare.error_against_time("cornell", 0, 4, tiny_weights, str(tmp_path), width=16, height=12,
                                      reference_spp=32)
    methods = [r["method"] for r in rows]
    assert methods[:9] == ["noisy", "KPCN", "OIDN"] * 3 and len(rows) == 12
    assert [r["spp"] for r in rows[:9:3]] == [1, 2, 4]
    noisy = [r["relMSE"] for r in rows if r["method"] == "noisy"]
    assert noisy[2] < noisy[0]                    # more samples, less error
    for row in rows:
        assert row["totalSeconds"] == pytest.approx(row["renderSeconds"] + row["denoiseSeconds"])
    assert all(r["method"].startswith("noisy at KPCN's time") for r in rows[9:])
    assert all(r["spp"] >= 1 for r in rows[9:])
    assert os.path.exists(tmp_path / "timing.csv") and os.path.exists(tmp_path / "timing.png")
