"""The held-out table (issue 27 item 4, issue 30 item 2): a tiny held-out set rendered by the real
renderer with half buffers, as `make heldout-data` renders it (--passes=0 --halfBuffers), and the
table mode on it with NFOR and the edge relMSE (the shipped KPCN)."""

import csv
import os

import numpy as np
import pytest

from baselines.nfor import halves_from_layers, nfor
from conftest import ROOT
from initialize import SHIPPED_WEIGHTS
from kpcnlib import exr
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
    assert f"| tabletop_0000 | {rows[0]['referenceRelMSE']:.5f} |" in table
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
