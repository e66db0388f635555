"""The held-out table (issue 27 item 4, issue 30 item 2): a tiny held-out set rendered by the real
renderer with half buffers, as `make heldout-data` renders it (--passes=0 --halfBuffers), and the
table mode on it with NFOR and the edge relMSE (the shipped KPCN)."""

import csv
import json
import os

import numpy as np
import pytest

from baselines.nfor import halves_from_layers, nfor
from conftest import ROOT
from initialize import SHIPPED_WEIGHTS
from kpcnlib import exr
from kpcnlib.errors import KpcnError
from kpcnlib.files import write_text_atomic
from renderer import dataset
from reports import compare

SCENE = os.path.join(ROOT, "renderer", "xml_scenes", "tabletop.xml")
SPP = [1, 2, 4]


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    """(folder, rows): the scene at 16 x 16, 1, 2 and 4 spp and a 16-spp reference, and its table."""
    folder = tmp_path_factory.mktemp("heldout")
    dataset.make_dataset(str(folder), [SCENE], 1, 0, SPP, 0, 16, 16, 16, progress=False, half_buffers=True)
    rows = compare.results_table(f"{folder}/input", f"{folder}/gt", SPP, SHIPPED_WEIGHTS, f"{folder}/table",
                                 image_spp=2, methods=["KPCN", "OIDN", "NFOR"])
    return folder, rows


def read(folder, spp):
    return exr.read_buffers(f"{folder}/input/tabletop_0000_{spp}spp.exr", extra=exr.HALF_BUFFER_LAYERS)


def reference_of(folder):
    return exr.read_buffers(f"{folder}/gt/tabletop_0000.exr", exr.REQUIRED_REFERENCE_LAYERS).layers["default"]


def edge_relmse_by_hand(x, r):
    """The 10% of pixels with the largest central-difference gradient of the reference's LDR
    luminance, their relMSE: written out again, apart from metrics.py."""
    luma = (np.clip(r, 0, 1) ** (1 / 2.2)) @ [0.2126, 0.7152, 0.0722]
    gy, gx = np.gradient(luma)
    order = np.argsort(-np.hypot(gx, gy).ravel(), kind="stable")[:int(np.ceil(0.1 * luma.size))]
    x, r = x.reshape(-1, 3)[order].astype(np.float64), r.reshape(-1, 3)[order].astype(np.float64)
    return float(np.mean((x - r) ** 2 / (r ** 2 + 0.01)))


def test_the_renders_carry_half_buffers_from_2_spp(heldout):
    folder, _ = heldout
    one = read(folder, 1)
    assert one.attributes["kpcn.variance"] == "spatial" and "defaultA" not in one.layers
    for spp in (2, 4):
        frame = read(folder, spp)
        assert frame.attributes["kpcn.passes"] == min(spp, 4) and set(exr.HALF_BUFFER_LAYERS) <= set(frame.layers)


def test_nfor_from_2_spp_finite_and_as_run_directly_none_at_1_spp(heldout):
    folder, rows = heldout
    reference = reference_of(folder)
    by = {(r["spp"], r["method"]): r for r in rows}
    assert [r["method"] for r in rows if r["spp"] == 1] == ["noisy", "KPCN", "OIDN"]
    for spp in (2, 4):
        assert [r["method"] for r in rows if r["spp"] == spp] == ["noisy", "KPCN", "OIDN", "NFOR"]
        row = by[(spp, "NFOR")]
        assert all(np.isfinite(row[k]) for k in ("relMSE", "edgeRelMSE", "SSIM", "PSNR")) and row["denoiseSeconds"] > 0
        image = nfor(*halves_from_layers(read(folder, spp).layers))
        assert row["relMSE"] == pytest.approx(float(np.mean((image - reference.astype(np.float64)) ** 2
                                                            / (reference.astype(np.float64) ** 2 + 0.01))), rel=1e-9)
        assert row["relMSE"] < by[(spp, "noisy")]["relMSE"]
    table = open(f"{folder}/table/results.md").read()
    one_spp = table.split("**2 spp**")[0]
    header = next(line for line in one_spp.splitlines() if line.startswith("| scene"))
    cells = next(line for line in one_spp.splitlines() if line.startswith("| tabletop_0000")).split(" | ")
    columns = header.split(" | ")
    assert all(cells[columns.index(f"NFOR {label}")] == "—" for label in ("relMSE", "edge relMSE", "SSIM"))
    with open(f"{folder}/table/results.csv") as f:
        assert sorted(int(r["spp"]) for r in csv.DictReader(f) if r["method"] == "NFOR") == [2, 4]


def test_the_edge_relmse_is_reported_and_equals_a_direct_computation(heldout):
    folder, rows = heldout
    reference = reference_of(folder)
    for spp in SPP:
        noisy = [r for r in rows if r["spp"] == spp and r["method"] == "noisy"][0]
        direct = edge_relmse_by_hand(read(folder, spp).layers["default"], reference)
        assert noisy["edgeRelMSE"] == pytest.approx(direct, rel=1e-9)
        assert noisy["edgeRelMSE"] != pytest.approx(noisy["relMSE"], rel=1e-3)
    for spp in (2, 4):
        image = nfor(*halves_from_layers(read(folder, spp).layers))
        row = [r for r in rows if r["spp"] == spp and r["method"] == "NFOR"][0]
        assert row["edgeRelMSE"] == pytest.approx(edge_relmse_by_hand(image, reference), rel=1e-9)
    table = open(f"{folder}/table/results.md").read()
    assert "| KPCN edge relMSE |" in table and f"{rows[0]['edgeRelMSE']:.4f}" in table
    # the reference's own relMSE per frame, and this 16-spp one named as above the target
    # tabletop is none of the shipped weights' training families, so the row names it unseen
    assert rows[0]["seenInTraining"] is False
    assert f"| tabletop_0000 (unseen family) | {rows[0]['referenceRelMSE']:.5f} |" in table
    assert rows[0]["referenceRelMSE"] > compare.REFERENCE_TARGET
    assert f"above 0.0005 (render them with more samples): tabletop_0000 ({rows[0]['referenceRelMSE']:.5f})" in table
    assert "**Seconds per frame**" in table and os.path.exists(f"{folder}/table/tabletop_0000.png")


def test_the_methods_flag_chooses_the_columns(heldout, capsys):
    folder, _ = heldout
    common = ["compare", "--mode=table", f"--inputDir={folder}/input", f"--gtDir={folder}/gt", "--spp=1,2",
              f"--output={folder}/methods"]
    assert compare.COMMAND.run(compare.main, common + ["--methods=NFOR"]) == 0
    with open(f"{folder}/methods/results.csv") as f:
        assert [(r["spp"], r["method"]) for r in csv.DictReader(f)] == [("1", "noisy"), ("2", "noisy"), ("2", "NFOR")]
    assert compare.COMMAND.run(compare.main, common + ["--methods=NFOR,BM3D"]) == 2
    assert compare.COMMAND.run(compare.main, common + ["--methods=DPCN", "--dpcnWeights="]) == 2
    assert "--methods=DPCN" in capsys.readouterr().err


def test_combining_two_estimates_weighs_means_by_samples_and_variances_by_their_square():
    from renderer.refine import combine
    old = {"default": np.full((1, 1, 3), 2.0, np.float32), "defaultVariance": np.full((1, 1, 1), 0.4, np.float32)}
    new = {"default": np.full((1, 1, 3), 5.0, np.float32), "defaultVariance": np.full((1, 1, 1), 0.1, np.float32)}
    out = combine(old, 1, new, 3)
    assert out["default"][0, 0, 0] == pytest.approx((2 + 3 * 5) / 4)
    assert out["defaultVariance"][0, 0, 0] == pytest.approx((0.4 + 9 * 0.1) / 16)


def test_refining_a_reference_adds_samples_from_a_stream_of_its_own(tmp_path):
    """renderer refine on a real render: 16 -> 48 -> 64 spp, the exposure kept, the variance of the
    mean falling as 1/N, nothing done a second time; the combined mean is the weighted mean of
    the old file and the new samples (as refine documents: the stream named by N)."""
    from renderer import refine, render, scenes
    dataset.make_dataset(str(tmp_path), [SCENE], 1, 0, [4], 0, 16, 16, 16, progress=False)
    path = f"{tmp_path}/gt/tabletop_0000.exr"
    before = exr.read_buffers(path)
    result = refine.refine(str(tmp_path), "tabletop_0000", 48)
    assert (result["before"], result["after"]) == (16, 48)
    after = exr.read_buffers(path)
    assert after.attributes["kpcn.spp"] == 48 and after.attributes["kpcn.refinements"] == "16+32"
    assert after.attributes["kpcn.exposure"] == before.attributes["kpcn.exposure"]
    scene, camera, _ = scenes.load(SCENE)
    extra = render.render_layers(scene, camera, 16, 16, 32, 0, render.stream_seed(dataset.scene_stem(SCENE), 0, "reference", 16))
    extra = refine.expose(extra, before.attributes["kpcn.exposure"])
    expected = (16 * before.layers["default"].astype(np.float64) + 32 * extra["default"]) / 48
    np.testing.assert_allclose(after.layers["default"], expected, rtol=1e-5, atol=1e-6)
    ratio = after.layers["defaultVariance"].mean() / before.layers["defaultVariance"].mean()
    assert 0.2 < ratio < 0.5   # 16 / 48 = 1/3 in expectation
    assert refine.refine(str(tmp_path), "tabletop_0000", 48)["after"] == 48   # already there: skipped
    refine.refine(str(tmp_path), "tabletop_0000", 64)
    assert exr.read_buffers(path).attributes["kpcn.refinements"] == "16+32+16"
    with pytest.raises(refine.UsageError, match="no family 'hallway'"):
        refine.scene_of("hallway_0000", {"families": [SCENE]})
    empty = tmp_path / "empty"   # another assets folder: its samples would be of another scene
    empty.mkdir()
    with pytest.raises(refine.UsageError, match=r"dataset.json: the dataset was rendered with assets assets-\w+, "
                                                 r"this refine would use procedural \(--assetsDir\)"):
        refine.refine(str(tmp_path), "tabletop_0000", 128, assets_dir=str(empty))
    settings = json.load(open(f"{tmp_path}/dataset.json"))
    write_text_atomic(f"{tmp_path}/dataset.json", json.dumps(settings | {"renderer": "mitsuba 0.0.1 scalar_rgb"}))
    with pytest.raises(refine.UsageError, match="rendered with renderer mitsuba 0.0.1 scalar_rgb, this refine would use"):
        refine.refine(str(tmp_path), "tabletop_0000", 128)
    with pytest.raises(refine.UsageError, match=r"with assets assets-\w+, this refine would use procedural "
                                                 r"\(--assetsDir\); renderer mitsuba 0.0.1 scalar_rgb, this"):
        refine.refine(str(tmp_path), "tabletop_0000", 128, assets_dir=str(empty))   # both named in one line
    assert exr.read_buffers(path).attributes["kpcn.refinements"] == "16+32+16"   # untouched
    older = {k: v for k, v in settings.items() if k not in ("assets", "renderer")}   # a dataset older than the keys
    write_text_atomic(f"{tmp_path}/dataset.json", json.dumps(older))
    assert refine.refine(str(tmp_path), "tabletop_0000", 80)["after"] == 80
    for text, message in (("[1, 2]", "not a JSON object"), ("{", "not JSON"),
                          (json.dumps({"width": 16}), "dataset settings without height, passes, families")):
        write_text_atomic(f"{tmp_path}/dataset.json", text)
        with pytest.raises(KpcnError, match=f"dataset.json: .*{message}"):
            refine.refine(str(tmp_path), "tabletop_0000", 128)
    os.remove(f"{tmp_path}/dataset.json")
    with pytest.raises(render.RenderError, match="dataset.json: no such file"):
        refine.refine(str(tmp_path), "tabletop_0000", 128)
    with pytest.raises(refine.UsageError, match="gt/random_0001.exr: no such reference"):
        refine.refine(str(tmp_path), "random_0001", 64)


def test_a_refinement_in_pieces_is_the_refinements_one_after_another_and_keeps_what_it_did(tmp_path, monkeypatch):
    """refine(chunk=16) from 16 to 48 spp renders two pieces of 16, each from the stream its N names,
    so it writes the file 16 -> 32 -> 48 that two refine calls would; killed in its second piece, the
    file holds the first (32 spp), and a rerun finishes from there."""
    from renderer import refine, render
    for folder in ("pieces", "calls", "killed"):
        dataset.make_dataset(str(tmp_path / folder), [SCENE], 1, 0, [4], 0, 16, 16, 16, progress=False)
    assert refine.refine(str(tmp_path / "pieces"), "tabletop_0000", 48, chunk=16)["after"] == 48
    refine.refine(str(tmp_path / "calls"), "tabletop_0000", 32)
    refine.refine(str(tmp_path / "calls"), "tabletop_0000", 48)
    pieces = exr.read_buffers(f"{tmp_path}/pieces/gt/tabletop_0000.exr")
    calls = exr.read_buffers(f"{tmp_path}/calls/gt/tabletop_0000.exr")
    assert pieces.attributes["kpcn.refinements"] == calls.attributes["kpcn.refinements"] == "16+16+16"
    for layer in calls.layers:   # to 1e-4: the renderer's threads sum in their own order
        np.testing.assert_allclose(pieces.layers[layer], calls.layers[layer], rtol=1e-4, atol=1e-6, err_msg=layer)
    real, rendered = render.render_layers, []

    def killed_in_the_second_piece(*arguments, **options):
        if rendered:
            raise KeyboardInterrupt
        rendered.append(1)
        return real(*arguments, **options)

    monkeypatch.setattr(render, "render_layers", killed_in_the_second_piece)
    with pytest.raises(KeyboardInterrupt):
        refine.refine(str(tmp_path / "killed"), "tabletop_0000", 48, chunk=16)
    assert exr.read_buffers(f"{tmp_path}/killed/gt/tabletop_0000.exr").attributes["kpcn.spp"] == 32
    monkeypatch.setattr(render, "render_layers", real)
    assert refine.refine(str(tmp_path / "killed"), "tabletop_0000", 48, chunk=16)["before"] == 32
    finished = exr.read_buffers(f"{tmp_path}/killed/gt/tabletop_0000.exr")
    np.testing.assert_allclose(finished.layers["default"], calls.layers["default"], rtol=1e-4, atol=1e-6)
