"""The reference-convergence measurement (reports/convergence.py)."""

import json

import numpy as np
import pytest

from reports import convergence


def test_pair_error_is_the_relmse_of_one_render_against_the_truth():
    rng = np.random.default_rng(0)
    truth = rng.random((200, 200, 3)) * 2
    sigma = 0.05
    a, b = (truth + rng.normal(0, sigma, truth.shape) for _ in range(2))
    expected = np.mean(sigma ** 2 / (truth ** 2 + 0.01))   # what relMSE(a, truth) is on average
    np.testing.assert_allclose(convergence.pair_error(a, b), expected, rtol=0.05)
    # and relmse(a, truth) itself agrees (the estimator needs no truth)
    from metrics import relmse
    np.testing.assert_allclose(convergence.pair_error(a, b), relmse(a, truth), rtol=0.05)
    assert convergence.pair_error(a, a) == 0


def test_suggested_spp_is_the_smallest_power_of_two_meeting_the_target():
    # err falls as 1/N: err(1024) = 1e-3 needs 2048 for 5e-4, 4096 for 2.5e-4
    assert convergence.suggest_spp({256: 4e-3, 1024: 1e-3}, 5e-4, 1024, 16384) == 2048
    assert convergence.suggest_spp({256: 4e-3, 1024: 1e-3}, 2.5e-4, 1024, 16384) == 4096
    assert convergence.suggest_spp({1024: 1e-5}, 5e-4, 1024, 16384) == 1024        # the floor
    assert convergence.suggest_spp({1024: 1.0}, 5e-4, 1024, 16384) == 16384        # the cap


def test_the_command_measures_a_family(tmp_path):
    out = tmp_path / "convergence.json"
    assert convergence.COMMAND.run(convergence.main, ["x", "--families=cornell", "--variants=1", "--size=8",
                                                      "--spp=8,32", f"--output={out}"]) == 0
    result = json.load(open(out))
    errors = result["families"]["cornell"]["variants"]["0"]
    assert errors["8"] > errors["32"] > 0   # more samples, less error
    # 1/N from the largest count: the smallest power of two from --minSpp (1024) whose error, scaled
    # from 32 spp, is within --target (5e-4), at most --maxSpp (16384)
    needed = errors["32"] * 32 / 5e-4
    expected = min(16384, 1024 * 2 ** max(0, int(np.ceil(np.log2(needed / 1024)))))
    assert result["families"]["cornell"]["referenceSpp"] == expected


@pytest.mark.parametrize("flags, message", [
    (["--spp=256,many"], "--spp=256,many: sample counts"), (["--spp=0,8"], "sample counts of at least 1"),
    (["--target=0"], "--target=0.0: a relMSE above 0"), (["--minSpp=4096", "--maxSpp=2048"], "is above --maxSpp"),
    (["--families=cornel"], "--families: unknown cornel")])
def test_bad_flags_are_one_line_before_any_render(tmp_path, capsys, flags, message):
    out = tmp_path / "convergence.json"
    assert convergence.COMMAND.run(convergence.main, ["x", *flags, f"--output={out}"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
