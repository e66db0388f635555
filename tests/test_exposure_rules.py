"""The candidate exposure rules of reports/exposure_rules.py: exact on small cases."""

import numpy as np

from kpcnlib.exposure import exposure_for, expose
from reports import exposure_rules as R


def test_block_means_and_the_geometric_mean_level():
    image = np.arange(64, dtype=np.float64).reshape(8, 8)
    means = R.block_means(image, 4)
    assert means.shape == (2, 2)
    assert means[0, 0] == image[:4, :4].mean() and means[1, 1] == image[4:, 4:].mean()
    assert R.block_means(image[:3, :3], 4).shape == (1, 1)            # smaller than a block: its mean
    lum = np.full((32, 32), 0.25)
    lum[:16, :16] = 4.0                                                # blocks of 0.25, 0.25, 0.25, 4
    assert np.isclose(R.geometric_mean_level(lum), np.exp((3 * np.log(0.25) + np.log(4.0)) / 4))
    lum[16:, :] = 0                                                    # black blocks do not count
    assert np.isclose(R.geometric_mean_level(lum), np.exp((np.log(0.25) + np.log(4.0)) / 2))
    assert R.geometric_mean_level(np.zeros((20, 20))) == 0.0


def test_rules_choose_powers_of_two_and_the_oracle_is_the_training_rule():
    rng = np.random.default_rng(0)
    reference = np.repeat(np.linspace(0.02, 0.108, 64)[None, :, None], 64, axis=0).repeat(3, axis=2)   # a smooth ramp
    noisy = reference * rng.exponential(1.0, (64, 64, 1))                # unbiased, heavy-tailed noise
    noisy[5, 5] = 1e4                                                  # a firefly
    factors = R.rule_factors(noisy, reference, key=0.18)
    for rule, factor in factors.items():
        assert np.log2(factor) == int(np.log2(factor)), rule
    assert factors["none"] == 1.0 and factors["reference"] == exposure_for(reference)
    # the noise lifts the noisy 90th percentile, so the plain rule darkens more than the reference's;
    # averaging over blocks undoes most of it
    assert factors["percentile"] < factors["reference"]
    assert abs(np.log2(factors["block percentile"] / factors["reference"])) < abs(
        np.log2(factors["percentile"] / factors["reference"]))
    # a frame 2^k brighter gets factors 2^-k (away from the limits)
    brighter = R.rule_factors(noisy * 8, reference * 8, key=0.18)
    for rule in ("percentile", "block percentile", "median percentile", "geometric mean", "reference"):
        assert brighter[rule] == factors[rule] / 8, rule


def test_the_training_key_is_the_average_level_of_exposed_references():
    references = [np.full((32, 32, 3), v) for v in (0.01, 3.0)]
    levels = [R.geometric_mean_level(expose({"default": r}, exposure_for(r))["default"] @ np.array(
        (0.2126, 0.7152, 0.0722))) for r in references]
    assert np.isclose(R.training_key(references), np.exp(np.mean(np.log(levels))))


def test_a_bad_spp_list_is_one_line(tmp_path, capsys):
    argv = ["x", "--spp=1,two", f"--inputDir={tmp_path}", f"--gtDir={tmp_path}", f"--output={tmp_path}/out"]
    assert R.COMMAND.run(R.main, argv) == 2
    assert capsys.readouterr().err == "python -m reports.exposure_rules: --spp=1,two: sample counts, e.g. 1,2,4,16,64\n"
