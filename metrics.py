"""Image error metrics of format §5, defined once for training, evaluation and reports.

All take linear HDR images H x W x 3 (x: the estimate, r: the reference) over all pixels and
channels, but the edge relMSE (relMSE over the pixels where the reference has its largest
gradients, issue 27); PSNR and SSIM are computed on the LDR image clip(x, 0, 1) ^ (1 / 2.2).
"""

from __future__ import annotations

import numpy as np

from kpcnlib.exposure import luminance
from kpcnlib.numeric import ldr  # the display image, beside the other numeric clean-ups

__all__ = ["RELMSE_EPSILON", "EDGE_FRACTION", "ldr", "relmse_denominator", "relative_squared_error", "relmse", "mse",
           "psnr", "ssim", "edge_strength", "edge_pixels", "edge_relmse", "all_metrics"]

RELMSE_EPSILON = 0.01
EDGE_FRACTION = 0.1   # the edge relMSE's share of the pixels (issue 27: "the 10% of pixels")


def relmse_denominator(r):
    """r^2 + 0.01: what relMSE divides a squared error (or a variance, its expectation) by."""
    return r * r + RELMSE_EPSILON


def relative_squared_error(x, r):
    """(x - r)^2 / (r^2 + 0.01) per value, on linear values: the summand of relMSE, the one
    definition. Operators only, so NumPy arrays and TensorFlow tensors alike (the training loss
    relL2, validation, the reports' error maps use it)."""
    difference = x - r
    return difference * difference / relmse_denominator(r)


def relmse(x: np.ndarray, r: np.ndarray) -> float:
    """mean((x - r)^2 / (r^2 + 0.01)) on linear values, in float64."""
    return float(np.mean(relative_squared_error(np.asarray(x, np.float64), np.asarray(r, np.float64))))


def mse(x: np.ndarray, r: np.ndarray) -> float:
    """mean((x - r)^2) on the LDR images."""
    return float(np.mean(np.square(ldr(x) - ldr(r))))


def psnr(x: np.ndarray, r: np.ndarray) -> float:
    """10 log10(1 / MSE) on the LDR images (inf for identical images)."""
    error = mse(x, r)
    return float("inf") if error == 0 else float(10 * np.log10(1 / error))


def ssim(x: np.ndarray, r: np.ndarray) -> float:
    """scikit-image SSIM of the LDR images (channel_axis=-1, data_range=1); needs sides >= 7."""
    # imported here: scikit-image loads SciPy's ndimage (0.65 s), which a frame denoised without
    # a reference never needs (issue 31: the command's cost beyond the network)
    from skimage.metrics import structural_similarity

    return float(structural_similarity(ldr(x), ldr(r), channel_axis=-1, data_range=1.0))


def edge_strength(r: np.ndarray) -> np.ndarray:
    """The reference's gradient magnitude, H x W x 3 -> H x W: sqrt(gx^2 + gy^2) of L, the luminance
    (Rec. 709, kpcnlib.exposure.luminance) of its LDR image ldr(r), by central differences,
    gx = (L[y, x+1] - L[y, x-1]) / 2 and gy = (L[y+1, x] - L[y-1, x]) / 2, one-sided at the border
    (numpy.gradient; 0 along a side of one pixel). On the LDR image, as a viewer sees edges: on
    linear values the rim of a seen emitter would outweigh every other edge of the frame."""
    luma = luminance(ldr(r))
    gy, gx = (np.gradient(luma, axis=axis) if luma.shape[axis] > 1 else np.zeros_like(luma) for axis in (0, 1))
    return np.hypot(gx, gy)


def edge_pixels(r: np.ndarray, fraction: float = EDGE_FRACTION) -> np.ndarray:
    """The H x W mask of the ceil(fraction * H * W) pixels of largest edge_strength(r); of equal
    strengths the first in row-major order (a stable sort, so the set is always the same)."""
    strength = edge_strength(r).ravel()
    count = int(np.ceil(fraction * strength.size))
    mask = np.zeros(strength.size, bool)
    mask[np.argsort(-strength, kind="stable")[:count]] = True
    return mask.reshape(np.shape(r)[:2])


def edge_relmse(x: np.ndarray, r: np.ndarray, fraction: float = EDGE_FRACTION) -> float:
    """relMSE over the edge pixels of the reference (edge_pixels: the 10% of pixels with the largest
    reference gradient, issue 27) and their channels: where a denoiser blurs edges or keeps noise
    beside them, which the whole image's mean hides."""
    mask = edge_pixels(r, fraction)
    return relmse(np.asarray(x)[mask], np.asarray(r)[mask])


def all_metrics(x: np.ndarray, r: np.ndarray) -> dict[str, float | None]:
    """relMSE, the edge relMSE, MSE, PSNR and SSIM (None where the image is too small for SSIM's
    7x7 window) of an H x W x 3 estimate x against the reference r."""
    small = min(np.shape(x)[:2]) < 7
    return {"relMSE": relmse(x, r), "edgeRelMSE": edge_relmse(x, r), "MSE": mse(x, r), "PSNR": psnr(x, r),
            "SSIM": None if small else ssim(x, r)}
