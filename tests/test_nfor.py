"""NFOR (baselines/nfor.py, Bitterli et al. 2016): exact where the colour is an affine function of
the features, finite on extreme input, its NL-means weights, NL-means filter and collaborative
regression against slow loops over pixels written here from the docstrings' formulas, its MSE
estimate and bandwidth selection, and less error than the noisy input on a synthetic frame."""

import numpy as np
import pytest
from scipy.ndimage import uniform_filter

import baselines
import baselines.nfor as nfor_module
from baselines.nfor import (collaborative_regression, estimate_mse, halves_from_layers, nfor, nlmeans_filter,
                            nlmeans_weights, prefilter_features, select_bandwidths, window_offsets)


def relmse(x, reference):
    return float(np.mean((x - reference) ** 2 / (reference ** 2 + 0.01)))


def features(h, w):
    """Albedo and normals constant on regions with straight edges, a depth ramp with a step."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    right, low = (xx >= w // 2)[..., None], (yy >= 0.4 * h)[..., None]
    albedo = np.where(right, [0.8, 0.3, 0.2], [0.2, 0.6, 0.9]) * np.where(xx + yy > 0.9 * h, 0.5, 1.0)[..., None]
    normal = np.where(low, [0.0, 0.0, 1.0], [0.0, 0.6, 0.8])
    depth = (2.0 + 0.05 * yy + 0.02 * xx + 3.0 * (xx > 0.7 * w))[..., None]
    return albedo, normal, depth


def halves(h, w, colour, sigma, seed=0, feature_sigma=0.0):
    """Two independent noisy halves of `colour`: noise of standard deviation sigma * (0.2 + colour),
    its variance declared in defaultVariance."""
    rng = np.random.default_rng(seed)
    albedo, normal, depth = features(h, w)
    std = sigma * (0.2 + np.abs(colour))
    out = []
    for _ in range(2):
        out.append({"default": colour + std * rng.standard_normal(colour.shape),
                    "defaultVariance": (std ** 2).mean(axis=2, keepdims=True),
                    "albedo": albedo + feature_sigma * rng.standard_normal(albedo.shape),
                    "normal": normal, "depth": depth})
    return out


def smooth_frame(h, w):
    """Albedo times smooth, non-linear shading that changes with the normal."""
    albedo, normal, _ = features(h, w)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    shading = (0.5 + 0.5 * np.sin(3 * xx + 2 * yy))[..., None] * (0.6 + 0.4 * normal[..., 2:3])
    return albedo * shading


# --- (a) exact on an affine function of the features ------------------------------------------

@pytest.mark.parametrize("declared_variance", [0.001, 0.05])   # weights of a few pixels, of most of the window
def test_exact_where_the_colour_is_an_affine_function_of_the_features(declared_variance):
    h, w = 26, 24
    albedo, normal, depth = features(h, w)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(3)
    coefficients = rng.uniform(-1, 1, size=(7, 3))
    colour = (0.5 + np.concatenate([albedo, normal, depth], axis=2) @ coefficients
              + 0.01 * xx[..., None] - 0.02 * yy[..., None])
    half = {"default": colour, "defaultVariance": np.full((h, w, 1), declared_variance),
            "albedo": albedo, "normal": normal, "depth": depth}
    out = nfor(half, dict(half))
    assert out.shape == (h, w, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, colour, rtol=0, atol=2e-6 * np.abs(colour).max())


def test_the_regression_alone_is_exact_on_noisy_weights():
    # the regression step reproduces an affine colour for any weights, the collaborative average too
    h, w = 16, 14
    rng = np.random.default_rng(4)
    f = rng.uniform(0, 1, size=(h, w, 4))
    colour = 0.3 + f @ rng.uniform(-2, 2, size=(4, 3))
    weights = rng.uniform(0.05, 1.0, size=(h, w, 49))
    out = collaborative_regression(colour, f, weights=weights, radius=3)   # the default ridge: a bias of its order
    np.testing.assert_allclose(out, colour, rtol=0, atol=2e-6 * np.abs(colour).max())
    out = collaborative_regression(colour, f, weights=weights, radius=3, ridge=0.0)
    np.testing.assert_allclose(out, colour, rtol=0, atol=1e-10)


def test_a_firefly_of_one_half_is_not_kept_the_halves_are_filtered_against_each_other():
    # a half's colour is fit with weights from the other half's colour: a firefly that only half A
    # has does not isolate itself (weights from its own half would keep it: about 8 here; 1.4 with
    # the per-channel weights, 0.5 with one weight of all channels)
    h, w = 32, 32
    reference = smooth_frame(h, w)
    a, b = halves(h, w, reference, 0.1, seed=3)
    a["default"][16, 10] += 20.0
    a["default"][8, 24] += 20.0
    out = nfor(a, b)
    assert (0.5 * (a["default"] + b["default"]) - reference).max() > 9.0
    assert (out - reference).max() < 2.0
    assert (nfor(a, b, channel_weights="mean") - reference).max() < 1.0


# --- (b) finite on extreme input --------------------------------------------------------------

def firefly_halves(h, w):
    a, b = halves(h, w, smooth_frame(h, w), 0.2, seed=5)
    a["default"][3, 4] = [np.inf, -np.inf, np.nan]
    a["default"][10, 10] = [1e38, 3e38, -1e38]
    b["default"][7, 2] = 1e38
    b["default"][0, 0] = [np.nan, 1.0, np.inf]
    a["defaultVariance"][5, 5] = np.inf
    a["defaultVariance"][6, 6] = np.nan
    b["defaultVariance"][8, 8] = 1e38
    b["defaultVariance"][9, 9] = -1.0
    a["albedo"][2, 2] = np.nan
    b["normal"][4, 4] = [np.inf, 1e38, -np.inf]
    a["depth"][1, 1] = 1e38
    return a, b


def constant_feature_halves(h, w):
    a, b = halves(h, w, smooth_frame(h, w), 0.3, seed=6)
    for half in (a, b):
        half["albedo"] = np.full((h, w, 3), 0.5)
        half["normal"] = np.broadcast_to([0.0, 0.0, 1.0], (h, w, 3))
        half["depth"] = np.ones((h, w, 1))
    return a, b


def zero_variance_halves(h, w):
    a, b = halves(h, w, smooth_frame(h, w), 0.3, seed=7)
    a["defaultVariance"][:] = 0.0
    b["defaultVariance"][:] = 0.0
    return a, b


def black_halves(h, w):
    zero3, zero1 = np.zeros((h, w, 3)), np.zeros((h, w, 1))
    half = {"default": zero3, "defaultVariance": zero1, "albedo": zero3, "normal": zero3, "depth": zero1}
    return half, dict(half)


@pytest.mark.parametrize("make, h, w", [
    (firefly_halves, 24, 24),
    (constant_feature_halves, 20, 24),
    (zero_variance_halves, 20, 20),
    (black_halves, 16, 16),
    (black_halves, 1, 1),
    (smooth_frame, 1, 1), (smooth_frame, 2, 3), (smooth_frame, 5, 4), (smooth_frame, 1, 30), (smooth_frame, 9, 2),
])
def test_finite_on_extreme_input(make, h, w):
    if make is smooth_frame:   # frames smaller than the 19 x 19 window and the 7 x 7 patches
        a, b = halves(h, w, smooth_frame(h, w), 0.3, seed=8)
    else:
        a, b = make(h, w)
    out = nfor(a, b)
    assert out.shape == (h, w, 3) and out.dtype == np.float32
    assert np.isfinite(out).all()
    if make is black_halves:
        assert not out.any()


def test_finite_on_float32_maximum_everywhere():
    h, w = 12, 12
    big = np.float32(3.4e38)
    a = {"default": np.full((h, w, 3), big), "defaultVariance": np.full((h, w, 1), big),
         "albedo": np.full((h, w, 3), big), "normal": np.full((h, w, 3), -big), "depth": np.full((h, w, 1), big)}
    b = dict(a, default=np.zeros((h, w, 3)))
    assert np.isfinite(nfor(a, b)).all()


# --- (c) the steps against slow loops over pixels ---------------------------------------------

def test_window_offsets_are_row_major():
    """The layout every weight array's last axis has (and the reference loops below index by):
    offset index (dy + r)(2r + 1) + (dx + r)."""
    assert window_offsets(1).tolist() == [[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 0], [0, 1],
                                          [1, -1], [1, 0], [1, 1]]
    offsets = window_offsets(3)
    assert all(offsets[(dy + 3) * 7 + dx + 3].tolist() == [dy, dx] for dy in range(-3, 4) for dx in range(-3, 4))


def reference_weights(guide, variance, radius, patch_radius, k, eps=nfor_module.DEFAULTS["eps"],
                      channel_weights="mean"):
    """w(p, q) by loops, from the formula in _Guide.distance's docstring; "min": each channel's patch
    distance on its own, the smallest of the channels' weights."""
    h, w, channels = guide.shape
    variance = np.broadcast_to(variance, guide.shape)
    out = np.zeros((h, w, (2 * radius + 1) ** 2))
    for py in range(h):
        for px in range(w):
            for o, (dy, dx) in enumerate(window_offsets(radius)):
                qy, qx = py + dy, px + dx
                if not (0 <= qy < h and 0 <= qx < w):
                    continue
                total, totals, count = 0.0, np.zeros(channels), 0
                for sy in range(-patch_radius, patch_radius + 1):
                    for sx in range(-patch_radius, patch_radius + 1):
                        ay, ax, by, bx = py + sy, px + sx, qy + sy, qx + sx
                        if not (0 <= ay < h and 0 <= ax < w and 0 <= by < h and 0 <= bx < w):
                            continue
                        per_channel = []
                        for i in range(channels):
                            vp, vq = variance[ay, ax, i], variance[by, bx, i]
                            per_channel.append(((guide[ay, ax, i] - guide[by, bx, i]) ** 2 - (vp + min(vp, vq)))
                                               / (eps + vp + vq))
                        total += min(sum(per_channel) / channels, 1e4)
                        totals += np.minimum(per_channel, 1e4)
                        count += 1
                if channel_weights == "min":
                    out[py, px, o] = min(np.exp(-max(t / count, 0.0) / k ** 2) for t in totals)
                else:
                    out[py, px, o] = np.exp(-max(total / count, 0.0) / k ** 2)
    return out


def reference_regression(colour, features, weights, radius, use_position=True):
    """The collaborative weighted least squares by loops over pixels (numpy.linalg.lstsq)."""
    h, w, channels = colour.shape
    num, den = np.zeros((h, w, channels)), np.zeros((h, w))
    for py in range(h):
        for px in range(w):
            rows, targets, ws, where = [], [], [], []
            for o, (dy, dx) in enumerate(window_offsets(radius)):
                qy, qx = py + dy, px + dx
                if 0 <= qy < h and 0 <= qx < w:
                    position = [qx - px, qy - py] if use_position else []
                    rows.append([1.0] + position + list(features[qy, qx] - features[py, px]))
                    targets.append(colour[qy, qx])
                    ws.append(weights[py, px, o])
                    where.append((qy, qx))
            x, y, root = np.array(rows), np.array(targets), np.sqrt(np.array(ws))
            beta = np.linalg.lstsq(x * root[:, None], y * root[:, None], rcond=None)[0]
            for (qy, qx), row, wq in zip(where, x, ws):
                num[qy, qx] += wq * (row @ beta)
                den[qy, qx] += wq
    return num / den[:, :, None]


@pytest.mark.parametrize("channel_weights", ["mean", "min"])
@pytest.mark.parametrize("variance_channels", [1, 3])
def test_nlmeans_weights_against_a_loop(variance_channels, channel_weights):
    rng = np.random.default_rng(9)
    h, w = 9, 10
    guide = rng.uniform(0, 1, size=(h, w, 3))
    guide[:, 6:] += 0.8   # an edge: weights near 0 across it
    guide[:5, :, 1] += 0.5 * (np.arange(w) >= 3)   # an edge in one channel only: "min" and "mean" differ
    variance = rng.uniform(0.001, 0.05, size=(h, w, variance_channels))
    expected = reference_weights(guide, variance, radius=3, patch_radius=1, k=0.7, channel_weights=channel_weights)
    other = reference_weights(guide, variance, radius=3, patch_radius=1, k=0.7,
                              channel_weights={"mean": "min", "min": "mean"}[channel_weights])
    assert np.abs(expected - other).max() > 0.1
    got = nlmeans_weights(guide, variance, radius=3, patch_radius=1, k=0.7, channel_weights=channel_weights)
    assert got.shape == (h, w, 49)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    assert 0.01 < got.mean() < 0.9   # the test is not trivially all ones or all zeros
    np.testing.assert_allclose(got[:, :, 24], 1.0)   # the pixel's own weight


def test_nlmeans_filter_against_a_loop():
    rng = np.random.default_rng(10)
    h, w = 10, 12
    guide = rng.uniform(0, 1, size=(h, w, 3))
    variance = rng.uniform(0.01, 0.1, size=(h, w, 1))
    image = rng.normal(size=(h, w, 2))
    weights = reference_weights(guide, variance, radius=2, patch_radius=1, k=1.0)
    expected = np.zeros_like(image)
    for py in range(h):
        for px in range(w):
            num, den = np.zeros(2), 0.0
            for o, (dy, dx) in enumerate(window_offsets(2)):
                if 0 <= py + dy < h and 0 <= px + dx < w:
                    num += weights[py, px, o] * image[py + dy, px + dx]
                    den += weights[py, px, o]
            expected[py, px] = num / den
    got = nlmeans_filter(image, guide, variance, radius=2, patch_radius=1, k=1.0)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("use_position", [True, False])
def test_collaborative_regression_against_a_loop(use_position):
    rng = np.random.default_rng(11)
    h, w = 12, 12
    f = rng.uniform(0, 1, size=(h, w, 3))
    colour = np.sin(4 * f[..., :1]) + rng.normal(scale=0.3, size=(h, w, 3))   # not affine: the fit matters
    weights = rng.uniform(0.05, 1.0, size=(h, w, 25))
    weights[:, :, 12] = 1.0
    expected = reference_regression(colour, f, weights, radius=2, use_position=use_position)
    got = collaborative_regression(colour, f, weights=weights, radius=2, use_position=use_position, ridge=0.0)
    np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-9)
    assert np.abs(got - colour).mean() > 0.05   # it did filter


def test_regression_with_guide_weights_equals_regression_with_those_weights():
    rng = np.random.default_rng(12)
    h, w = 12, 13
    guide = rng.uniform(0, 1, size=(h, w, 3))
    variance = np.full((h, w, 1), 0.02)
    f = rng.uniform(0, 1, size=(h, w, 2))
    colour = rng.normal(size=(h, w, 3))
    weights = nlmeans_weights(guide, variance, radius=2, patch_radius=1, k=0.5)
    a = collaborative_regression(colour, f, weights=weights, radius=2)
    b, c = collaborative_regression(colour, f, guide=guide, guide_variance=variance, radius=2, patch_radius=1,
                                    k=[0.5, 1.0], block_bytes=1 << 16)   # small blocks: several of them
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    assert np.abs(c - b).max() > 1e-3   # the other bandwidth differs


def test_tiles_and_blocks_do_not_change_the_result(monkeypatch):
    # frames are processed in blocks of rows and tiles of pixels; their sizes must not matter
    rng = np.random.default_rng(18)
    h, w = 9, 23
    guide = rng.uniform(size=(h, w, 3))
    variance = np.full((h, w, 1), 0.05)
    f = rng.uniform(size=(h, w, 2))
    whole = collaborative_regression(guide, f, guide=guide, guide_variance=variance, radius=2, patch_radius=1,
                                     k=[0.5, 1.0])
    filtered = nlmeans_filter(guide, guide, variance, 2, 1, 1.0)
    monkeypatch.setattr(nfor_module, "_TILE_PIXELS", 5)   # tiles of 5 pixels of one row, the last one short
    tiled = collaborative_regression(guide, f, guide=guide, guide_variance=variance, radius=2, patch_radius=1,
                                     k=[0.5, 1.0], block_bytes=1)
    for a, b in zip(whole, tiled):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(nlmeans_filter(guide, guide, variance, 2, 1, 1.0, block_bytes=1), filtered,
                               rtol=1e-12, atol=1e-12)


def test_prefilter_filters_each_half_with_the_other_halfs_weights():
    rng = np.random.default_rng(13)
    h, w = 10, 10
    fa, fb = rng.uniform(size=(h, w, 2)), rng.uniform(size=(h, w, 2))
    va, vb = np.full((h, w, 2), 0.01), np.full((h, w, 2), 0.02)
    got_a, got_b = prefilter_features(fa, fb, va, vb, radius=2, patch_radius=1, k=0.5)
    for i in range(2):
        expected_a = nlmeans_filter(fa[..., i:i + 1], fb[..., i:i + 1], vb[..., i:i + 1], 2, 1, 0.5)
        expected_b = nlmeans_filter(fb[..., i:i + 1], fa[..., i:i + 1], va[..., i:i + 1], 2, 1, 0.5)
        np.testing.assert_allclose(got_a[..., i:i + 1], expected_a, rtol=1e-12)
        np.testing.assert_allclose(got_b[..., i:i + 1], expected_b, rtol=1e-12)


# --- section 5.3: the MSE estimate and the selection ------------------------------------------

def test_mse_estimate_is_unbiased_for_a_known_error():
    rng = np.random.default_rng(14)
    shape = (200, 200, 3)
    truth = rng.uniform(0, 1, size=shape)
    variance = 0.04
    a = truth + np.sqrt(variance) * rng.standard_normal(shape)
    b = truth + np.sqrt(variance) * rng.standard_normal(shape)
    v = np.full(shape[:2] + (1,), variance)
    exact = estimate_mse(a, b, v, v, truth, truth)
    assert abs(exact.mean()) < 0.002
    biased = estimate_mse(a, b, v, v, truth + 0.1, truth + 0.1)      # true MSE 0.01
    assert abs(biased.mean() - 0.01) < 0.002


def test_mse_estimate_of_halves_that_disagree_and_carry_their_own_noise():
    """Each filtered half keeps part of its own half's noise and is biased its own way, and the halves'
    variances differ: the estimate's mean is the average result's true MSE, which needs every term
    (the other half's colour and variance, and the residual (filtered_a - filtered_b)^2 / 4)."""
    rng = np.random.default_rng(16)
    shape = (300, 300, 3)
    truth = rng.uniform(0, 1, size=shape)
    variance_a, variance_b = 0.04, 0.09
    a = truth + np.sqrt(variance_a) * rng.standard_normal(shape)
    b = truth + np.sqrt(variance_b) * rng.standard_normal(shape)
    filtered_a = 0.5 * a + 0.5 * truth + 0.2    # E[(filtered_a - truth)^2] = 0.25 * 0.04 + 0.04
    filtered_b = 0.5 * b + 0.5 * truth - 0.1
    true_mse = (0.5 * (filtered_a + filtered_b) - truth) ** 2   # mean 0.05^2 + (0.04 + 0.09) / 16
    assert true_mse.mean() == pytest.approx(0.0025 + 0.13 / 16, rel=0.03)
    va, vb = np.full(shape[:2] + (1,), variance_a), np.full(shape[:2] + (1,), variance_b)
    estimate = estimate_mse(a, b, va, vb, filtered_a, filtered_b)
    assert estimate.mean() == pytest.approx(true_mse.mean(), abs=0.001)


def test_selection_picks_the_candidate_of_smaller_estimated_error():
    rng = np.random.default_rng(15)
    h, w = 14, 14
    guide = rng.uniform(size=(h, w, 3))
    variance = np.full((h, w, 1), 0.01)
    candidates_a = [np.full((h, w, 3), 1.0), np.full((h, w, 3), 2.0)]
    candidates_b = [np.full((h, w, 3), 3.0), np.full((h, w, 3), 4.0)]
    mse = [np.full((h, w, 3), 0.5), np.full((h, w, 3), 0.5)]
    mse[1][:, :7] = 0.1   # the second candidate is better on the left half
    result_a, result_b = select_bandwidths(candidates_a, candidates_b, mse, guide, variance, radius=1, patch_radius=1)
    # two pixels from the boundary (the smoothing's radius and the patch's), the choice is whole
    assert np.all(result_a[:, :5] == 2.0) and np.all(result_a[:, 9:] == 1.0)
    assert np.all(result_b[:, :5] == 4.0) and np.all(result_b[:, 9:] == 3.0)
    assert np.all((result_a >= 1.0) & (result_a <= 2.0))


def test_per_channel_selection_filters_each_channel_with_its_own_weights():
    """per_channel=True: channel i of the estimates and maps filtered by the guide's channel i alone,
    i.e. the same as a one-channel selection on channel i (and unlike one weight of all channels)."""
    rng = np.random.default_rng(21)
    h, w = 12, 13
    guide = rng.uniform(size=(h, w, 3))
    guide[:, 6:, 0] += 2.0   # an edge in the red channel only
    variance = rng.uniform(0.001, 0.02, size=(h, w, 1))
    candidates_a = [rng.normal(size=(h, w, 3)) for _ in range(2)]
    candidates_b = [rng.normal(size=(h, w, 3)) for _ in range(2)]
    mse = [rng.uniform(size=(h, w, 3)) for _ in range(2)]
    got = select_bandwidths(candidates_a, candidates_b, mse, guide, variance, radius=2, patch_radius=1, per_channel=True)
    for i in range(3):
        one = select_bandwidths([c[..., i:i + 1] for c in candidates_a], [c[..., i:i + 1] for c in candidates_b],
                                [m[..., i:i + 1] for m in mse], guide[..., i:i + 1], variance, radius=2, patch_radius=1)
        for result, expected in zip(got, one):
            np.testing.assert_allclose(result[..., i:i + 1], expected, rtol=1e-12, atol=1e-12)
    shared = select_bandwidths(candidates_a, candidates_b, mse, guide, variance, radius=2, patch_radius=1)
    assert np.abs(shared[0] - got[0]).max() > 0.01


def test_colour_variance_smoothing_is_a_box_over_the_variance_layers():
    h, w = 12, 12
    a, b = halves(h, w, smooth_frame(h, w), 0.2, seed=22)
    small = {"radius": 2, "feature_radius": 2, "mse_radius": 2}
    box = {name: dict(half, defaultVariance=uniform_filter(half["defaultVariance"], size=(5, 5, 1), mode="nearest"))
           for name, half in (("a", a), ("b", b))}
    np.testing.assert_array_equal(nfor(a, b, colour_variance_radius=2, **small),
                                  nfor(box["a"], box["b"], colour_variance_radius=0, **small))
    assert np.abs(nfor(a, b, colour_variance_radius=0, **small) - nfor(a, b, **small)).max() > 1e-4


# --- (d) less error than the noisy input ------------------------------------------------------

def test_reduces_the_error_of_a_noisy_frame():
    h, w = 36, 36
    reference = smooth_frame(h, w)
    a, b = halves(h, w, reference, 0.25, seed=16, feature_sigma=0.02)
    noisy = 0.5 * (a["default"] + b["default"])
    out = nfor(a, b)
    # about 0.03 of the noisy error at 32 to 40 pixels and three seeds
    assert relmse(out, reference) < 0.1 * relmse(noisy, reference), (relmse(out, reference), relmse(noisy, reference))


# --- the API ----------------------------------------------------------------------------------

def test_halves_from_layers_reads_the_A_and_B_layers():
    h, w = 6, 5
    a, b = halves(h, w, smooth_frame(h, w), 0.1, seed=17)
    layers = {f"{name}{suffix}": half[name] for suffix, half in (("A", a), ("B", b)) for name in half}
    layers["default"] = np.zeros((h, w, 3))        # the full-frame layers are there too, and not read
    layers["albedoVarianceA"] = np.ones((h, w, 1))
    got_a, got_b = halves_from_layers(layers)
    assert set(got_a) == set(a) | {"albedoVariance"} and set(got_b) == set(b)
    assert got_a["default"] is a["default"] and got_b["depth"] is b["depth"]
    small = {"radius": 2, "feature_radius": 2, "mse_radius": 2}
    np.testing.assert_array_equal(nfor(*halves_from_layers(layers), **small), nfor(a, b, **small))
    del layers["normalB"]
    with pytest.raises(KeyError, match="normalB"):
        halves_from_layers(layers)


def test_unknown_parameters_are_refused_and_the_module_lists_its_api():
    h, w = 4, 4
    a, b = halves(h, w, smooth_frame(h, w), 0.1)
    with pytest.raises(TypeError, match="radius_typo"):
        nfor(a, b, radius_typo=3)
    assert {"nfor", "halves_from_layers", "collaborative_regression", "nlmeans_weights"} <= set(nfor_module.__all__)
    assert baselines.__all__ == ["nfor"] and baselines.nfor is nfor_module
    out = nfor(a, b, radius=2, patch_radius=1, bandwidths=(0.5,), second_pass=False, feature_variance="layers")
    assert out.shape == (h, w, 3) and np.isfinite(out).all()
