"""Exposure (format §1 kpcn.exposure): a power of two that brings a frame's 90th-percentile luminance
to about 0.8, and its inverse.

Light transport is linear in the emitters, so scaling the radiance layers by s (their variances by
s^2) is the render of the scene with every emitter s times brighter, and a power of two scales
floats exactly. The datasets choose it from the reference (renderer/dataset.py); evaluation from
the noisy colour (kpcnlib.tiling.denoise_image), so a frame reaches the networks at the brightness
they were trained at, and the output is scaled back.
"""

from __future__ import annotations

import numpy as np

from kpcnlib.bands import BandSource, layer_bands
from kpcnlib.numeric import FLOAT32_MAX, finite

__all__ = ["EXPOSURE_PERCENTILE", "EXPOSURE_TARGET", "EXPOSURE_LIMIT", "RADIANCE_LAYERS", "RADIANCE_VARIANCES",
           "HALF_RADIANCE_LAYERS", "HALF_RADIANCE_VARIANCES",
           "LUMINANCE_WEIGHTS", "luminance", "exposure_from_luminance", "exposure_for", "expose", "ExposedSource",
           "exposure_of"]

EXPOSURE_PERCENTILE = 90
EXPOSURE_TARGET = 0.8
EXPOSURE_LIMIT = 8   # |log2 s| at most
RADIANCE_LAYERS = ("default", "diffuse", "specular")
RADIANCE_VARIANCES = ("defaultVariance", "diffuseVariance", "specularVariance")
# the half buffers' radiance (format §1, optional), exposed with the rest where a frame has them
HALF_RADIANCE_LAYERS = ("defaultA", "defaultB")
HALF_RADIANCE_VARIANCES = ("defaultVarianceA", "defaultVarianceB")
LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)   # Rec. 709


def luminance(colour) -> np.ndarray:
    """Rec. 709 luminance of an [..., 3] colour, float64, non-finite values as 0."""
    return finite(colour) @ np.array(LUMINANCE_WEIGHTS)


def exposure_from_luminance(values) -> float:
    """The exposure factor for a frame of these luminances (any shape): a power of two, 1 for a
    black frame."""
    level = float(np.percentile(values, EXPOSURE_PERCENTILE)) if np.size(values) else 0.0
    if not level > 0 or not np.isfinite(level):
        return 1.0   # a black frame: nothing to choose from
    return float(2.0 ** np.clip(np.round(np.log2(EXPOSURE_TARGET / level)), -EXPOSURE_LIMIT, EXPOSURE_LIMIT))


def exposure_for(default) -> float:
    """The exposure factor of a frame from its colour `default` (H x W x 3)."""
    return exposure_from_luminance(luminance(default))


def expose(layers: dict, factor: float) -> dict:
    """The layers with every emitter `factor` times brighter (radiance x factor, its variances x
    factor^2; in float32 arrays non-finite values set to 0, as read_buffers does, and the results
    clamped to float32's range so nothing becomes Inf); albedo, normal and
    depth do not depend on the emitters. The inverse is expose(layers, 1 / factor), exact for a
    power of two (and values that did not reach the clamp)."""
    out = dict(layers)
    for names, scale in ((RADIANCE_LAYERS + HALF_RADIANCE_LAYERS, factor),
                         (RADIANCE_VARIANCES + HALF_RADIANCE_VARIANCES, factor ** 2)):
        for name in names:
            if name in out:
                scaled = out[name] * scale
                if isinstance(scaled, np.ndarray) and scaled.dtype == np.float32:
                    # non-finite values become 0 first, as read_buffers makes them (an Inf is not a
                    # brightness), then the range is clamped
                    scaled = np.clip(finite(out[name], np.float32) * np.float32(scale), -FLOAT32_MAX, FLOAT32_MAX)
                out[name] = scaled
    return out


class ExposedSource:
    """A band source with every emitter `factor` times brighter (expose)."""

    def __init__(self, source: BandSource, factor: float):
        self.source, self.factor, self.shape = source, factor, source.shape

    def rows(self, y0: int, y1: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        return expose(self.source.rows(y0, y1, layers), self.factor)




def exposure_of(source: BandSource) -> float:
    """The exposure rule (exposure_for) on a source's noisy colour, read band by band (one float32
    luminance per pixel in memory)."""
    values = [luminance(band).astype(np.float32) for band in layer_bands(source, "default")]
    return exposure_from_luminance(np.concatenate(values))
