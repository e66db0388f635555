"""Buffer files and the network input (the release's `utilities.py`).

A buffer file is one multichannel OpenEXR per render (../shared/SPEC.md section 1). This module
reads and writes it, validates it, and turns it into the 27-channel input of eq. 6 for each
component (SPEC section 2). `MakeNetworkInputs` is the single preprocessing function: training
patches and whole-image evaluation both go through it, so the two cannot drift apart.

Arrays are H x W x C (NHWC without the batch axis), float32 unless stated.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import warnings

import numpy as np
import OpenEXR

# SPEC section 2.
EPSILON = 0.00316            # albedo offset of the diffuse demodulation (eq. "red 4")
SPECULAR_VARIANCE_EPS = 1e-5  # offset of the 'paper' specular variance (eq. 5)
SPECULAR_VARIANCE_MODES = ("paper", "delta")

COLOUR_LAYERS = ("default", "diffuse", "specular", "albedo", "normal")
FEATURE_LAYERS = COLOUR_LAYERS + ("depth",)
ALL_LAYERS = FEATURE_LAYERS + tuple(name + "Variance" for name in FEATURE_LAYERS)
# What the network input and the targets need; `defaultVariance` is written but not used.
REQUIRED_NOISY_LAYERS = tuple(name for name in ALL_LAYERS if name != "defaultVariance")
REQUIRED_REFERENCE_LAYERS = ("default", "diffuse", "specular", "albedo")

# Channel layout of diffInput / specInput (SPEC section 2 table): name -> (first, last + 1).
INPUT_CHANNEL_LAYOUT = {
    "colour": (0, 3),
    "gradNormal": (3, 9),
    "normalVariance": (9, 10),
    "gradDepth": (10, 12),
    "depthVariance": (12, 13),
    "gradAlbedo": (13, 19),
    "albedoVariance": (19, 20),
    "gradColour": (20, 26),
    "colourVariance": (26, 27),
}
INPUT_CHANNELS = 27

_FLOAT32_MAX = float(np.finfo(np.float32).max)


class BufferFileError(ValueError):
    """A buffer file that cannot be used; the message names the file and what is wrong."""


class NonFiniteInputWarning(UserWarning):
    """Non-finite values in a buffer file were replaced by 0."""


# ================================================================================================
# Buffer files (SPEC section 1)
# ================================================================================================

@dataclasses.dataclass
class BufferFile:
    """The layers of one buffer file.

    layers: name -> float32 array, H x W x 3 for colour layers, H x W x 1 for `depth` and for
        every `<layer>Variance`.
    attributes: the header attributes whose names start with `kpcn.`.
    nonfinite: layer name -> number of non-finite values that were set to 0 on read.
    """

    path: str
    layers: dict[str, np.ndarray]
    attributes: dict[str, object]
    nonfinite: dict[str, int]

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.layers.values())).shape[:2]


# Channel names accepted for each kind of layer, in order of preference (SPEC section 1).
_COLOUR_CHANNELS = (("R", "G", "B"),)
_NORMAL_CHANNELS = (("R", "G", "B"), ("X", "Y", "Z"))
_DEPTH_CHANNELS = (("Y",), ("Z",), ("R",))
_VARIANCE_CHANNELS = (("Y",), ("R", "G", "B"), ("X", "Y", "Z"))


def _channel_candidates(layer: str) -> list[tuple[str, ...]]:
    """Full channel names that may hold `layer`, most preferred first."""
    if layer.endswith("Variance"):
        groups = _VARIANCE_CHANNELS
    elif layer == "depth":
        groups = _DEPTH_CHANNELS
    elif layer == "normal":
        groups = _NORMAL_CHANNELS
    else:
        groups = _COLOUR_CHANNELS
    # Complete triples first: an X/Y/Z variance also contains a `.Y` that must not be read alone.
    groups = sorted(groups, key=len, reverse=True)
    candidates = [tuple(f"{layer}.{c}" for c in group) for group in groups]
    if layer == "default":
        candidates.append(("R", "G", "B"))  # plain RGB when there is no `default` layer
    return candidates


def ReadBuffers(path: str, required: tuple[str, ...] = REQUIRED_NOISY_LAYERS) -> BufferFile:
    """Read a buffer file; every layer in `required` must be there, others are read when present.

    Half-float channels are converted to float32, 3-channel variances are averaged to one channel,
    and non-finite values become 0 (counted in `nonfinite`, with a NonFiniteInputWarning).
    Raises BufferFileError naming the file for an unreadable file, a missing layer or channels of
    different sizes.
    """
    try:
        exr = OpenEXR.File(path, separate_channels=True)
        header = exr.header()
        channels = {name: channel.pixels for name, channel in exr.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError / OSError / others for bad files
        if not os.path.exists(path):
            raise BufferFileError(f"{path}: no such buffer file") from e
        raise BufferFileError(f"{path}: cannot be read as OpenEXR ({e})") from e

    shapes = {name: np.shape(pixels) for name, pixels in channels.items()}
    if len(set(shapes.values())) > 1:
        raise BufferFileError(f"{path}: channels have different sizes {sorted(set(shapes.values()))} "
                              "(subsampled channels are not supported)")

    layers: dict[str, np.ndarray] = {}
    nonfinite: dict[str, int] = {}
    for layer in ALL_LAYERS:
        names = next((c for c in _channel_candidates(layer) if all(n in channels for n in c)), None)
        if names is None:
            if layer in required:
                raise BufferFileError(f"{path}: missing layer '{layer}' (looked for channels "
                                      f"{' or '.join('/'.join(c) for c in _channel_candidates(layer))})")
            continue
        array = np.stack([np.asarray(channels[n], dtype=np.float32) for n in names], axis=-1)
        if layer.endswith("Variance") and array.shape[-1] == 3:
            array = array.mean(axis=-1, keepdims=True)
        bad = ~np.isfinite(array)
        count = int(bad.sum())
        if count:
            y, x = np.argwhere(bad)[0][:2]
            warnings.warn(f"{path}: layer '{layer}' has {count} non-finite values (first at "
                          f"y={y}, x={x}); they were set to 0", NonFiniteInputWarning, stacklevel=2)
            array = np.where(bad, np.float32(0), array)
            nonfinite[layer] = count
        layers[layer] = array

    attributes = {k: v for k, v in header.items() if k.startswith("kpcn.")}
    return BufferFile(path=path, layers=layers, attributes=attributes, nonfinite=nonfinite)


def WriteBuffers(path: str, layers: dict[str, np.ndarray], attributes: dict[str, object] | None = None,
                 half: bool = False) -> None:
    """Write a buffer file atomically (a temporary file in the same folder, then a rename).

    layers: name -> H x W x 3 (colour layers) or H x W x 1 / H x W (depth, variances).
    attributes: header attributes (int, float or str), e.g. {"kpcn.spp": 16}.
    half: store half floats instead of float32 (for tests of the reader; the project writes float32).
    """
    unknown = set(layers) - set(ALL_LAYERS)
    if unknown:
        raise ValueError(f"{path}: unknown layers {sorted(unknown)}")
    dtype = np.float16 if half else np.float32
    channels = {}
    shape = None
    for layer, array in layers.items():
        array = np.asarray(array)
        if array.ndim == 2:
            array = array[..., None]
        expected = 3 if layer in COLOUR_LAYERS else 1
        if array.ndim != 3 or array.shape[-1] != expected:
            raise ValueError(f"{path}: layer '{layer}' must be H x W x {expected}, got {array.shape}")
        if shape is not None and array.shape[:2] != shape:
            raise ValueError(f"{path}: layer '{layer}' is {array.shape[:2]}, other layers {shape}")
        shape = array.shape[:2]
        names = ("R", "G", "B") if expected == 3 else ("Y",)
        for i, name in enumerate(names):
            channels[f"{layer}.{name}"] = np.ascontiguousarray(array[..., i], dtype=dtype)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes or {})

    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp.exr", dir=directory)
    os.close(fd)
    try:
        OpenEXR.File(header, channels).write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ================================================================================================
# Feature transforms (SPEC section 2). Each forward transform sits beside its inverse.
# They use only operators or dispatch on the array type, so model.py applies the inverses to
# TensorFlow tensors with the same code.
# ================================================================================================

def _is_numpy(x) -> bool:
    return isinstance(x, (np.ndarray, np.generic, float, int))


def CalcGrad(image: np.ndarray) -> np.ndarray:
    """Finite differences of an H x W x C image -> H x W x 2C: [Gx (C), Gy (C)].

    Gx[:, x] = I[:, x] - I[:, x-1], Gy[y, :] = I[y, :] - I[y-1, :]; first column of Gx and first
    row of Gy are 0 (SPEC section 2).
    """
    gx = np.zeros_like(image)
    gy = np.zeros_like(image)
    gx[:, 1:] = image[:, 1:] - image[:, :-1]
    gy[1:] = image[1:] - image[:-1]
    return np.concatenate([gx, gy], axis=-1)


def DemodulateAlbedo(diffuse, albedo):
    """Diffuse colour divided by albedo (eq. "red 4"): c~ = diffuse / (albedo + eps). H x W x 3."""
    return diffuse / (albedo + EPSILON)


def ApplyAlbedo(irradiance, albedo):
    """Inverse of DemodulateAlbedo (the diffuse term of eq. 4): (albedo + eps) * c~."""
    return irradiance * (albedo + EPSILON)


def LogTransform(specular):
    """Specular colour to log space (eq. "red 5"): c~ = log(1 + max(specular, 0))."""
    if _is_numpy(specular):
        return np.log1p(np.maximum(specular, 0))
    import tensorflow as tf
    return tf.math.log1p(tf.maximum(specular, 0))


def ExpTransform(log_specular):
    """Inverse of LogTransform (the specular term of eq. 4): exp(c~) - 1."""
    if _is_numpy(log_specular):
        return np.expm1(log_specular)
    import tensorflow as tf
    return tf.math.expm1(log_specular)


def DiffuseVariance(diffuse_variance: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Variance of the demodulated diffuse colour (eq. 5): var * mean_c((albedo + eps)^-2). H x W x 1."""
    return diffuse_variance * np.mean((albedo + EPSILON) ** -2.0, axis=-1, keepdims=True)


def SpecularVariance(specular_variance: np.ndarray, specular: np.ndarray, mode: str = "paper") -> np.ndarray:
    """Variance of the log specular colour (eq. 5), H x W x 1.

    mode 'paper': var / (mean_c(log(1 + specular)) + 1e-5)^2 (the paper's approximation).
    mode 'delta': var / (1 + mean_c(max(specular, 0)))^2 (first-order exact: d log(1+x)/dx = 1/(1+x)).
    """
    if mode == "paper":
        scale = np.mean(LogTransform(specular), axis=-1, keepdims=True) + SPECULAR_VARIANCE_EPS
    elif mode == "delta":
        scale = 1.0 + np.mean(np.maximum(specular, 0), axis=-1, keepdims=True)
    else:
        raise ValueError(f"unknown specularVarianceMode '{mode}' (expected one of {SPECULAR_VARIANCE_MODES})")
    return specular_variance / scale ** 2


def NormalizeDepth(depth: np.ndarray, depth_variance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth divided by the image's maximum depth, and its variance by the maximum squared.

    d = max(depth, 0) / max_image(depth), 0 where the maximum is 0. Both H x W x 1.
    """
    depth = np.maximum(depth, 0)
    max_depth = float(depth.max()) if depth.size else 0.0
    if max_depth <= 0:
        return np.zeros_like(depth), np.zeros_like(depth_variance)
    return depth / max_depth, depth_variance / max_depth ** 2


def _finite_float64(array) -> np.ndarray:
    """float64 copy with non-finite values set to 0 (as ReadBuffers does for files)."""
    return np.nan_to_num(np.asarray(array, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)


def _to_float32(array: np.ndarray) -> np.ndarray:
    """Cast to float32, clamping to its range so that an overflow never becomes Inf."""
    return np.clip(array, -_FLOAT32_MAX, _FLOAT32_MAX).astype(np.float32)


def MakeNetworkInputs(layers: dict[str, np.ndarray], specularVarianceMode: str = "paper") -> dict[str, np.ndarray]:
    """The network inputs of eq. 6 from the layers of a noisy buffer file.

    Returns float32 arrays:
      diffInput, specInput: H x W x 27 in the SPEC section 2 order (INPUT_CHANNEL_LAYOUT);
      finalInput: the noisy `default`, H x W x 3;
      albedo: the noisy albedo (used by eq. 4 to remodulate), H x W x 3.
    Computed in float64 so the divisions by small albedo or variance scales do not lose precision.
    """
    # ReadBuffers has already zeroed non-finite values of files; arrays from elsewhere get the same.
    f64 = {name: _finite_float64(layers[name]) for name in REQUIRED_NOISY_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)  # a negative albedo is not physical; it could cancel eps
    depth, depth_variance = NormalizeDepth(f64["depth"], f64["depthVariance"])
    shared = [
        CalcGrad(f64["normal"]), f64["normalVariance"],
        CalcGrad(depth), depth_variance,
        CalcGrad(albedo), f64["albedoVariance"],
    ]

    def component(colour, variance):
        return _to_float32(np.concatenate([colour] + shared + [CalcGrad(colour), variance], axis=-1))

    diffuse = DemodulateAlbedo(f64["diffuse"], albedo)
    specular = LogTransform(f64["specular"])
    return {
        "diffInput": component(diffuse, DiffuseVariance(f64["diffuseVariance"], albedo)),
        "specInput": component(specular, SpecularVariance(f64["specularVariance"], f64["specular"],
                                                          specularVarianceMode)),
        "finalInput": _to_float32(f64["default"]),
        "albedo": _to_float32(albedo),
    }


def MakeTargets(layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Training targets from a reference buffer file (SPEC section 2), float32 H x W x 3.

    diffGt: reference diffuse / (reference albedo + eps); specGt: log(1 + reference specular);
    finalGt: reference `default`.
    """
    f64 = {name: _finite_float64(layers[name]) for name in REQUIRED_REFERENCE_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)
    return {
        "diffGt": _to_float32(DemodulateAlbedo(f64["diffuse"], albedo)),
        "specGt": _to_float32(LogTransform(f64["specular"])),
        "finalGt": _to_float32(f64["default"]),
    }


def ConvertExrToTensor(noisyPath: str, referencePath: str | None = None,
                       specularVarianceMode: str = "paper") -> dict[str, np.ndarray]:
    """Network inputs (and targets, when a reference is given) of one frame, from buffer files.

    Returns float32 arrays keyed diffInput, specInput [H, W, 27]; finalInput, albedo [H, W, 3];
    and with a reference also diffGt, specGt, finalGt [H, W, 3].
    """
    noisy = ReadBuffers(noisyPath, REQUIRED_NOISY_LAYERS)
    data = MakeNetworkInputs(noisy.layers, specularVarianceMode)
    if referencePath is not None:
        reference = ReadBuffers(referencePath, REQUIRED_REFERENCE_LAYERS)
        if reference.shape != noisy.shape:
            raise BufferFileError(f"{referencePath}: reference is {reference.shape[1]}x{reference.shape[0]} "
                                  f"but {noisyPath} is {noisy.shape[1]}x{noisy.shape[0]}")
        data.update(MakeTargets(reference.layers))
    return data
