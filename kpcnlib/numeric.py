"""float32's range, the clean-ups every numeric path shares, and the display image.

Buffer files may hold Inf, NaN or float32's largest value (a firefly); the features are computed in
float64 and handed to the networks in float32. These two functions are the one place where a
non-finite value becomes 0 and where a float64 result is brought back into float32 without
becoming Inf.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FLOAT32_MAX", "LDR_GAMMA", "finite", "to_float32", "concatenate_float32", "ldr"]

FLOAT32_MAX = float(np.finfo(np.float32).max)   # 3.4e38
LDR_GAMMA = 2.2


def finite(array, dtype=np.float64) -> np.ndarray:
    """A copy as `dtype` with non-finite values set to 0 (as read_buffers does for files)."""
    return np.nan_to_num(np.asarray(array, dtype=dtype), nan=0.0, posinf=0.0, neginf=0.0)


def to_float32(array) -> np.ndarray:
    """Cast to float32, clamping to its range so that an overflow never becomes Inf."""
    return np.clip(array, -FLOAT32_MAX, FLOAT32_MAX).astype(np.float32)


def concatenate_float32(parts) -> np.ndarray:
    """to_float32(np.concatenate(parts, axis=-1)), written part by part into the float32 result
    (no concatenated float64 copy: 25 strips of a 2-Mpx frame's features 2.04 -> 1.70 s on AMX)."""
    parts = [np.asarray(part) for part in parts]
    out = np.empty(parts[0].shape[:-1] + (sum(part.shape[-1] for part in parts),), np.float32)
    start = 0
    for part in parts:
        end = start + part.shape[-1]
        np.clip(part, -FLOAT32_MAX, FLOAT32_MAX, out=out[..., start:end], casting="unsafe")
        start = end
    return out


def ldr(image) -> np.ndarray:
    """The LDR display image of format §5: clip to [0, 1], then gamma 1/2.2 (float64). metrics.py's
    PSNR and SSIM are computed on it, and every PNG the project writes shows it."""
    return np.clip(np.asarray(image, dtype=np.float64), 0, 1) ** (1 / LDR_GAMMA)
