"""The variance of a pixel mean where no spread exists: one render, or one sample per pixel.

A buffer file's `<layer>Variance` (format §1) is the variance of the pixel mean of its layer. K
renders with different seeds (converters.convert) or K passes (the renderer) give it from their
spread; one render of any sample count, and a render of 1 spp, give none. There it is estimated
from the image itself (`spatial_variance`), per pixel and channel:

    v = KAPPA * (x - median of the 8 neighbours' x)^2, at most max(x, 0)^2,

then the mean over the channels. The pixel value x is already a pixel mean, so where the image is
locally constant but for its noise, (x - the neighbours' median)^2 estimates the variance of that
mean at any sample count without knowing it; KAPPA = 1 / (1 + var(median of 8 standard normal
values)) = 1 / 1.1682 makes it unbiased for independent Gaussian noise. The bound is the largest
variance that samples of a non-negative radiance with mean x can have (the pass estimate obeys it
too): a black pixel has variance 0, and a dark pixel beside a bright edge cannot claim more. It
is applied to the colour layers (default, diffuse, specular); the albedo, normal and depth
variances are 0.

Why this one (README "Denoise your own render": the shipped KPCN on six 128x128 frames of five
families at 1, 2, 4 and 16 spp, against zero, against the spread of 4 passes of the same
samples, and against OIDN): the sample variance of the 3x3 neighbourhood made KPCN's relMSE 112
times the noisy input's on `cornell` at 16 spp (its ceiling light smeared over the ceiling), and
5x5, feature-guided and minimum-of-windows variants failed alike. KPCN's features divide the
specular variance by the squared log colour, so a variance where the colour is near 0 explodes;
the bound above stops it. Of the bounded estimates the deviation from the median was the best at
every sample count: 2.6 (no split) and 1.9 (split) times better than zero at 16 spp, 9 and 3.9
times at 1 spp, and equal to the 4 passes' spread of the same samples at 16 spp.

Header attribute `kpcn.variance` (format §1) names what a file's variances hold: "passes" (the
spread of passes or renders), "moments" (per-sample second moments) or "spatial" (this module).
The converged passthrough is off for "spatial" (kpcnlib.tiling.passthrough_applies): there a
variance of 0 says that a pixel equals its neighbours' median, not that its samples agreed.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KAPPA", "SPATIAL", "VARIANCE_ESTIMATES", "COLOUR_LAYERS", "spatial_variance", "single_render_variances"]

KAPPA = 1 / 1.1682          # 1 / (1 + var(median of 8 N(0, 1))), the variance of that median measured
SPATIAL = "spatial"
VARIANCE_ESTIMATES = ("passes", "moments", SPATIAL)   # the values of the header's kpcn.variance
COLOUR_LAYERS = ("default", "diffuse", "specular")
BAND = 256                  # rows at a time (memory: about 20 H x W x C float64 arrays of a band)

# Batcher's odd-even merge sort of 8 values: 19 compare-exchanges (0-1 principle checked in tests)
SORT8 = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (1, 2), (5, 6),
         (0, 4), (3, 7), (1, 5), (2, 6), (1, 4), (3, 6), (2, 4), (3, 5), (3, 4))
NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))


def _median8(values: list[np.ndarray]) -> np.ndarray:
    """Elementwise median of 8 arrays (the mean of the 4th and 5th smallest)."""
    values = list(values)
    for i, j in SORT8:
        values[i], values[j] = np.minimum(values[i], values[j]), np.maximum(values[i], values[j])
    return 0.5 * (values[3] + values[4])


def spatial_variance(image: np.ndarray) -> np.ndarray:
    """H x W x C (or H x W) -> H x W x 1 float32: the variance of each pixel mean estimated from
    the image alone (module docstring): per channel KAPPA (x - m)^2, m the median of the 8
    neighbours (the image reflected at its border, np.pad's 'reflect': no pixel is its own
    neighbour unless the image is one pixel wide), at most max(x, 0)^2, then the mean over the
    channels. Non-finite values count as 0. A constant image gives exactly 0."""
    image = np.asarray(image, np.float64)
    if image.ndim == 2:
        image = image[..., None]
    image = np.where(np.isfinite(image), image, 0.0)
    height, width, _ = image.shape
    mode = "reflect" if min(height, width) > 1 else "edge"
    padded = np.pad(image, ((1, 1), (1, 1), (0, 0)), mode=mode)
    out = np.empty((height, width, 1), np.float32)
    for y0 in range(0, height, BAND):
        y1 = min(y0 + BAND, height)
        centre = image[y0:y1]
        median = _median8([padded[y0 + 1 + dy:y1 + 1 + dy, 1 + dx:width + 1 + dx] for dy, dx in NEIGHBOURS])
        variance = np.minimum(KAPPA * np.square(centre - median), np.square(np.maximum(centre, 0.0)))
        out[y0:y1] = variance.mean(axis=-1, keepdims=True)
    return out


def single_render_variances(layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The six `<layer>Variance` of format §1 for one render's layers (default, diffuse, specular,
    albedo, normal, depth): spatial_variance of each colour layer, 0 for albedo, normal and depth.
    Returns the new entries only."""
    shape = np.shape(layers["default"])[:2] + (1,)
    return {f"{name}Variance": spatial_variance(layers[name]) if name in COLOUR_LAYERS else np.zeros(shape, np.float32)
            for name in ("default", "diffuse", "specular", "albedo", "normal", "depth")}
