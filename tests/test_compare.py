"""Comparisons with Open Image Denoise, the results table and the error-against-time report."""

import csv
import os
import tempfile
import time

import numpy as np
import pytest

from reports import compare
import denoiser
import metrics
from helpers import random_layers
from initialize import Config
from kpcnlib import errors, exr, tiling
from kpcnlib.exposure import expose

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


def test_results_table_lists_every_scene_spp_and_method(tmp_path, tiny_weights):
    rng = np.random.default_rng(4)
    for name in ("a_0001", "b_0002"):
        layers = random_layers(20, 24, seed=len(name) + ord(name[0]))
        for spp, noise in ((16, 0.0), (4, 0.3)):
            noisy = dict(layers, default=layers["default"] * (1 + noise * rng.standard_normal(layers["default"].shape)))
            exr.write_buffers(f"{tmp_path}/input/{name}_{spp}spp.exr", noisy.copy())
        exr.write_buffers(f"{tmp_path}/gt/{name}.exr", layers)
    rows = compare.results_table(f"{tmp_path}/input", f"{tmp_path}/gt", [16, 4], tiny_weights, f"{tmp_path}/out",
                                 dpcn_weights=tiny_weights, seen_families=["a"])
    methods = ["noisy", "KPCN", "DPCN", "OIDN"]
    assert [(r["spp"], r["scene"], r["method"]) for r in rows] == [
        (spp, s, m) for spp in (16, 4) for s in ("a_0001", "b_0002") for m in methods]
    assert all(r["relMSE"] == 0 for r in rows if r["method"] == "noisy" and r["spp"] == 16)  # noisy == reference
    assert [r["seenInTraining"] for r in rows[::4]] == [True, False, True, False]
    # the reference's own error, from its variance layer, naively per channel
    gt = exr.read_buffers(f"{tmp_path}/gt/b_0002.exr").layers
    own = np.mean([float(gt["defaultVariance"][y, x, 0]) / (float(gt["default"][y, x, c]) ** 2 + 0.01)
                   for y in range(20) for x in range(24) for c in range(3)])
    assert [r["referenceRelMSE"] for r in rows if r["scene"] == "b_0002"] == pytest.approx([own] * 8, rel=1e-9)
    table = open(f"{tmp_path}/out/results.md").read()
    assert table.count("| **mean** | - |") == 2 and f"| b_0002 (unseen family) | {own:.5f} |" in table
    # the summary: geometric means, all frames and the unseen family's, and who is worse than noisy
    summary = [line for line in table.splitlines() if line.startswith("| 4 | 2 (1 unseen)")]
    assert len(summary) == 1
    noisy_4 = [r["relMSE"] for r in rows if r["spp"] == 4 and r["method"] == "noisy"]
    assert f"{np.sqrt(noisy_4[0] * noisy_4[1]):.5f}" in summary[0] and f"{noisy_4[1]:.5f}" in summary[0]
    with open(f"{tmp_path}/out/results.csv") as f:
        assert len(list(csv.DictReader(f))) == 16
    assert os.path.exists(f"{tmp_path}/out/a_0001.png")
    # without the figures (the experiments' whole frames): the same figures, no PNG
    again = compare.results_table(f"{tmp_path}/input", f"{tmp_path}/gt", [16, 4], tiny_weights, f"{tmp_path}/bare",
                                  dpcn_weights=tiny_weights, seen_families=["a"], pngs=False)
    assert [r["relMSE"] for r in again] == pytest.approx([r["relMSE"] for r in rows], rel=1e-4)
    assert not [name for name in os.listdir(f"{tmp_path}/bare") if name.endswith(".png")]


def test_a_reference_with_non_finite_pixels_is_refused_by_name(tmp_path, tiny_weights):
    layers = random_layers(12, 12, seed=5)
    exr.write_buffers(f"{tmp_path}/input/a_0001_16spp.exr", dict(layers))
    reference = dict(layers, default=layers["default"].copy())
    reference["default"][3, 4, 1] = np.nan
    exr.write_buffers(f"{tmp_path}/gt/a_0001.exr", reference)
    with pytest.warns(errors.NonFiniteInputWarning), pytest.raises(errors.BufferFileError, match=r"gt/a_0001\.exr: the reference has 1 non-finite"):
        compare.results_table(f"{tmp_path}/input", f"{tmp_path}/gt", [16], tiny_weights, f"{tmp_path}/out")


def test_inset_is_where_the_error_is_largest():
    error = np.zeros((40, 50))
    error[22:30, 31:37] = 1.0
    y, x = compare.inset_window(error, 8)
    assert (y, x) == (22, 30) or (y <= 22 and y + 8 >= 30 and x <= 31 and x + 8 >= 37)
    assert error[y:y + 8, x:x + 8].sum() == error.sum()
    # the naive search agrees
    best = max(((error[i:i + 8, j:j + 8].sum(), i, j) for i in range(33) for j in range(43)))
    assert error[y:y + 8, x:x + 8].sum() == best[0]


def test_relative_error_map_is_per_pixel_relmse():
    rng = np.random.default_rng(1)
    image, reference = rng.random((6, 7, 3)), rng.random((6, 7, 3))
    error = compare.relative_error_map(image, reference)
    expected = np.array([[np.mean([(image[i, j, c] - reference[i, j, c]) ** 2 / (reference[i, j, c] ** 2 + 0.01)
                                   for c in range(3)]) for j in range(7)] for i in range(6)])   # format §5, a pixel at a time
    assert error.shape == (6, 7)
    np.testing.assert_allclose(error, expected, rtol=1e-12)
    assert error.mean() == pytest.approx(metrics.relmse(image, reference))


def test_error_against_time_report(tmp_path, tiny_weights):
    rows = compare.error_against_time("cornell", 0, 4, tiny_weights, str(tmp_path), width=16, height=12,
                                      reference_spp=32, cold=False)
    methods = [r["method"] for r in rows]
    # NFOR from 2 spp, where the renders carry their two half buffers
    assert methods[:11] == ["noisy", "KPCN", "OIDN"] + ["noisy", "KPCN", "OIDN", "NFOR"] * 2 and len(rows) == 14
    assert [r["spp"] for r in rows[:11]] == [1] * 3 + [2] * 4 + [4] * 4
    assert all(np.isfinite(r["relMSE"]) and r["denoiseSeconds"] > 0 for r in rows if r["method"] == "NFOR")
    noisy = [r["relMSE"] for r in rows if r["method"] == "noisy"]
    assert noisy[2] < noisy[0]                    # more samples, less error
    for row in rows:
        assert row["totalSeconds"] == pytest.approx(row["renderSeconds"] + row["denoiseSeconds"])
    # the noisy render at KPCN's time: the samples that KPCN's render + denoise seconds buy at the
    # per-sample render time of the larger counts (the median over 2 and 4 spp here)
    kpcn = [r for r in rows if r["method"] == "KPCN"]
    per_sample = float(np.median([r["renderSeconds"] / r["spp"] for r in rows if r["method"] == "noisy"][1:]))
    assert [r["method"] for r in rows[11:]] == [f"noisy at KPCN's time ({r['spp']} spp)" for r in kpcn]
    assert [r["spp"] for r in rows[11:]] == [max(1, round(r["totalSeconds"] / per_sample)) for r in kpcn]
    assert all(r["denoiseSeconds"] == 0 and r["totalSeconds"] == r["renderSeconds"] for r in rows[11:])
    assert os.path.exists(tmp_path / "timing.csv") and os.path.exists(tmp_path / "timing.png")


def test_one_image_from_the_command_line_is_the_warm_result_and_times_its_own_process(tmp_path, tiny_weights, monkeypatch):
    layers = random_layers(20, 24, seed=9)
    model, config = denoiser.load_model(tiny_weights, "auto")
    warm = tiling.denoise_image(model, config, layers, exposure="auto")["default"]   # as the CLI does
    tiling.denoise_image(model, config, layers)
    (tmp_path / "temp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "temp"))   # its files, where the test sees them
    called = time.perf_counter()
    image, seconds = compare.command_line_denoise(layers, 16, tiny_weights)
    np.testing.assert_allclose(image, warm, rtol=1e-5, atol=1e-6)
    assert 0 < seconds <= time.perf_counter() - called   # the process's own wall time, measured in the call
    assert os.listdir(tmp_path / "temp") == []   # its files are not results: nothing is left behind


def test_the_exposure_sweep_scores_each_stop_scaled_back_and_auto_as_rendered(tmp_path, tiny_weights):
    """Issue 26's sweep: --exposure=none at each stop, the output divided by 2^stop and scored against
    the reference as rendered; auto once, as rendered; the per-frame targets counted in exposure.md."""
    for name in ("a_0001", "b_0002"):
        for spp in (4, 16):
            layers = random_layers(20, 24, seed=ord(name[0]) + spp)
            exr.write_buffers(f"{tmp_path}/input/{name}_{spp}spp.exr", layers)
        exr.write_buffers(f"{tmp_path}/gt/{name}.exr", {k: v * 0.9 for k, v in layers.items()})
    rows = compare.exposure_robustness(f"{tmp_path}/input", f"{tmp_path}/gt", [4, 16], tiny_weights,
                                       str(tmp_path / "out"), stops=(-4, 0, 4))
    assert len(rows) == 2 * 2 * (3 + 1)   # frames x spp x (three stops with none, auto once)
    model, config = denoiser.load_model(tiny_weights, "auto")
    noisy = exr.read_buffers(f"{tmp_path}/input/a_0001_16spp.exr").layers
    reference = exr.read_buffers(f"{tmp_path}/gt/a_0001.exr", exr.REQUIRED_REFERENCE_LAYERS).layers["default"]
    got = {(r["stop"], r["exposure"]): r["relMSE"] for r in rows if r["scene"] == "a_0001" and r["spp"] == 16}
    assert set(got) == {(-4, "none"), (0, "none"), (4, "none"), (0, "auto")}
    for stop in (-4, 4):
        out = tiling.denoise_image(model, config, expose(noisy, 2.0 ** stop), converged_passthrough=True,
                                   exposure="none")["default"]
        assert got[stop, "none"] == pytest.approx(metrics.relmse(out / 2.0 ** stop, reference), rel=1e-4)
    auto = tiling.denoise_image(model, config, noisy, converged_passthrough=True, exposure="auto")["default"]
    assert got[0, "auto"] == pytest.approx(metrics.relmse(auto, reference), rel=1e-4)
    # auto at another stop would give the stop-0 result: its factor absorbs the power of two
    brighter = tiling.denoise_image(model, config, expose(noisy, 16.0), converged_passthrough=True,
                                    exposure="auto")["default"]
    np.testing.assert_allclose(brighter / 16, auto, rtol=1e-5, atol=1e-6)
    assert len({round(got[s, "none"], 8) for s in (-4, 0, 4)}) == 3   # without it, the stop matters
    text = open(tmp_path / "out" / "exposure.md").read()
    spread = max(got[s, "none"] for s in (-4, 0, 4)) / min(got[s, "none"] for s in (-4, 0, 4))
    row = next(line for line in text.splitlines() if line.startswith("| a_0001 | 16 |"))
    assert f"| {spread:.2f} |" in row and row.endswith(f"| {got[0, 'auto'] / got[0, 'none']:.3f} |")
    assert "of 4** frames" in text


def test_the_table_summarises_the_frames_with_converged_references_apart(tmp_path):
    """Beside the means over every frame: the geometric means over the frames whose reference's own
    relMSE is at most 5e-4, with each denoiser over OIDN; a diverged value is printed in 3 digits."""
    rows = []
    for scene, own, kpcn in (("a_0000", 1e-4, 0.02), ("b_0000", 1e-4, 0.08), ("c_0000", 0.15, 1e50)):
        for method, value in (("noisy", 1.0), ("KPCN", kpcn), ("OIDN", 0.04)):
            rows.append({"scene": scene, "family": scene[0], "seenInTraining": False, "spp": 4, "method": method,
                         "relMSE": value, "edgeRelMSE": value, "MSE": 0.1, "PSNR": 20.0, "SSIM": 0.5,
                         "denoiseSeconds": 1.0, "pixels": 100, "referenceRelMSE": own})
    text = compare.markdown_table(rows)
    assert "c_0000 (0.15000)" in text and "| 1e+50 |" in text
    converged = text.split("**On the 2 frames whose references are converged**")[1]
    row = next(line for line in converged.splitlines() if line.startswith("| 4 |"))
    assert [c.strip() for c in row.strip("|").split("|")] == ["4", "1.00000", "0.04000", "0.04000", "1.00"]


@pytest.mark.parametrize("flags, message", [
    (["--mode=timing", "--maxSpp=48"], "--maxSpp=48 must be a power of two"),
    (["--mode=timing", "--maxSpp=0"], "--maxSpp"),    # absl's bound: one line too
    (["--mode=table", "--spp=4,16", "--imageSpp=8"], "--imageSpp=8 is not one of --spp=4,16"),
])
def test_bad_compare_flags_are_one_line_before_anything_runs(tmp_path, capsys, flags, message):
    argv = ["compare", *flags, f"--inputDir={tmp_path}/none", f"--gtDir={tmp_path}/none", f"--output={tmp_path}/out"]
    assert compare.COMMAND.run(compare.main, argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(tmp_path / "out")
