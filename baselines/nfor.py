"""NFOR: Bitterli et al. 2016, "Nonlinearly Weighted First-order Regression for Denoising Monte
Carlo Renderings" (EGSR 2016), the regression denoiser the KPCN paper names as its strongest prior
art, written from that paper in NumPy and SciPy (no code of the rest of this project).

The filter needs the render split into two half buffers A and B (each the mean of half of the
samples, independent of the other), for the colour and for the features (albedo, normal, depth).
Every image below is H x W x C (float64 inside, float32 out). The steps, named after the paper's
sections (section 5, its filter; each step is a public function, to be run and checked alone):

1. Feature prefiltering (section 5.1), `prefilter_features`: each feature channel of each half is
   filtered with NL-means whose weights come from the *other* half (cross filtering), with the
   feature's variance estimated from the two halves' difference, var_half = (A - B)^2 / 2, box
   smoothed (or the renderer's variance layers, `feature_variance="layers"`).
2. First-order regression (section 5.2), `collaborative_regression`: at every pixel p, a weighted
   least-squares fit of the colour over a (2R+1) x (2R+1) window, on the design
   x(q) = [1, q - p, f(q) - f(p)] (the pixel offset and the prefiltered features relative to
   p's), the weights w(p, q) NL-means weights computed from the colour alone (`nlmeans_weights`,
   the distance of Rousselle et al. 2012 with its variance cancellation). Collaborative: p's fit
   predicts the colour of every pixel q of its window, and each pixel's output is the
   w(p, q)-weighted mean of the predictions of all the windows that hold it.
3. The two half buffers filtered against each other (section 5.2): half A's colour is regressed
   with weights from half B's colour and on half B's prefiltered features, and B's the other way
   round, so that a half's noise is never fit with weights or features made from that noise.
4. Bandwidth selection (section 5.3), `estimate_mse`, `select_bandwidths`: for every candidate NL-
   means bandwidth k (the paper: 0.5 and 1.0) the MSE of the averaged result is estimated from the
   half buffers, MSE = ((B - A^)^2 - Var B + (A - B^)^2 - Var A) / 2 - (A^ - B^)^2 / 4, smoothed
   with NL-means; the per-pixel, per-channel choice of the smallest is a binary selection map,
   smoothed with the same filter, which blends the candidates. The selected halves are averaged.
5. Second pass (section 5.4), in `nfor`: the averaged prefiltered features are NL-means filtered
   once more (variance from the two halves' difference), and the averaged result is regressed once
   more on them, collaboratively, its weights from itself with the variance (A^ - B^)^2 / 2
   (`second_variance_scale`: the re-implementation's, whose regression doubles the (A^ - B^)^2 / 4
   it is given, as it doubles a full buffer's variance to a half's in the first pass).

Where this departs from the paper, or fixes what it leaves open:
- a pixel pair's regression weight is the smallest of the colour channels' own NL-means weights
  (`channel_weights="min"`, as the first author's re-implementation does; "mean", one distance
  averaged over the channels as in Rousselle et al. 2012, smooths across an edge that shows in one
  channel only), and the MSE estimates and selection maps are filtered channel by channel, each
  with its own channel's weights; the bandwidth k divides the whole distance, d / k^2, with the
  guard eps added to the variances (so that both bandwidths come from one distance computation);
  a per-pixel distance is clamped at 1e4 (as good as infinite);
- the colour's variance layers are box smoothed, 5 x 5 (`colour_variance_radius`: ours). The
  re-implementation reads a per-sample variance of spp - 1 degrees of freedom; a half buffer of
  docs/format.md has the variance of its two passes (at 2 spp, of the halves' difference): one
  degree of freedom a channel, whose noise makes the weights noisy too: unsmoothed, NFOR was
  barely below the noisy input at 16 spp on a held-out random scene (relMSE 0.0175 against
  0.0200; smoothed 0.0074). Its cost: the box carries a bright pixel's variance onto dark
  neighbours, which then take its colour (the held-out random_1005 at 2 spp, 13.9 against the
  noisy 0.044; unsmoothed 0.023). Over the whole held-out set the box is still the best of box,
  none and a 5 x 5 median from 4 spp up (docs/experiments/findings.md, 2026-12-25);
- near the image border a patch distance is the mean over the patch pixels that lie inside (for
  both pixels of the pair), and a window holds only the pixels inside the image;
- the normal equations are solved in float64 with the columns scaled to a unit diagonal and a
  small ridge (`ridge`, relative to that diagonal) on every column but the intercept, so that
  constant or collinear features, or a window with one non-zero weight, still have one solution;
  on a colour that is exactly affine in the features the output is off by about `ridge`
  (relative); the paper does not say how it solves the least-squares problem;
- the feature variance is the half buffers' difference, box smoothed (`feature_variance_radius`);
- non-finite input values become 0 (as docs/format.md section 2 does) and magnitudes are clipped
  to float32's range, so that no input makes a NaN or an Inf.

Parameters (keywords of `nfor`, defaults in `DEFAULTS`). The structure and the section numbers are
the paper's; the values are those of its first author's public re-implementation (the denoiser of
the Tungsten renderer, read for them, none of its code used) unless said:
radius=9 (the regression window, 19 x 19), patch_radius=3 (7 x 7 patches for its weights),
bandwidths=(0.5, 1.0); prefilter: feature_radius=5, feature_patch_radius=3, feature_k=0.5;
MSE and selection-map filter: mse_radius=9, mse_patch_radius=1, mse_k=1.0; second pass:
second_pass=True, second_feature_radius=2, second_feature_patch_radius=3, second_feature_k=0.5,
second_k=1.0; features=("albedo", "normal", "depth"), use_position=True (the pixel offset is a
regressor), feature_variance="difference" and feature_variance_radius=1 (3 x 3 box smoothing of
the one-degree-of-freedom difference estimate: ours), colour_variance_radius=2 (ours, above),
channel_weights="min", second_variance_scale=0.5, eps=1e-7 (the NL-means distance's denominator
guard: the re-implementation's value, which adds it after the bandwidth's scaling), ridge=1e-7
(ours), block_bytes (64 MiB: the working memory of a block of rows is about two to three times it).

On the first four held-out random variants (1001-1004, 128 x 128, 16 frames at 2, 4, 16 and 64
spp) the geometric mean of relMSE went from 0.075 / 0.058 / 0.0139 / 0.039 with the earlier
defaults (channel weights "mean", eps 1e-10, variance (A^ - B^)^2 / 4, no colour variance
smoothing) to 0.045 / 0.042 / 0.0107 / 0.031; 11 of the 16 frames improved, random_1004 at 2 to
16 spp got 1.2-1.5x worse. The re-implementation's three settings alone changed little (0.074 /
0.052 / 0.0144 / 0.052): the smoothing of the variance made the difference. channel_weights="mean"
with the other defaults: 0.050 / 0.045 / 0.0116 / 0.030, in 27% less time; it also spreads less of
a firefly that one half alone holds (tests/test_nfor.py: 0.5 against 1.4 of a +20 spike).

Cost, 128 x 128 frames with the defaults, one process on the 2-core "AMD EPYC" (`lscpu`, AVX2),
nothing else running, NumPy 2.4.6, SciPy 1.17.1: 7.9 s of wall time a frame, 483 s/Mpx (the
earlier defaults: 5.8 s, 353 s/Mpx; the per-channel weights cost the difference). Before that, a
256 x 256 frame with the earlier defaults on the 2-core "Intel(R) Xeon(R) Processor @ 2.00GHz",
the machine shared with other jobs (load average about 5): 53 s of CPU time, 814 s/Mpx of CPU
(101 s wall, 1544 s/Mpx, under that load), 70% of it the five collaborative regressions (the
2 halves x 2 bandwidths, which share their windows, and the second pass), 16% the feature
prefiltering, 12% the filtering of the MSE estimates and the selection maps.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import uniform_filter

__all__ = [
    "DEFAULTS",
    "FEATURES",
    "nfor",
    "halves_from_layers",
    "window_offsets",
    "nlmeans_weights",
    "nlmeans_filter",
    "prefilter_features",
    "collaborative_regression",
    "estimate_mse",
    "select_bandwidths",
]

FEATURES = ("albedo", "normal", "depth")
FEATURE_CHANNELS = {"albedo": 3, "normal": 3, "depth": 1}

DEFAULTS = {
    "radius": 9,
    "patch_radius": 3,
    "bandwidths": (0.5, 1.0),
    "feature_radius": 5,
    "feature_patch_radius": 3,
    "feature_k": 0.5,
    "mse_radius": 9,
    "mse_patch_radius": 1,
    "mse_k": 1.0,
    "second_pass": True,
    "second_feature_radius": 2,
    "second_feature_patch_radius": 3,
    "second_feature_k": 0.5,
    "second_k": 1.0,
    "features": FEATURES,
    "use_position": True,
    "feature_variance": "difference",
    "feature_variance_radius": 1,
    "ridge": 1e-7,
    "eps": 1e-7,
    "channel_weights": "min",
    "colour_variance_radius": 2,
    "second_variance_scale": 0.5,
    "block_bytes": 64 << 20,
}

_FLOAT32_MAX = float(np.finfo(np.float32).max)
_DISTANCE_CLAMP = 1e4   # a per-pixel distance above it is as good as infinite (exp(-1e4 / 49) = 0)
_LAYERS = ("default", "defaultVariance") + FEATURES + tuple(f"{f}Variance" for f in FEATURES)


# --- input ------------------------------------------------------------------------------------

def _clean(x, channels: int | None = None, name: str = "array") -> np.ndarray:
    """float64 H x W x C, non-finite values 0, magnitudes within float32's range."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = x[:, :, None]
    if x.ndim != 3:
        raise ValueError(f"{name}: expected H x W x C, got shape {x.shape}")
    if channels is not None and x.shape[2] != channels:
        if channels == 1:   # a 3-channel variance: its mean (format section 1)
            x = x.mean(axis=2, keepdims=True)
        else:
            raise ValueError(f"{name}: expected {channels} channels, got {x.shape[2]}")
    x = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(x, -_FLOAT32_MAX, _FLOAT32_MAX)


def _variance(x, channels: int, name: str) -> np.ndarray:
    v = np.maximum(_clean(x, 1, name), 0.0)
    return np.broadcast_to(v, v.shape[:2] + (channels,))


def halves_from_layers(layers: dict) -> tuple[dict, dict]:
    """The two half buffers of a buffer file: layers named "<layer>A" / "<layer>B" ("defaultA",
    "defaultVarianceB", "albedoA", "normalB", "depthA", ...) -> (half_a, half_b), each a dict with
    the plain layer names ("default", "defaultVariance", "albedo", ...) that `nfor` takes. The
    variance layers of the features are optional; a missing required layer is a KeyError naming it.
    """
    halves = []
    for suffix in "AB":
        half = {}
        for name in _LAYERS:
            key = name + suffix
            if key in layers:
                half[name] = layers[key]
            elif name in ("default", "defaultVariance") + FEATURES:
                raise KeyError(f"half buffer layer {key!r} missing (the layers hold {sorted(layers)})")
        halves.append(half)
    return halves[0], halves[1]


# --- NL-means (Rousselle et al. 2012, the weights of the paper's sections 5.1 to 5.4) -----------

def window_offsets(radius: int) -> np.ndarray:
    """The (dy, dx) of a (2r+1) x (2r+1) window, row-major: offset index (dy+r)(2r+1) + (dx+r)."""
    r = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    return np.stack([dy.ravel(), dx.ravel()], axis=1)


def _as_image(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        x = x[:, :, None]
    if x.ndim != 3:
        raise ValueError(f"{name}: expected H x W x C, got shape {x.shape}")
    return x


def _box_smooth(x: np.ndarray, radius: int) -> np.ndarray:
    """Each channel of an H x W x C image averaged over (2 radius + 1)^2 boxes, edges repeated
    (the smoothing of the variance estimates); radius 0 returns it unchanged."""
    if radius <= 0:
        return x
    size = 2 * radius + 1
    return uniform_filter(x, size=(size, size, 1), mode="nearest")


def _box_sum(x: np.ndarray, size: int) -> np.ndarray:
    """Sums over size x size boxes of the last two axes, where the box lies inside:
    C x R x W -> C x (R - size + 1) x (W - size + 1)."""
    c, r, w = x.shape
    rows = np.zeros((c, r + 1, w))
    np.cumsum(x, axis=1, out=rows[:, 1:])
    rows = rows[:, size:] - rows[:, :-size]
    cols = np.zeros((c, r - size + 1, w + 1))
    np.cumsum(rows, axis=2, out=cols[:, :, 1:])
    return cols[:, :, size:] - cols[:, :, :-size]


def _box_sum_1d(x: np.ndarray, size: int) -> np.ndarray:
    c = np.concatenate([[0.0], np.cumsum(x)])
    return c[size:] - c[:-size]


class _Guide:
    """A guide image (H x W x C) and its variance (H x W x 1 or C), stored planar (channel first)
    and zero padded by `pad`, with the masks of the rows and columns inside the image."""

    def __init__(self, guide, variance, pad: int):
        guide = _as_image(guide, "guide")
        variance = np.maximum(_as_image(variance, "variance"), 0.0)
        self.height, self.width, self.channels = guide.shape
        if variance.shape[:2] != guide.shape[:2] or variance.shape[2] not in (1, self.channels):
            raise ValueError(f"variance of shape {variance.shape} for a guide of shape {guide.shape}")
        self.pad = pad
        spec = ((0, 0), (pad, pad), (pad, pad))
        self.guide = np.pad(np.moveaxis(guide, 2, 0), spec)
        self.variance = np.pad(np.moveaxis(variance, 2, 0), spec)
        self.rows_inside = np.pad(np.ones(self.height), pad)
        self.cols_inside = np.pad(np.ones(self.width), pad)

    def distance(self, y0: int, y1: int, dy: int, dx: int, patch_radius: int, eps: float,
                 per_channel: bool) -> tuple[np.ndarray, np.ndarray]:
        """The patch distance D(p, p + (dy, dx)) at bandwidth k = 1 for the pixels p of rows
        [y0, y1) ((C if per_channel else 1) x (y1 - y0) x W, planar), and the mask (y1 - y0) x W
        of p + (dy, dx) inside the image.

        Per pixel pair and channel i (Rousselle et al. 2012, with its variance cancellation):
            d_i(p, q) = ((u_i(p) - u_i(q))^2 - (Var_i p + min(Var_i p, Var_i q))) / (eps + Var_i p + Var_i q),
        d = min(mean_i d_i, 1e4) (each d_i alone if per_channel), and D(p, q) the mean of d over the
        (2F+1)^2 pairs (p + s, q + s) that lie inside the image. At bandwidth k the weight is
        w = exp(-max(0, D) / k^2), so that k only scales the distance."""
        f, pad, width = patch_radius, self.pad, self.width
        rows = y1 - y0
        r0, r1, c0, c1 = pad + y0 - f, pad + y1 + f, pad - f, pad + width + f
        a, b = self.guide[:, r0:r1, c0:c1], self.guide[:, r0 + dy:r1 + dy, c0 + dx:c1 + dx]
        va, vb = self.variance[:, r0:r1, c0:c1], self.variance[:, r0 + dy:r1 + dy, c0 + dx:c1 + dx]
        d = a - b
        np.multiply(d, d, out=d)
        if not per_channel and va.shape[0] == 1 and d.shape[0] > 1:
            d = np.add.reduce(d, axis=0, keepdims=True)   # one variance for all channels: the mean commutes
            d *= 1.0 / self.channels
        d -= va
        d -= np.minimum(va, vb)
        d /= eps + va + vb
        if not per_channel and d.shape[0] > 1:
            d = np.add.reduce(d, axis=0, keepdims=True)
            d *= 1.0 / self.channels
        np.minimum(d, _DISTANCE_CLAMP, out=d)
        row_valid = self.rows_inside[r0:r1] * self.rows_inside[r0 + dy:r1 + dy]
        col_valid = self.cols_inside[c0:c1] * self.cols_inside[c0 + dx:c1 + dx]
        whole = row_valid.all() and col_valid.all()
        if not whole:
            d *= row_valid[None, :, None]
            d *= col_valid[None, None, :]
        if f > 0:
            size = 2 * f + 1
            d = _box_sum(d, size)
            if whole:
                d *= 1.0 / (size * size)
            else:
                count_rows = _box_sum_1d(row_valid, size)
                count_cols = _box_sum_1d(col_valid, size)
                d /= np.maximum(np.outer(count_rows, count_cols), 1.0)[None]
        inside = (self.rows_inside[pad + y0 + dy:pad + y1 + dy, None]
                  * self.cols_inside[None, pad + dx:pad + width + dx])
        return d, inside

    def weights(self, y0: int, y1: int, offsets, patch_radius: int, ks, eps: float,
                channel_weights: str = "mean") -> list[np.ndarray]:
        """For each bandwidth of `ks`, the weights of rows [y0, y1) for every offset:
        (offsets) x (y1 - y0) x W each, one weight for all channels: from the distance averaged
        over the channels ("mean"), or the smallest of the channels' own weights ("min":
        exp(-max_i D_i / k^2), each D_i that channel's patch distance)."""
        per_channel = _channel_weights(channel_weights) and self.channels > 1
        out = [np.empty((len(offsets), y1 - y0, self.width)) for _ in ks]
        for i, (dy, dx) in enumerate(offsets):
            d, inside = self.distance(y0, y1, dy, dx, patch_radius, eps, per_channel=per_channel)
            d = np.maximum(d.max(axis=0) if per_channel else d[0], 0.0)
            for block, k in zip(out, ks):
                np.multiply(d, -1.0 / (k * k), out=block[i])
                np.exp(block[i], out=block[i])
                block[i] *= inside
        return out


def _channel_weights(value: str) -> bool:
    """True for "min" (a weight per channel, the smallest kept), False for "mean"."""
    if value not in ("mean", "min"):
        raise ValueError(f"channel_weights must be 'mean' or 'min' (got {value!r})")
    return value == "min"


def nlmeans_weights(guide, variance, radius: int, patch_radius: int = 3, k: float = 1.0,
                    eps: float = DEFAULTS["eps"], rows: tuple[int, int] | None = None,
                    channel_weights: str = "mean") -> np.ndarray:
    """NL-means weights w(p, p + o) of the guide (H x W x C, its variance H x W x 1 or C) for every
    offset o of the (2r+1) x (2r+1) window (`window_offsets` order), the distances averaged over
    the channels (`_Guide.distance` gives the formula), or with channel_weights="min" the smallest
    of the channels' own weights: H x W x (2r+1)^2, float64, 0 where p + o is outside the image,
    1 at o = 0. `rows=(y0, y1)` computes rows y0..y1-1 only."""
    g = _Guide(guide, variance, radius + patch_radius)
    y0, y1 = rows if rows is not None else (0, g.height)
    block, = g.weights(y0, y1, window_offsets(radius), patch_radius, [k], eps, channel_weights)
    return np.ascontiguousarray(np.moveaxis(block, 0, 2))


def _row_blocks(height: int, rows: int):
    rows = max(1, int(rows))
    for y0 in range(0, height, rows):
        yield y0, min(height, y0 + rows)


def nlmeans_filter(image, guide, variance, radius: int, patch_radius: int, k: float, per_channel: bool = False,
                   eps: float = DEFAULTS["eps"], block_bytes: int = DEFAULTS["block_bytes"]) -> np.ndarray:
    """NL-means: out(p) = sum_o w(p, p+o) image(p+o) / sum_o w(p, p+o), the weights from the guide
    and its variance (`nlmeans_weights`; per_channel: channel i of the image weighted by channel i
    of the guide alone). image H x W x C (C = the guide's channels when per_channel)."""
    image = _as_image(image, "image")
    height, width, channels = image.shape
    g = _Guide(guide, variance, radius + patch_radius)
    if g.channels != channels and per_channel:
        raise ValueError("per-channel NL-means needs as many guide channels as image channels")
    if (g.height, g.width) != (height, width):
        raise ValueError(f"image {image.shape} and guide {(g.height, g.width)} differ in size")
    pad = radius
    padded = np.pad(np.moveaxis(image, 2, 0), ((0, 0), (pad, pad), (pad, pad)))
    out = np.empty((channels, height, width))
    per_row = 12 * (width + 2 * patch_radius) * max(channels, g.channels) * 8
    scale = -1.0 / (k * k)
    for y0, y1 in _row_blocks(height, block_bytes // per_row - 2 * patch_radius):
        num = np.zeros((channels, y1 - y0, width))
        den = np.zeros((channels if per_channel else 1, y1 - y0, width))
        for dy, dx in window_offsets(radius):
            d, inside = g.distance(y0, y1, dy, dx, patch_radius, eps, per_channel)
            w = np.maximum(d, 0.0, out=d)
            w *= scale
            np.exp(w, out=w)
            w *= inside
            num += w * padded[:, pad + y0 + dy:pad + y1 + dy, pad + dx:pad + width + dx]
            den += w
        out[:, y0:y1] = num / den   # den >= 1: the pixel's own weight
    return np.ascontiguousarray(np.moveaxis(out, 0, 2))


# --- section 5.1: feature prefiltering --------------------------------------------------------

def prefilter_features(features_a, features_b, variance_a=None, variance_b=None, radius: int = 5,
                       patch_radius: int = 3, k: float = 0.5, variance_radius: int = 1,
                       eps: float = DEFAULTS["eps"], block_bytes: int = DEFAULTS["block_bytes"]) -> tuple[np.ndarray, np.ndarray]:
    """Section 5.1: the features of each half (H x W x m) NL-means filtered channel by channel with
    weights from the other half's same channel (cross filtering). The variance of a half's feature
    is `variance_a` / `variance_b` (H x W x m) where given, else the half-buffer estimate
    (A - B)^2 / 2 smoothed by a (2 variance_radius + 1)^2 box. -> (filtered A, filtered B)."""
    fa, fb = _as_image(features_a, "features_a"), _as_image(features_b, "features_b")
    if fa.shape[2] == 0:
        return fa.copy(), fb.copy()
    if variance_a is None or variance_b is None:
        variance_a = variance_b = _box_smooth(0.5 * (fa - fb) ** 2, variance_radius)
    variance_a = np.broadcast_to(_as_image(variance_a, "variance_a"), fa.shape)
    variance_b = np.broadcast_to(_as_image(variance_b, "variance_b"), fb.shape)
    stacked = nlmeans_filter(np.concatenate([fa, fb], axis=2), np.concatenate([fb, fa], axis=2),
                             np.concatenate([variance_b, variance_a], axis=2), radius, patch_radius, k,
                             per_channel=True, eps=eps, block_bytes=block_bytes)
    m = fa.shape[2]
    return stacked[:, :, :m], stacked[:, :, m:]


# --- section 5.2: collaborative first-order regression -----------------------------------------

def _solve(a: np.ndarray, b: np.ndarray, ridge: float) -> np.ndarray:
    """The normal equations a beta = b (P x d x d, P x d x C), float64: columns scaled to a unit
    diagonal, `ridge` (+ 1e-12) added to every diagonal entry but the intercept's (column 0)."""
    d = a.shape[-1]
    diagonal = np.einsum("pii->pi", a)
    floor = np.maximum(diagonal[:, :1], 1e-300) * 1e-30
    scale = np.sqrt(np.maximum(diagonal, np.maximum(floor, 1e-300)))
    scaled = a / (scale[:, :, None] * scale[:, None, :])
    rhs = b / scale[:, :, None]
    index = np.arange(1, d)
    scaled[:, index, index] += ridge + 1e-12
    try:
        beta = np.linalg.solve(scaled, rhs)
    except np.linalg.LinAlgError:
        beta = np.matmul(np.linalg.pinv(scaled), rhs)
    beta /= scale[:, :, None]
    bad = ~np.isfinite(beta).all(axis=(1, 2))
    if bad.any():   # never seen; the weighted mean is the safe answer
        beta[bad] = 0.0
        beta[bad, 0] = b[bad, 0] / np.maximum(a[bad, 0, 0], 1e-300)[:, None]
    return beta


_TILE_PIXELS = 256   # pixels fit at once: the window arrays of a tile stay in the caches


def collaborative_regression(colour, features, weights=None, *, guide=None, guide_variance=None,
                             radius: int = 9, patch_radius: int = 3, k=1.0, use_position: bool = True,
                             ridge: float = 1e-7, eps: float = DEFAULTS["eps"], channel_weights: str = "mean",
                             block_bytes: int = DEFAULTS["block_bytes"]):
    """Section 5.2: collaborative first-order regression of `colour` (H x W x C) on `features`
    (H x W x m) over (2r+1) x (2r+1) windows -> H x W x C (float64).

    At every pixel p, beta_p minimises sum_q w(p, q) |colour(q) - x_p(q) beta_p|^2 over the window
    (the normal equations `_solve`), x_p(q) = [1, q_x - p_x, q_y - p_y (if use_position),
    f(q) - f(p)]; p's fit predicts every q of its window, and
    out(q) = sum_p w(p, q) x_p(q) beta_p / sum_p w(p, q). The weights are `weights`
    (H x W x (2r+1)^2 in `window_offsets` order: w(p, p + o)) or the NL-means weights of `guide` /
    `guide_variance` with `patch_radius`, bandwidth k and `channel_weights` (`nlmeans_weights`); a window holds the
    pixels inside the image only (given weights are taken as 0 outside). k may be a sequence
    of bandwidths: one regression each, sharing the work, -> a list."""
    colour = _as_image(colour, "colour")
    features = _as_image(features, "features")
    height, width, channels = colour.shape
    if features.shape[:2] != (height, width):
        raise ValueError(f"features {features.shape} and colour {colour.shape} differ in size")
    m = features.shape[2]
    offsets = window_offsets(radius)
    n, side = len(offsets), 2 * radius + 1
    d = 1 + (2 if use_position else 0) + m
    several = np.ndim(k) > 0
    ks = [float(v) for v in np.atleast_1d(k)]
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (height, width, n):
            raise ValueError(f"weights: expected {(height, width, n)}, got {weights.shape}")
        ks, g = ks[:1], None
    else:
        g = _Guide(guide, guide_variance, radius + patch_radius)
        if (g.height, g.width) != (height, width):
            raise ValueError(f"guide {(g.height, g.width)} and colour {colour.shape} differ in size")
    pad = ((0, 0), (radius, radius), (radius, radius))
    colour_padded = np.pad(np.moveaxis(colour, 2, 0), pad)       # planar: C x (H + 2r) x (W + 2r)
    features_padded = np.pad(np.moveaxis(features, 2, 0), pad)
    centre = np.moveaxis(features, 2, 0)
    sums = [np.zeros((channels + 1, height + 2 * radius, width + 2 * radius)) for _ in ks]  # sum w y^, sum w

    tile_cols = min(width, _TILE_PIXELS)
    tile_rows = max(1, min(height, _TILE_PIXELS // tile_cols))
    weight_rows = max(tile_rows, min(height, block_bytes // (width * n * 8 * len(ks))))
    weight_rows -= weight_rows % tile_rows
    spread_rows = max(tile_rows, min(weight_rows, block_bytes // (width * n * 8 * len(ks) * (channels + 1))))
    spread_rows -= spread_rows % tile_rows
    raw = np.empty((tile_rows * tile_cols, d + channels, n))    # per pixel: its window's [x | y], planar
    scaled = np.empty_like(raw) if len(ks) > 1 else raw
    fitted = np.empty((tile_rows * tile_cols, channels + 1, n))
    for W0, W1 in _row_blocks(height, weight_rows):
        if g is None:   # the given weights, 0 where p + o is outside the image
            ys, xs_ = np.arange(W0, W1)[None, :] + offsets[:, :1], np.arange(width)[None, :] + offsets[:, 1:]
            inside = (((ys >= 0) & (ys < height))[:, :, None] & ((xs_ >= 0) & (xs_ < width))[:, None, :])
            blocks = [np.moveaxis(weights[W0:W1], 2, 0) * inside]
        else:
            blocks = g.weights(W0, W1, offsets, patch_radius, ks, eps, channel_weights)
        for Y0 in range(W0, W1, spread_rows):
            Y1 = min(W1, Y0 + spread_rows)
            # per bandwidth, offset o and pixel p: w(p, p+o) x_p(p+o) beta_p, and w(p, p+o)
            spread = [np.empty((n, channels + 1, Y1 - Y0, width)) for _ in ks]
            for y0 in range(Y0, Y1, tile_rows):
                y1 = min(Y1, y0 + tile_rows)
                for x0 in range(0, width, tile_cols):
                    x1 = min(width, x0 + tile_cols)
                    rows, cols = y1 - y0, x1 - x0
                    p = rows * cols
                    x = raw[:p]
                    x5 = x.reshape(rows, cols, d + channels, side, side)
                    x[:, 0] = 1.0
                    if use_position:
                        x[:, 1], x[:, 2] = offsets[:, 1], offsets[:, 0]
                    if m:
                        window = sliding_window_view(features_padded[:, y0:y1 + 2 * radius, x0:x1 + 2 * radius],
                                                     (side, side), axis=(1, 2))      # m x rows x cols x side x side
                        np.subtract(window.transpose(1, 2, 0, 3, 4),
                                    centre[:, y0:y1, x0:x1].transpose(1, 2, 0)[:, :, :, None, None],
                                    out=x5[:, :, d - m:d])
                    x5[:, :, d:] = sliding_window_view(colour_padded[:, y0:y1 + 2 * radius, x0:x1 + 2 * radius],
                                                       (side, side), axis=(1, 2)).transpose(1, 2, 0, 3, 4)
                    for block, out in zip(blocks, spread):
                        w = np.ascontiguousarray(block[:, y0 - W0:y1 - W0, x0:x1].reshape(n, p).T)
                        root = np.sqrt(w)
                        xs = scaled[:p]
                        np.multiply(x, root[:, None, :], out=xs)                # sqrt(w) [x | y]
                        gram = np.matmul(xs, xs[:, :d].transpose(0, 2, 1))      # [X'WX ; Y'WX]
                        beta = _solve(gram[:, :d], gram[:, d:].transpose(0, 2, 1), ridge)
                        prediction = fitted[:p]
                        np.matmul(beta.transpose(0, 2, 1), xs[:, :d], out=prediction[:, :channels])
                        prediction[:, :channels] *= root[:, None, :]             # w x beta
                        prediction[:, channels] = w
                        out[:, :, y0 - Y0:y1 - Y0, x0:x1] = \
                            prediction.transpose(2, 1, 0).reshape(n, channels + 1, rows, cols)
            for out, total in zip(spread, sums):   # each prediction to the pixel it predicts
                for o, (dy, dx) in enumerate(offsets):
                    total[:, Y0 + radius + dy:Y1 + radius + dy, radius + dx:radius + dx + width] += out[o]
    results = []
    for total in sums:
        total = total[:, radius:radius + height, radius:radius + width]
        num, den = np.moveaxis(total[:channels], 0, 2), total[channels][:, :, None]
        results.append(np.where(den > 0, num / np.where(den > 0, den, 1.0), colour))
    return results if several else results[0]


# --- section 5.3: MSE estimation and bandwidth selection ---------------------------------------

def estimate_mse(colour_a, colour_b, variance_a, variance_b, filtered_a, filtered_b) -> np.ndarray:
    """Section 5.3: the MSE of the averaged result (filtered_a + filtered_b) / 2, H x W x C, from the
    half buffers: each filtered half against the other half's colour, less that half's variance,
    averaged, less the residual variance of the average, (filtered_a - filtered_b)^2 / 4. filtered_a
    is half A's colour filtered with weights and features of half B (and so the other way round)."""
    mse_a = (colour_b - filtered_a) ** 2 - variance_b
    mse_b = (colour_a - filtered_b) ** 2 - variance_a
    return 0.5 * (mse_a + mse_b) - 0.25 * (filtered_a - filtered_b) ** 2


def select_bandwidths(candidates_a, candidates_b, mses, guide, guide_variance, radius: int = 9,
                      patch_radius: int = 1, k: float = 1.0, eps: float = DEFAULTS["eps"], per_channel: bool = False,
                      block_bytes: int = DEFAULTS["block_bytes"]) -> tuple[np.ndarray, np.ndarray]:
    """Section 5.3: per pixel and channel, the candidate (one per bandwidth: lists of H x W x C)
    whose MSE estimate, NL-means filtered with weights of the guide (the full colour), is the
    smallest; the binary selection maps are filtered the same way, and blend the candidates of each
    half. per_channel: channel i of the estimates and maps filtered with weights of the guide's
    channel i alone (the guide has C channels), else with one weight of all channels.
    -> (result A, result B)."""
    n = len(mses)
    channels = np.asarray(mses[0]).shape[2]
    stacked = np.concatenate([np.asarray(e, dtype=np.float64) for e in mses], axis=2)
    if per_channel:   # the guide once per candidate, so that each stacked channel has its own
        guide = np.concatenate([_as_image(guide, "guide")] * n, axis=2)
        guide_variance = _as_image(guide_variance, "guide_variance")
        if guide_variance.shape[2] > 1:
            guide_variance = np.concatenate([guide_variance] * n, axis=2)
    smooth = {"per_channel": per_channel, "eps": eps, "block_bytes": block_bytes}
    smoothed = nlmeans_filter(stacked, guide, guide_variance, radius, patch_radius, k, **smooth)
    best = np.argmin(smoothed.reshape(smoothed.shape[:2] + (n, channels)), axis=2)
    selection = (best[:, :, None, :] == np.arange(n)[None, None, :, None]).astype(np.float64)
    selection = nlmeans_filter(selection.reshape(stacked.shape), guide, guide_variance, radius, patch_radius, k,
                               **smooth).reshape(selection.shape)
    result_a = sum(selection[:, :, i] * candidates_a[i] for i in range(n))
    result_b = sum(selection[:, :, i] * candidates_b[i] for i in range(n))
    return result_a, result_b


# --- the whole filter --------------------------------------------------------------------------

def _read_half(half: dict, names, which: str):
    try:
        colour = _clean(half["default"], 3, f"{which}.default")
    except KeyError:
        raise KeyError(f"half {which}: layer 'default' missing") from None
    if "defaultVariance" in half:
        variance = np.maximum(_clean(half["defaultVariance"], 1, f"{which}.defaultVariance"), 0.0)
    else:
        variance = None
    features, variances = [], []
    for name in names:
        if name not in half:
            raise KeyError(f"half {which}: feature layer {name!r} missing")
        channels = FEATURE_CHANNELS.get(name, np.asarray(half[name]).shape[-1] if np.ndim(half[name]) == 3 else 1)
        features.append(_clean(half[name], channels, f"{which}.{name}"))
        key = f"{name}Variance"
        variances.append(_variance(half[key], channels, f"{which}.{key}") if key in half else None)
    for f in features:
        if f.shape[:2] != colour.shape[:2]:
            raise ValueError(f"half {which}: layers of different sizes")
    return colour, variance, features, variances


def nfor(half_a: dict, half_b: dict, **parameters) -> np.ndarray:
    """NFOR (Bitterli et al. 2016) of a render given as two half buffers -> H x W x 3 float32.

    Each half is a dict of arrays with the buffer-file layer names (docs/format.md section 1):
    "default" (H x W x 3, the mean colour of that half's samples), "defaultVariance" (H x W x 1,
    the variance of that half's pixel mean), "albedo", "normal" (H x W x 3), "depth" (H x W x 1),
    optionally "albedoVariance", "normalVariance", "depthVariance" (H x W x 1, used with
    feature_variance="layers"). `halves_from_layers` makes the two from a buffer file's layers.
    Keywords: `DEFAULTS` (the module docstring says what each is)."""
    unknown = set(parameters) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"nfor: unknown parameters {sorted(unknown)} (known: {sorted(DEFAULTS)})")
    p = {**DEFAULTS, **parameters}
    if p["feature_variance"] not in ("difference", "layers"):
        raise ValueError("feature_variance must be 'difference' or 'layers'")
    names = tuple(p["features"])
    colour_a, var_a, feats_a, fvars_a = _read_half(half_a, names, "A")
    colour_b, var_b, feats_b, fvars_b = _read_half(half_b, names, "B")
    if colour_a.shape != colour_b.shape:
        raise ValueError(f"the half buffers differ in size: {colour_a.shape} and {colour_b.shape}")
    height, width, _ = colour_a.shape
    if var_a is not None and var_b is not None:
        var_a, var_b = (_box_smooth(v, p["colour_variance_radius"]) for v in (var_a, var_b))
    per_channel = _channel_weights(p["channel_weights"])   # also the MSE and selection filters'
    if var_a is None or var_b is None:   # no variance layer: the half-buffer estimate, smoothed
        estimate = _box_smooth(0.5 * ((colour_a - colour_b) ** 2).mean(axis=2, keepdims=True), 1)
        var_a = var_a if var_a is not None else estimate
        var_b = var_b if var_b is not None else estimate
    empty = np.zeros((height, width, 0))
    fa = np.concatenate(feats_a, axis=2) if feats_a else empty
    fb = np.concatenate(feats_b, axis=2) if feats_b else empty
    common = {"eps": p["eps"], "block_bytes": p["block_bytes"]}

    # 1. feature prefiltering (section 5.1)
    if p["feature_variance"] == "layers" and all(v is not None for v in fvars_a + fvars_b) and names:
        fvar_a, fvar_b = np.concatenate(fvars_a, axis=2), np.concatenate(fvars_b, axis=2)
    else:
        fvar_a = fvar_b = None
    fa, fb = prefilter_features(fa, fb, fvar_a, fvar_b, p["feature_radius"], p["feature_patch_radius"],
                                p["feature_k"], p["feature_variance_radius"], **common)

    # 2.-3. collaborative regression of each half against the other, per bandwidth (section 5.2)
    regression = {"radius": p["radius"], "patch_radius": p["patch_radius"], "use_position": p["use_position"],
                  "ridge": p["ridge"], "channel_weights": p["channel_weights"], **common}
    bandwidths = [float(k) for k in np.atleast_1d(p["bandwidths"])]
    if not bandwidths:
        raise ValueError("bandwidths: at least one")
    candidates_a = collaborative_regression(colour_a, fb, guide=colour_b, guide_variance=var_b, k=bandwidths,
                                            **regression)
    candidates_b = collaborative_regression(colour_b, fa, guide=colour_a, guide_variance=var_a, k=bandwidths,
                                            **regression)
    mses = [estimate_mse(colour_a, colour_b, var_a, var_b, a, b) for a, b in zip(candidates_a, candidates_b)]

    # 4. bandwidth selection (section 5.3)
    colour = 0.5 * (colour_a + colour_b)
    colour_variance = 0.25 * (var_a + var_b)
    if len(mses) == 1:
        result_a, result_b = candidates_a[0], candidates_b[0]
    else:
        result_a, result_b = select_bandwidths(candidates_a, candidates_b, mses, colour, colour_variance,
                                               p["mse_radius"], p["mse_patch_radius"], p["mse_k"],
                                               per_channel=per_channel, **common)
    result = 0.5 * (result_a + result_b)

    # 5. second pass (section 5.4)
    if p["second_pass"]:
        features = 0.5 * (fa + fb)
        if features.shape[2]:
            features = nlmeans_filter(features, features, 0.25 * (fa - fb) ** 2, p["second_feature_radius"],
                                      p["second_feature_patch_radius"], p["second_feature_k"], per_channel=True,
                                      **common)
        variance = p["second_variance_scale"] * (result_a - result_b) ** 2
        result = collaborative_regression(result, features, guide=result, guide_variance=variance, k=p["second_k"],
                                          **regression)
    result = np.nan_to_num(result, nan=0.0, posinf=_FLOAT32_MAX, neginf=-_FLOAT32_MAX)
    return np.clip(result, -_FLOAT32_MAX, _FLOAT32_MAX).astype(np.float32)
