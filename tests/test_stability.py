"""The stability suite: every extreme case ends with finite output (or a clear error), as documented."""

import os
import subprocess
import sys

import numpy as np
import pytest

from reports import stability
from conftest import ROOT
from kpcnlib import errors, exr

ALL_CASES = list(stability.CASES) + list(stability.FILE_CASES)


@pytest.fixture(scope="module")
def models():
    return stability.tiny_models()


@pytest.mark.parametrize("case", ALL_CASES)
def test_case_gives_finite_features_and_outputs_of_the_input_size(case, models, tmp_path):
    row = stability.run_case(case, models, str(tmp_path))
    assert row["features non-finite"] == 0
    for label in models:
        assert row[f"{label} non-finite"] == 0, f"{case}: {label} gave {row[f'{label} non-finite']} non-finite values"
        assert row[f"{label} output"].shape == tuple(row["size"]) + (3,)


def test_every_case_has_its_behaviour_documented():
    assert set(stability.BEHAVIOUR) == set(ALL_CASES)


def test_kpcn_returns_a_constant_image_unchanged(models):
    layers, _ = stability.case_layers("constant image")
    for label, (model, config) in models.items():
        if config.model != "KPCN":
            continue
        out = stability.run_case("constant image", {label: (model, config)})[f"{label} output"]
        np.testing.assert_allclose(out, 0.5, rtol=1e-5, err_msg=label)   # diffuse 0.3 + specular 0.2


def test_black_image_stays_black_and_kpcn_skips_both_networks(models):
    row = stability.run_case("black image", models)
    for label, (_, config) in models.items():
        if config.model == "KPCN":   # exact: a kernel average of zeros
            assert row[f"{label} skipped"] == ["diffuse", "specular"]
            assert not np.any(row[f"{label} output"])
        else:                        # DPCN's output is the network's: nothing proves it zero
            assert row[f"{label} skipped"] == [] and np.isfinite(row[f"{label} output"]).all()


def test_specular_zero_everywhere_skips_the_kpcn_specular_network(models):
    row = stability.run_case("specular zero everywhere", models)
    for label, (_, config) in models.items():
        assert row[f"{label} skipped"] == (["specular"] if config.model == "KPCN" else [])


def test_non_finite_input_is_counted_and_warned_about(tmp_path):
    layers, _ = stability.case_layers("NaN in every layer")
    path = str(tmp_path / "nan.exr")
    exr.write_buffers(path, layers)
    with pytest.warns(errors.NonFiniteInputWarning) as warned:
        buffer = exr.read_buffers(path)
    assert set(buffer.nonfinite) == set(layers) and all(v > 0 for v in buffer.nonfinite.values())
    # one warning a layer, naming the file, the layer and its count
    messages = [str(w.message) for w in warned]
    assert len(messages) == len(layers)
    for name, count in buffer.nonfinite.items():
        assert sum(m.startswith(f"{path}: layer '{name}' has {count} non-finite values") for m in messages) == 1, name


def test_half_float_fireflies_overflow_to_inf_and_are_zeroed(tmp_path):
    layers, messages = stability.case_layers("half-float EXR", str(tmp_path))
    assert any("non-finite values" in m for m in messages)       # 1e6 does not fit in a half float
    assert all(np.isfinite(v).all() for v in layers.values())


def test_release_layout_reads_back_the_same_layers(tmp_path):
    source = stability.synthetic_frame(18, 21, seed=15)
    layers, messages = stability.case_layers(stability.FILE_CASES[1], str(tmp_path))
    assert not messages
    for name in exr.REQUIRED_NOISY_LAYERS + ("default",):
        np.testing.assert_allclose(layers[name], source[name], rtol=1e-6, err_msg=name)


def test_network_input_clamp_keeps_float32_max_variances_finite(models):
    row = stability.run_case("huge variances (3e38)", models)
    assert all(row[f"{m} non-finite"] == 0 for m in models)


def test_report_command_prints_every_case():
    result = subprocess.run([sys.executable, "-m", "reports.stability", "--precisions=float32"], cwd=ROOT, capture_output=True,
                            text=True, timeout=600, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for case in ALL_CASES:
        assert case in result.stdout
    assert "every output finite" in result.stdout


def test_an_unknown_precision_is_one_line_before_any_model_is_built(capsys):
    argv = ["stability", "--precisions=float32,bf16"]
    assert stability.COMMAND.run(stability.main, argv) == 2
    assert capsys.readouterr().err == ("python -m reports.stability: --precisions=float32,bf16: some of "
                                       "float32,mixed_bfloat16\n")
