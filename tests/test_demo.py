"""demo.py, the README's first command, end to end on a tiny frame: render, KPCN, OIDN, metrics."""

import json

import pytest

import demo
import metrics
from initialize import SHIPPED_WEIGHTS
from kpcnlib import exr


@pytest.mark.parametrize("spp", [1, 6])   # 6: four passes of 2, 2, 1, 1 samples (4 does not divide it)
def test_the_demo_runs_at_an_spp_that_four_passes_do_not_divide(tmp_path, spp):
    summary = demo.run("cornell", 0, spp, 10, 24, SHIPPED_WEIGHTS, str(tmp_path))
    noisy = exr.read_buffers(f"{tmp_path}/noisy.exr")
    assert noisy.attributes["kpcn.spp"] == spp
    assert noisy.attributes["kpcn.variance"] == ("spatial" if spp == 1 else "passes")
    assert noisy.attributes["kpcn.passes"] == min(4, spp)
    assert exr.read_buffers(f"{tmp_path}/reference.exr").attributes["kpcn.spp"] == 10   # 3 + 3 + 2 + 2
    assert json.load(open(tmp_path / "metrics.json")) == json.loads(json.dumps(summary))
    assert set(summary["metrics"]) == {"noisy", "KPCN", "OIDN"}
    # the figures are those of the images written, against the reference written
    reference = exr.read_buffers(f"{tmp_path}/reference.exr").layers["default"]
    for method, name in (("noisy", "noisy"), ("KPCN", "kpcn"), ("OIDN", "oidn")):
        image = exr.read_buffers(f"{tmp_path}/{name}.exr", ("default",)).layers["default"]
        assert summary["metrics"][method]["relMSE"] == pytest.approx(metrics.relmse(image, reference), rel=1e-6), method
    assert (tmp_path / "comparison.png").stat().st_size > 0
