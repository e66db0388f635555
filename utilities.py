"""Buffer files to the network input, and patches to TFRecords (the release's `utilities.py`).

A buffer file (docs/format.md §1, read by kpcnlib.exr) becomes the 27-channel input of eq. 6 for
each component (format §2). `make_network_inputs` is the single preprocessing function: training
patches and whole-image evaluation both go through it, so the two cannot drift apart. Then the
release's data path: frames -> sampled patches (format §6) -> TFRecords -> the tf.data input.

Arrays are H x W x C (NHWC without the batch axis), float32 unless stated.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re

import numpy as np
import tensorflow as tf
from tqdm import tqdm

import metrics
from kpcnlib.errors import BufferFileError, KpcnError, OutputError, RecordsError
from kpcnlib.exr import REQUIRED_NOISY_LAYERS, REQUIRED_REFERENCE_LAYERS, check_same_size, read_buffers
from kpcnlib.files import atomic_output, make_folder, read_json, write_text_atomic
from kpcnlib.numeric import FLOAT32_MAX, concatenate_float32, finite, to_float32

__all__ = ["EPSILON", "SPECULAR_VARIANCE_EPS", "SPECULAR_VARIANCE_MODES", "INPUT_CHANNEL_LAYOUT", "INPUT_CHANNELS",
           "CalcGrad", "demodulate_albedo", "ApplyAlbedo", "log_transform", "exp_transform",
           "demodulated_diffuse_variance", "log_specular_variance", "specular_features", "depth_scale",
           "normalize_depth", "DECOMPOSITIONS", "merge_components", "make_network_inputs", "make_targets",
           "ConvertExrToTensor", "reference_for", "list_frames", "PATCH_SAMPLINGS", "patch_sampling_pdf",
           "patch_count", "sample_patches", "RECORDS_FORMAT", "RETIRED_RECORDS_FORMATS", "RECORDS_SUFFIX",
           "RECORD_CONFIG_KEYS", "WRITER_CONFIG_KEYS", "patch_shapes", "serialize_patch", "patch_feature_description",
           "AddDataExr", "expose_patch", "sidecar_path", "load_sidecar", "GenerateTrainingData", "record_files",
           "check_record_files", "patch_exposure", "InputExr"]

# format §2.
EPSILON = 0.00316            # albedo offset of the diffuse demodulation (the diffuse demodulation, unnumbered in the paper)
SPECULAR_VARIANCE_EPS = 1e-5  # offset of the 'paper' specular variance (eq. 5)
SPECULAR_VARIANCE_MODES = ("paper", "delta")

# Channel layout of diffInput / specInput (format §2 table): name -> (first, last + 1).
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
# = initialize.INPUT_CHANNELS, the only value --inputChannels accepts (a test checks they agree)
INPUT_CHANNELS = max(last for _, last in INPUT_CHANNEL_LAYOUT.values())


# ================================================================================================
# Feature transforms (format §2). Each forward transform sits beside its inverse.
# They use only operators or dispatch on the array type (xp: NumPy or tf.math), so model.py applies
# the inverses to TensorFlow tensors with the same code.
# ================================================================================================

def _xp(x):
    """The array module of x: tf.math for a tensor, NumPy for anything else."""
    return tf.math if tf.is_tensor(x) else np


def CalcGrad(image):
    """Finite differences (the gradient channels of eq. 6's input) of an H x W x C image -> H x W x 2C:
    [Gx (C), Gy (C)].

    Gx[:, x] = I[:, x] - I[:, x-1], Gy[y, :] = I[y, :] - I[y-1, :]; first column of Gx and first
    row of Gy are 0 (format §2). NumPy arrays or tensors alike.
    """
    concat = tf.concat if tf.is_tensor(image) else np.concatenate
    gx = concat([image[:, :1] * 0, image[:, 1:] - image[:, :-1]], axis=1)
    gy = concat([image[:1] * 0, image[1:] - image[:-1]], axis=0)
    return concat([gx, gy], axis=-1)


def demodulate_albedo(diffuse, albedo):
    """Diffuse colour divided by albedo (the diffuse demodulation, unnumbered in the paper): c~ = diffuse / (albedo + eps). H x W x 3."""
    return diffuse / (albedo + EPSILON)


def ApplyAlbedo(irradiance, albedo):
    """Inverse of demodulate_albedo (the diffuse term of eq. 4): (albedo + eps) * c~, elementwise
    (H x W x 3 arrays or [B, h, w, 3] tensors)."""
    return irradiance * (albedo + EPSILON)


def log_transform(specular):
    """Specular colour to log space (the specular log transform, unnumbered in the paper): c~ = log(1 + max(specular, 0))."""
    xp = _xp(specular)
    return xp.log1p(xp.maximum(specular, 0))


def exp_transform(log_specular):
    """Inverse of log_transform (the specular term of eq. 4): exp(c~) - 1."""
    return _xp(log_specular).expm1(log_specular)


def demodulated_diffuse_variance(diffuse_variance: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Variance of the demodulated diffuse colour (eq. 5): var * mean_c((albedo + eps)^-2);
    diffuse_variance H x W x 1, albedo H x W x 3 -> H x W x 1."""
    return diffuse_variance * np.mean((albedo + EPSILON) ** -2.0, axis=-1, keepdims=True)


def log_specular_variance(specular_variance: np.ndarray, specular: np.ndarray, mode: str = "paper") -> np.ndarray:
    """Variance of the log specular colour (eq. 5), H x W x 1.

    specular_variance H x W x 1 (or [..., 1]), specular H x W x 3 -> H x W x 1.
    mode 'paper': var / (mean_c(log(1 + max(specular, 0))) + 1e-5)^2 (the paper's approximation).
    mode 'delta': var / (1 + mean_c(max(specular, 0)))^2 (first-order exact: d log(1+x)/dx = 1/(1+x)).
    NumPy arrays or tensors alike.
    """
    xp = tf.math if tf.is_tensor(specular) else np
    mean = tf.reduce_mean if tf.is_tensor(specular) else np.mean
    if mode == "paper":
        scale = mean(log_transform(specular), axis=-1, keepdims=True) + SPECULAR_VARIANCE_EPS
    elif mode == "delta":
        scale = 1.0 + mean(xp.maximum(specular, 0), axis=-1, keepdims=True)
    else:
        raise ValueError(f"unknown specularVarianceMode '{mode}' (expected one of {SPECULAR_VARIANCE_MODES})")
    return specular_variance / scale ** 2


def specular_features(specular, specular_variance, mode: str = "paper"):
    """The channels of the specular input that depend on the brightness (eq. 5-6), from its linear
    colour and variance, specular H x W x 3 and specular_variance H x W x 1 -> (c~ = log(1 +
    max(specular, 0)) H x W x 3, CalcGrad(c~) H x W x 6, v~ H x W x 1). NumPy (the evaluation, in
    float64) or tensors (the training input at another exposure, expose_patch) alike: one formula."""
    colour = log_transform(specular)
    return colour, CalcGrad(colour), log_specular_variance(specular_variance, specular, mode)


def depth_scale(depth: np.ndarray) -> float:
    """max_image(max(depth, 0)), ignoring non-finite values (the depth normalisation's scale)."""
    depth = finite(depth)
    return float(np.maximum(depth, 0).max()) if depth.size else 0.0


def normalize_depth(depth: np.ndarray, depth_variance: np.ndarray,
                   scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth divided by the image's maximum depth, and its variance by the maximum squared.

    d = max(depth, 0) / max_image(depth), 0 where the maximum is 0. Both H x W x 1.
    scale: the whole image's maximum (depth_scale) when `depth` is a tile of it.
    """
    depth = np.maximum(depth, 0)
    if scale is None:
        scale = float(depth.max()) if depth.size else 0.0
    if scale <= 0:
        return np.zeros_like(depth), np.zeros_like(depth_variance)
    return depth / scale, depth_variance / scale ** 2

DECOMPOSITIONS = ("diffuse-specular", "none")


def merge_components(layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The layers of a frame without the diffuse/specular split (the ablation --decomposition=none):
    format §1's layers, H x W x 3 (colours, albedo, normal) or H x W x 1 (depth, variances), in and out.

    The whole colour becomes the specular component (so it goes through the log transform and the
    specular network) and the diffuse component is zero (KPCN's evaluation skips its tiles; DPCN and
    the export run its network). The
    inverse is eq. 4 itself: albedo * 0 + exp(log(1 + default)) - 1 = default. The colour variance
    is defaultVariance where the file has it, else diffuseVariance + specularVariance (the
    covariance of the two components is not in the files). Works on noisy and reference layers.
    """
    merged = dict(layers)
    merged["specular"] = layers["default"]
    merged["diffuse"] = np.zeros_like(layers["default"])
    if "specularVariance" in layers:
        merged["specularVariance"] = (layers["defaultVariance"] if "defaultVariance" in layers
                                      else finite(layers["diffuseVariance"])
                                      + finite(layers["specularVariance"]))
        merged["diffuseVariance"] = np.zeros_like(layers["diffuseVariance"])
    return merged


def _decompose(layers: dict[str, np.ndarray], decomposition: str) -> dict[str, np.ndarray]:
    if decomposition == "diffuse-specular":
        return layers
    if decomposition == "none":
        return merge_components(layers)
    raise ValueError(f"unknown decomposition '{decomposition}' (expected one of {DECOMPOSITIONS})")


def make_network_inputs(layers: dict[str, np.ndarray], specular_variance_mode: str = "paper",
                      depth_scale: float | None = None,
                      decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """The network inputs of eq. 6 from the layers of a noisy buffer file (format §1's layers,
    H x W x 3 or H x W x 1).

    Every channel is per pixel except the gradients (CalcGrad: the pixel above and to the left)
    and the depth scale (the image's maximum depth). A tile of an image therefore gets the
    image's features when it is cut one pixel larger at the top and left (that row and column
    are then dropped) and `depth_scale` is the image's depth_scale; whole-image evaluation does that.

    Returns float32 arrays:
      diffInput, specInput: H x W x 27 in the format §2 order (INPUT_CHANNEL_LAYOUT);
      finalInput: the noisy `default`, H x W x 3;
      albedo: the noisy albedo (used by eq. 4 to remodulate), H x W x 3;
      specular, specularVariance: the specular component, linear (H x W x 3, H x W x 1).
    Computed in float64 so the divisions by small albedo or variance scales do not lose precision.
    decomposition: 'none' denoises the whole colour as one component (merge_components).
    """
    layers = _decompose(layers, decomposition)
    # read_buffers has already zeroed non-finite values of files; arrays from elsewhere get the same.
    f64 = {name: finite(layers[name]) for name in REQUIRED_NOISY_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)  # a negative albedo is not physical; it could cancel eps
    depth, depth_variance = normalize_depth(f64["depth"], f64["depthVariance"], depth_scale)
    shared = [
        CalcGrad(f64["normal"]), f64["normalVariance"],
        CalcGrad(depth), depth_variance,
        CalcGrad(albedo), f64["albedoVariance"],
    ]

    def component(colour, gradient, variance):
        return concatenate_float32([colour] + shared + [gradient, variance])

    diffuse = demodulate_albedo(f64["diffuse"], albedo)
    return {
        "diffInput": component(diffuse, CalcGrad(diffuse),
                               demodulated_diffuse_variance(f64["diffuseVariance"], albedo)),
        "specInput": component(*specular_features(f64["specular"], f64["specularVariance"], specular_variance_mode)),
        "finalInput": to_float32(f64["default"]),
        "albedo": to_float32(albedo),
        # the linear specular component, which records keep to expose patches (format §7)
        "specular": to_float32(f64["specular"]), "specularVariance": to_float32(f64["specularVariance"]),
    }


def make_targets(layers: dict[str, np.ndarray], decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """Training targets from a reference buffer file (format §2), float32 H x W x 3.

    diffGt: the diffuse demodulation of the reference, diffuse / (reference albedo + eps); specGt:
    the specular log transform of the reference, log(1 + max(specular, 0));
    finalGt: reference `default`; specGtLinear: the reference specular. decomposition: as
    make_network_inputs.
    """
    layers = _decompose(layers, decomposition)
    f64 = {name: finite(layers[name]) for name in REQUIRED_REFERENCE_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)
    return {
        "diffGt": to_float32(demodulate_albedo(f64["diffuse"], albedo)),
        "specGt": to_float32(log_transform(f64["specular"])),
        "finalGt": to_float32(f64["default"]),
        "specGtLinear": to_float32(f64["specular"]),   # what specGt is at another exposure (format §7)
    }


def ConvertExrToTensor(noisyPath: str, referencePath: str | None = None,
                       specularVarianceMode: str = "paper",
                       decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """Network inputs (and targets, when a reference is given) of one frame, from buffer files.

    Returns float32 arrays keyed diffInput, specInput [H, W, 27]; finalInput, albedo, specular
    [H, W, 3]; specularVariance [H, W, 1]; and with a reference also diffGt, specGt, finalGt,
    specGtLinear [H, W, 3].
    """
    return _read_frame(noisyPath, referencePath, specularVarianceMode, decomposition)[0]


def _read_frame(noisy_path: str, reference_path: str | None, specular_variance_mode: str,
                decomposition: str = "diffuse-specular") -> tuple[dict, dict]:
    """ConvertExrToTensor's arrays and the noisy file's layers (patch sampling needs both; one read)."""
    noisy = read_buffers(noisy_path, REQUIRED_NOISY_LAYERS)
    data = make_network_inputs(noisy.layers, specular_variance_mode, decomposition=decomposition)
    if reference_path is not None:
        reference = read_buffers(reference_path, REQUIRED_REFERENCE_LAYERS)
        check_same_size(reference_path, reference.shape, noisy_path, noisy.shape)
        data.update(make_targets(reference.layers, decomposition))
    return data, noisy.layers


# ================================================================================================
# Frames of a dataset: which reference belongs to which noisy file
# ================================================================================================

_SPP_SUFFIX = re.compile(r"_\d+spp$")


def reference_for(noisy_path: str, gt_dir: str) -> str:
    """The reference of a noisy buffer file: gt_dir/<same name>, else gt_dir/<name without _<N>spp>.

    The release paired files by name; make_dataset.py renders one reference per scene variant
    for noisy renders at several sample counts, hence the fallback. Raises BufferFileError.
    """
    name = os.path.basename(noisy_path)
    same = os.path.join(gt_dir, name)
    if os.path.exists(same):
        return same
    stem, extension = os.path.splitext(name)
    shared = os.path.join(gt_dir, _SPP_SUFFIX.sub("", stem) + extension)
    if shared != same and os.path.exists(shared):
        return shared
    raise BufferFileError(f"{noisy_path}: no reference in {gt_dir} (looked for {name}"
                          + (f" and {os.path.basename(shared)})" if shared != same else ")"))


def list_frames(input_dir: str, gt_dir: str | None) -> list[tuple[str, str | None]]:
    """(noisy, reference) paths of every .exr in input_dir, sorted by name (reference None without gt_dir)."""
    if not os.path.isdir(input_dir):
        raise BufferFileError(f"{input_dir}: no such folder of noisy buffer files")
    names = sorted(n for n in os.listdir(input_dir) if n.lower().endswith(".exr") and not n.startswith("."))
    if not names:
        raise BufferFileError(f"{input_dir}: no .exr buffer files")
    return [(os.path.join(input_dir, n), reference_for(os.path.join(input_dir, n), gt_dir) if gt_dir else None)
            for n in names]


# ================================================================================================
# Patches (format §6)
# ================================================================================================

# Channels of each component's input that depend on its colour (and so on the exposure); the others
# (normal, depth, albedo and their gradients and variances) are the same in both inputs.
_COMPONENT_CHANNELS = ("colour", "gradColour", "colourVariance")
MAX_PATCH_OVERLAP = 4          # at most this many patches per pixel on average
UNIFORM_SAMPLING_SHARE = 0.2   # share of the patch pdf that is uniform, so easy regions are seen too


def _with_component(diff_input, colour, gradient, variance):
    """A component's input: diffInput's shared channels with this component's colour, gradient and
    variance put in their places (format §2). Tensors."""
    own = {"colour": colour, "gradColour": gradient, "colourVariance": variance}
    return tf.concat([own.get(name, diff_input[..., first:last])
                      for name, (first, last) in INPUT_CHANNEL_LAYOUT.items()], axis=-1)


def _window_above_left(image: np.ndarray, y: int, x: int, p: int) -> np.ndarray:
    """The (p+1) x (p+1) window of `image` from (y - 1, x - 1): the patch with the row above and
    the column to its left, which its gradients need; at the frame's border the patch's own first
    row or column is repeated, so its gradient is 0 there as CalcGrad's is."""
    rows = np.maximum(np.arange(y - 1, y + p), 0)
    cols = np.maximum(np.arange(x - 1, x + p), 0)
    return image[np.ix_(rows, cols)]


PATCH_SAMPLINGS = ("sample-variance", "patch-variance", "uniform")


def _window_sums(image: np.ndarray, p: int) -> np.ndarray:
    """Sum of image (H x W) over every p x p window, (H-p+1) x (W-p+1), by an integral image."""
    integral = np.pad(image.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    return integral[p:, p:] - integral[:-p, p:] - integral[p:, :-p] + integral[:-p, :-p]


def _spatial_variance(image: np.ndarray, p: int) -> np.ndarray:
    """Variance over each p x p window of an H x W x C image, summed over channels: (H-p+1) x (W-p+1)."""
    total = 0.0
    for channel in np.moveaxis(image, -1, 0):
        channel = channel - channel.mean()   # centred: E[x^2] - E[x]^2 cancels less, and 0 for a flat image
        mean = _window_sums(channel, p) / p ** 2
        total = total + np.maximum(_window_sums(channel ** 2, p) / p ** 2 - mean ** 2, 0)
    return total


def patch_sampling_pdf(layers: dict[str, np.ndarray], patch_size: int,
                       mode: str = "sample-variance") -> np.ndarray:
    """Probability of each patch position (its top-left pixel), favouring hard regions.

    The paper (section 5.1) samples 400 patches per 1080p frame, not uniformly, "so the network sees
    the hard cases", following Gharbi et al. 2016; it does not give a formula. The modes:
      'sample-variance': a pixel's difficulty is h = relative colour sample variance / its image mean
        + normal sample variance / its image mean, with the relative colour variance
        (diffuseVariance + specularVariance) / (mean_c(default)^2 + 0.01); a patch scores the sum of h.
      'patch-variance': a patch scores the spatial variance over it of the noisy colour
        (log(1 + default), so one emitter does not decide) and of the normals, each divided by its
        mean over the frame's patches and added (variation of colour and geometry over the patch).
      'uniform': every position alike.
    The scores are normalised and mixed with a uniform share (UNIFORM_SAMPLING_SHARE), so easy regions
    are seen too. Returns (H-P+1) x (W-P+1) float64 summing to 1.
    """
    if mode not in PATCH_SAMPLINGS:
        raise ValueError(f"unknown patchSampling '{mode}' (expected one of {PATCH_SAMPLINGS})")
    p = patch_size
    height, width = layers["default"].shape[:2]
    uniform = np.full((height - p + 1, width - p + 1), 1.0 / ((height - p + 1) * (width - p + 1)))
    if mode == "uniform":
        return uniform
    if mode == "sample-variance":
        f64 = {k: finite(layers[k]) for k in ("default", "diffuseVariance", "specularVariance",
                                                       "normalVariance")}
        brightness = metrics.relmse_denominator(np.mean(f64["default"], axis=-1))   # relative to the colour, as relMSE
        colour = np.maximum(f64["diffuseVariance"][..., 0] + f64["specularVariance"][..., 0], 0) / brightness
        normal = np.maximum(f64["normalVariance"][..., 0], 0)
        terms = [_window_sums(term / term.mean(), p) for term in (colour, normal) if term.mean() > 0]
    else:
        colour = np.log1p(np.maximum(finite(layers["default"]), 0))
        terms = [_spatial_variance(colour, p), _spatial_variance(finite(layers["normal"]), p)]
        terms = [term / term.mean() for term in terms if term.mean() > 0]
    scores = np.maximum(sum(terms, np.zeros(uniform.shape)), 0)
    if scores.sum() <= 0:
        return uniform
    return (1 - UNIFORM_SAMPLING_SHARE) * scores / scores.sum() + UNIFORM_SAMPLING_SHARE * uniform


def patch_count(height: int, width: int, patch_size: int, num_patch_samples: int) -> int:
    """Patches drawn from a frame: num_patch_samples, fewer where the frame cannot hold that many
    without each pixel being in more than MAX_PATCH_OVERLAP patches on average (format §6)."""
    if height < patch_size or width < patch_size:
        return 0
    positions = (height - patch_size + 1) * (width - patch_size + 1)
    return int(min(num_patch_samples, positions, max(1, MAX_PATCH_OVERLAP * height * width // patch_size ** 2)))


def sample_patches(data: dict[str, np.ndarray], noisy_layers: dict[str, np.ndarray], config,
                  rng: np.random.Generator) -> tuple[list[dict[str, np.ndarray]], dict[str, int]]:
    """Patches of one frame: patch_count positions drawn without replacement from patch_sampling_pdf
    (config.patchSampling).

    data: ConvertExrToTensor output with targets. Returns (patches, counts): each patch holds the
    features of format §7 (diffInput [P, P, 27]; specular [P+1, P+1, 3] and specularVariance
    [P, P, 1], linear; albedo [P, P, 3]; diffGt, finalGt, specGtLinear [c, c, 3], c =
    config.cropSize, the region the network's output covers) and position (y, x);
    counts: drawn, black (dropped by discardBlackPatches), kept.
    """
    height, width = data["diffInput"].shape[:2]
    p, k = config.patchSize, config.reconPatchSize
    count = patch_count(height, width, p, config.numPatchSamples)
    if count == 0:
        return [], {"drawn": 0, "black": 0, "kept": 0}
    pdf = patch_sampling_pdf(noisy_layers, p, config.patchSampling)
    chosen = rng.choice(pdf.size, size=count, replace=False, p=pdf.ravel())
    margin = (k - 1) // 2
    patches, black = [], 0
    # In the generator's order, not raster order: neighbouring records are not neighbouring patches.
    for index in chosen:
        y, x = divmod(int(index), pdf.shape[1])
        window = (slice(y, y + p), slice(x, x + p))
        inner = (slice(y + margin, y + p - margin), slice(x + margin, x + p - margin))
        if config.discardBlackPatches and not np.any(data["finalInput"][window]):
            black += 1
            continue
        patches.append({
            "diffInput": data["diffInput"][window],
            "specular": _window_above_left(data["specular"], y, x, p),
            "specularVariance": data["specularVariance"][window],
            "albedo": data["albedo"][window],
            "diffGt": data["diffGt"][inner], "finalGt": data["finalGt"][inner],
            "specGtLinear": data["specGtLinear"][inner],
            "position": np.array([y, x], np.int64),
        })
    return patches, {"drawn": count, "black": black, "kept": len(patches)}


# ================================================================================================
# TFRecords of patches: writer, feature description and parser side by side
# ================================================================================================

RECORDS_FORMAT = "kpcn-patches/2"
# Formats this code reads no more, and why (a reader refuses them with this reason).
RETIRED_RECORDS_FORMATS = {"kpcn-patches/1": "its specular input is stored log-transformed, which cannot be "
                                             "exposed again (exposure augmentation needs the linear colour)"}
RECORDS_SUFFIX = ".tfrecord.gz"
# Config values a record file depends on: a reader or a resumed writer refuses other values.
RECORD_CONFIG_KEYS = ("patchSize", "reconPatchSize", "inputChannels", "outputChannels", "specularVarianceMode",
                      "decomposition")
WRITER_CONFIG_KEYS = RECORD_CONFIG_KEYS + ("numPatchSamples", "discardBlackPatches", "shuffleFiles", "seed",
                                           "patchSampling")
# What records made before a key existed were made with (the only behaviour there was then).
LEGACY_RECORD_CONFIG = {"decomposition": "diffuse-specular", "patchSampling": "sample-variance"}


def patch_shapes(config) -> dict[str, tuple[int, ...]]:
    """Shape of each float32 feature of a patch record (format §7)."""
    p, c, rgb = config.patchSize, config.cropSize, config.outputChannels
    return {"diffInput": (p, p, config.inputChannels), "specular": (p + 1, p + 1, rgb),
            "specularVariance": (p, p, 1), "albedo": (p, p, rgb), "diffGt": (c, c, rgb),
            "finalGt": (c, c, rgb), "specGtLinear": (c, c, rgb)}


def serialize_patch(patch: dict[str, np.ndarray], frame: int) -> bytes:
    """One tf.train.Example (format §7): each float32 array of sample_patches' patch (the shapes of
    patch_shapes) as raw bytes, plus the frame index and the position (y, x)."""
    feature = {name: tf.train.Feature(bytes_list=tf.train.BytesList(value=[np.ascontiguousarray(
        value, dtype=np.float32).tobytes()])) for name, value in patch.items() if name != "position"}
    feature["frame"] = tf.train.Feature(int64_list=tf.train.Int64List(value=[frame]))
    feature["position"] = tf.train.Feature(int64_list=tf.train.Int64List(value=list(patch["position"])))
    return tf.train.Example(features=tf.train.Features(feature=feature)).SerializeToString()


def patch_feature_description(config) -> dict:
    """tf.io.parse_single_example's description of a record (format §7): each feature of
    patch_shapes as raw float32 bytes, frame an int64, position int64 [2] (y, x)."""
    description = {name: tf.io.FixedLenFeature([], tf.string) for name in patch_shapes(config)}
    description["frame"] = tf.io.FixedLenFeature([], tf.int64)
    description["position"] = tf.io.FixedLenFeature([2], tf.int64)
    return description


def AddDataExr(serialized, config, exposure=1.0) -> dict:
    """Parse one record into the network's data dict (the release's AddDataExr), seen `exposure`
    times brighter (expose_patch): diffInput, specInput [P, P, 27], albedo [P, P, 3], diffGt,
    specGt, finalGt [c, c, 3]; frame, position; exposure (the factor, a float32 scalar: the
    training loss can weigh the patch by it, model.exposure_loss_weights)."""
    parsed = tf.io.parse_single_example(serialized, patch_feature_description(config))
    data = {name: tf.reshape(tf.io.decode_raw(parsed[name], tf.float32), shape)
            for name, shape in patch_shapes(config).items()}
    data = expose_patch(data, exposure, config.specularVarianceMode)
    data["frame"], data["position"] = parsed["frame"], parsed["position"]
    data["exposure"] = tf.cast(exposure, tf.float32)
    return data


def expose_patch(patch: dict, factor, specular_variance_mode: str = "paper") -> dict:
    """A patch record's features seen with every emitter `factor` times brighter
    (kpcnlib.exposure.expose; transport is linear): the demodulated diffuse colour and its gradient
    x factor, its variance x factor^2; the specular channels recomputed from the linear colour and
    variance by specular_features (eq. 5-6), the gradient on the window with the row above and the
    column to the left; targets diffGt, finalGt x factor, specGt = log(1 + factor x reference
    specular). Exact for a power of two, up to the float32 rounding of the log, and clamped to
    float32's range. Tensors: patch_shapes' features (diffInput [P, P, 27], specular [P+1, P+1, 3],
    specularVariance [P, P, 1], albedo [P, P, 3], targets [c, c, 3]) -> the network's data dict,
    diffInput and specInput (built here) [P, P, 27], albedo [P, P, 3], diffGt, specGt, finalGt [c, c, 3]."""
    s = tf.cast(factor, tf.float32)
    clip = lambda x: tf.clip_by_value(x, -FLOAT32_MAX, FLOAT32_MAX)  # noqa: E731
    powers = np.zeros(INPUT_CHANNELS, np.float32)   # how each diffInput channel scales with the exposure
    for name, power in (("colour", 1), ("gradColour", 1), ("colourVariance", 2)):
        powers[slice(*INPUT_CHANNEL_LAYOUT[name])] = power
    diff_input = clip(patch["diffInput"] * tf.pow(s, powers))
    # the specular channels on the window with the row above and the column to the left, then cut
    variance = tf.pad(clip(patch["specularVariance"] * s * s), [[1, 0], [1, 0], [0, 0]], mode="SYMMETRIC")
    own = specular_features(clip(patch["specular"] * s), variance, specular_variance_mode)
    spec_input = _with_component(diff_input, *(channels[1:, 1:] for channels in own))
    return {"diffInput": diff_input, "specInput": spec_input, "albedo": patch["albedo"],
            "diffGt": clip(patch["diffGt"] * s), "finalGt": clip(patch["finalGt"] * s),
            "specGt": log_transform(clip(patch["specGtLinear"] * s))}


def _write_records_atomic(path: str, records: list[bytes]) -> int:
    with atomic_output(path) as tmp:
        with tf.io.TFRecordWriter(tmp, options=tf.io.TFRecordOptions(compression_type="GZIP")) as writer:
            for record in records:
                writer.write(record)
    return os.path.getsize(path)


def sidecar_path(records_dir: str, data_name: str) -> str:
    return os.path.join(records_dir, data_name + ".json")


def _record_config(config, keys) -> dict:
    return {k: getattr(config, k) for k in keys}


def load_sidecar(records_dir: str, data_name: str, config, keys=RECORD_CONFIG_KEYS) -> dict:
    """Read the JSON sidecar of a TFRecord set; refuses one made with other values of `keys`
    or another channel layout (RecordsError naming the file and the differences)."""
    path = sidecar_path(records_dir, data_name)
    if not os.path.exists(path):
        raise RecordsError(f"{path}: no TFRecord sidecar (make the records with --mode=data first)")
    try:
        sidecar = read_json(path)
    except KpcnError as e:   # unreadable, not JSON (cut short, not text) or not an object
        raise RecordsError(f"{e} (an unreadable TFRecord sidecar; make the records again with --mode=data)") from e
    if sidecar.get("format") in RETIRED_RECORDS_FORMATS:
        raise RecordsError(f"{path}: records of format {sidecar['format']}: "
                           f"{RETIRED_RECORDS_FORMATS[sidecar['format']]}; make them again with --mode=data "
                           f"(format {RECORDS_FORMAT}, docs/format.md §7)")
    if sidecar.get("format") != RECORDS_FORMAT:
        raise RecordsError(f"{path}: format {sidecar.get('format')!r}, expected {RECORDS_FORMAT!r}")
    broken = [key for key, kind in (("config", dict), ("shards", list), ("skippedFrames", list))
              if not isinstance(sidecar.get(key, []), kind)]
    frame = lambda f: isinstance(f, dict) and isinstance(f.get("noisy"), str)  # noqa: E731
    if not broken:
        if not all(isinstance(s, dict) and isinstance(s.get("file"), str) and isinstance(s.get("bytes"), int)
                   and isinstance(s.get("frames", []), list) and all(map(frame, s.get("frames", [])))
                   for s in sidecar["shards"]):
            broken.append("shards")
        if not all(map(frame, sidecar.get("skippedFrames", []))):
            broken.append("skippedFrames")
    if broken:
        raise RecordsError(f"{path}: a damaged TFRecord sidecar ({', '.join(broken)} not as written); "
                           "make the records again with --mode=data")
    made_with = LEGACY_RECORD_CONFIG | sidecar["config"]
    different = {k: (made_with.get(k), getattr(config, k)) for k in keys if made_with.get(k) != getattr(config, k)}
    layout = {k: list(v) for k, v in INPUT_CHANNEL_LAYOUT.items()}
    if sidecar.get("channelLayout") != layout:
        different["channelLayout"] = (sidecar.get("channelLayout"), layout)
    if different:
        raise RecordsError(f"{path}: the records were made with other settings (records, now): "
                           + ", ".join(f"{k}={a!r} vs {b!r}" for k, (a, b) in different.items()))
    return sidecar


def records_setting(records_dir: str, data_name: str, key: str):
    """The value of `key` a record set was made with (its sidecar's config), None where the
    sidecar is missing, unreadable or lacks it (load_sidecar names what is wrong)."""
    try:
        return read_json(sidecar_path(records_dir, data_name))["config"][key]
    except (KpcnError, KeyError, TypeError):
        return None


def config_for_records(records_dir: str, config, data_name: str | None = None):
    """`config` with the patch size of the records in records_dir (read from their sidecar): the
    networks are fully convolutional and the loss covers each patch less the kernel's margin, so
    a model trained on one patch size validates on patches of another (issue 28: larger training
    patches, validated on the same patches as the base). Every other setting must still match
    (load_sidecar refuses the records otherwise); a missing or unreadable sidecar leaves `config`
    as it is, for load_sidecar to name."""
    size = records_setting(records_dir, data_name or config.dataName, "patchSize")
    return config if size in (None, config.patchSize) else config.replace(patchSize=size)


@contextlib.contextmanager
def _sole_writer(records_dir: str, data_name: str, wait: bool):
    """Hold an exclusive lock on a record folder while writing it: two writers would each resume
    from the same sidecar and write the same shard names. wait=False refuses at once."""
    path = os.path.join(records_dir, f".{data_name}.lock")
    try:
        lock = open(path, "a")
    except OSError as e:   # a folder the user cannot write: before anything is read or written
        raise OutputError(f"{path}: cannot write here ({e.strerror or e})") from e
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError as e:
            raise RecordsError(f"{records_dir}: another process is writing these records; "
                               "run again when it has finished (it resumes where that one stopped)") from e
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def GenerateTrainingData(config, framesPerShard: int = 8, progress: bool = True, wait: bool = False) -> dict:
    """Patches of every frame in config.inputDir / config.gtDir as sharded GZIP TFRecords.

    Writes config.outputDir/<dataName>_<shard>.tfrecord.gz and the sidecar <dataName>.json (the
    config, channel layout, feature shapes, per shard its frames and counts). Each shard and the
    sidecar appear atomically under their final names; the sidecar is rewritten after every shard,
    so a killed run resumes with the frames not yet in a shard (same config required). Frames are
    shuffled with config.seed when config.shuffleFiles; each frame's patches are drawn with its
    own generator, so resuming gives the records an uninterrupted run would have written.
    One writer per folder at a time: another one is refused, or with wait=True waited for.
    Returns the sidecar.
    """
    make_folder(config.outputDir)
    with _sole_writer(config.outputDir, config.dataName, wait):
        return _generate_training_data(config, frames_per_shard=framesPerShard, progress=progress)


def _generate_training_data(config, frames_per_shard: int, progress: bool) -> dict:
    frames = list_frames(config.inputDir, config.gtDir)
    if config.shuffleFiles:
        order = np.random.default_rng(config.seed).permutation(len(frames))
        frames = [frames[i] for i in order]
    make_folder(config.outputDir)
    sidecar_file = sidecar_path(config.outputDir, config.dataName)
    if os.path.exists(sidecar_file):
        sidecar = load_sidecar(config.outputDir, config.dataName, config, WRITER_CONFIG_KEYS)
    else:
        sidecar = {"format": RECORDS_FORMAT, "config": _record_config(config, WRITER_CONFIG_KEYS),
                   "cropSize": config.cropSize,
                   "channelLayout": {k: list(v) for k, v in INPUT_CHANNEL_LAYOUT.items()},
                   "features": {k: list(v) for k, v in patch_shapes(config).items()},
                   "inputDir": os.path.abspath(config.inputDir), "gtDir": os.path.abspath(config.gtDir),
                   "shards": [], "skippedFrames": []}
    done = {f["noisy"] for shard in sidecar["shards"] for f in shard["frames"]}
    done |= {f["noisy"] for f in sidecar["skippedFrames"]}

    def save():
        shards = sidecar["shards"]
        sidecar["counts"] = {"frames": sum(len(s["frames"]) for s in shards),
                             "patches": sum(s["patches"] for s in shards),
                             "blackPatchesDropped": sum(f["black"] for s in shards for f in s["frames"]),
                             "skippedFrames": len(sidecar["skippedFrames"])}
        write_text_atomic(sidecar_file, json.dumps(sidecar, indent=1, sort_keys=True) + "\n")

    pending = [(i, noisy, ref) for i, (noisy, ref) in enumerate(frames) if os.path.basename(noisy) not in done]
    records, shard_frames = [], []

    def flush():
        index = len(sidecar["shards"])
        name = f"{config.dataName}_{index:05d}{RECORDS_SUFFIX}"
        size = _write_records_atomic(os.path.join(config.outputDir, name), records)
        sidecar["shards"].append({"file": name, "bytes": size, "patches": len(records), "frames": list(shard_frames)})
        save()
        records.clear()
        shard_frames.clear()

    for i, noisy, reference in tqdm(pending, desc="patches", unit="frame", disable=not progress):
        data, noisy_layers = _read_frame(noisy, reference, config.specularVarianceMode, config.decomposition)
        height, width = data["diffInput"].shape[:2]
        if patch_count(height, width, config.patchSize, config.numPatchSamples) == 0:
            sidecar["skippedFrames"].append({"noisy": os.path.basename(noisy),
                                             "reason": f"{width}x{height} is smaller than a patch"})
            continue
        rng = np.random.default_rng([config.seed, i])
        patches, counts = sample_patches(data, noisy_layers, config, rng)
        records += [serialize_patch(patch, i) for patch in patches]
        shard_frames.append({"noisy": os.path.basename(noisy), "reference": os.path.basename(reference),
                             "size": [width, height], "id": i, **counts})
        if len(shard_frames) >= frames_per_shard:
            flush()
    if shard_frames:
        flush()
    save()
    return sidecar


def record_files(records_dir: str, data_name: str, config) -> tuple[list[str], dict]:
    """The shard files of a record set, checked against the sidecar (config, existence, size)."""
    sidecar = load_sidecar(records_dir, data_name, config)
    files = []
    for shard in sidecar["shards"]:
        path = os.path.join(records_dir, shard["file"])
        if not os.path.exists(path):
            raise RecordsError(f"{path}: listed in {sidecar_path(records_dir, data_name)} but missing")
        if os.path.getsize(path) != shard["bytes"]:
            raise RecordsError(f"{path}: {os.path.getsize(path)} bytes, the sidecar says {shard['bytes']} "
                               "(truncated or rewritten)")
        files.append(path)
    if not files:
        raise RecordsError(f"{sidecar_path(records_dir, data_name)}: the record set has no patches")
    return files, sidecar


def check_record_files(files: list[str]) -> None:
    """Read every record of every file; raises RecordsError naming the first corrupted file.

    tf.data reports a corrupted record without the file's name; the training loop calls this
    when that happens, to say which file it is."""
    for path in files:
        try:
            for _ in tf.data.TFRecordDataset(path, compression_type="GZIP"):
                pass
        except (tf.errors.DataLossError, tf.errors.InvalidArgumentError, tf.errors.OutOfRangeError) as e:
            raise RecordsError(f"{path}: corrupted TFRecord file ({e.message.splitlines()[0]})") from e


def patch_exposure(config, index) -> tf.Tensor:
    """The exposure of the index-th patch of the training stream: 2^k, k an integer drawn uniformly
    from [-config.exposureAugmentation, +config.exposureAugmentation] by a generator seeded with
    (config.seed + 2, index), so the stream stays a function of the seed (a resumed run sees what an
    uninterrupted one would have)."""
    stops = config.exposureAugmentation
    k = tf.random.stateless_uniform([], seed=tf.stack([tf.cast(config.seed, tf.int64) + 2, tf.cast(index, tf.int64)]),
                                    minval=-stops, maxval=stops + 1, dtype=tf.int32)
    return tf.pow(2.0, tf.cast(k, tf.float32))


# Patches a validation batch holds (the training batch is config.trainBatchSize): through the traced
# forward (kpcnlib.validation.forward) 48 patches a batch took 15% less time a patch than 5 (fewer,
# larger convolutions); 32 patches of 65^2 raised the peak memory of a validation by 0.55 GB.
VALIDATION_BATCH_SIZE = 32


def InputExr(recordsDir: str, config, dataName: str | None = None, training: bool = True,
             batchSize: int | None = None, shuffleBuffer: int = 1000, interleaveShards: int | None = None):
    """tf.data pipeline of patch batches (the release's InputExr).

    Training: shard files in a new random order every epoch -> interleaved record by record over
    `interleaveShards` shards at a time (0: all; default config.interleaveShards) -> parse
    (AddDataExr), each patch at its own exposure 2^k, k drawn uniformly from
    [-config.exposureAugmentation, +config.exposureAugmentation] (patch_exposure) -> shuffle buffer
    -> batch -> prefetch, repeating forever. Shards hold whole
    frames (framesPerShard), so reading them one after another gave batches from a handful of
    frames that drifted through the data set once per epoch; interleaving all of them makes the
    shuffle buffer hold patches of as many frames as there are shards. Every random choice is
    seeded from config.seed, so the sequence of batches is a function of the seed alone (a
    resumed run skips the batches it has seen). Validation: the shards in order, once for each
    stop k of config.validationExposures (each patch seen 2^k times brighter; default once, as rendered),
    in batches of VALIDATION_BATCH_SIZE. Returns (dataset, sidecar).
    """
    files, sidecar = record_files(recordsDir, dataName or config.dataName, config)
    if training:
        cycle = interleaveShards if interleaveShards is not None else config.interleaveShards
        cycle = min(cycle or len(files), len(files))
        order = tf.data.Dataset.from_tensor_slices(files)
        order = order.shuffle(len(files), seed=config.seed, reshuffle_each_iteration=True).repeat()
        dataset = order.interleave(lambda f: tf.data.TFRecordDataset(f, compression_type="GZIP"),
                                   cycle_length=cycle, block_length=1, num_parallel_calls=tf.data.AUTOTUNE,
                                   deterministic=True)
    if training and config.exposureAugmentation:
        dataset = dataset.enumerate().map(lambda i, r: AddDataExr(r, config, patch_exposure(config, i)),
                                          num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    elif training:
        dataset = dataset.map(lambda r: AddDataExr(r, config), num_parallel_calls=tf.data.AUTOTUNE,
                              deterministic=True)
    else:   # every patch once per stop of config.validationExposures, stop after stop
        dataset = None
        for stop in config.validation_stops():
            exposed = tf.data.TFRecordDataset(files, compression_type="GZIP", num_parallel_reads=1).map(
                lambda r, s=2.0 ** stop: AddDataExr(r, config, s), num_parallel_calls=tf.data.AUTOTUNE,
                deterministic=True)
            dataset = exposed if dataset is None else dataset.concatenate(exposed)
    if training:
        dataset = dataset.shuffle(shuffleBuffer, seed=config.seed + 1)
    dataset = dataset.batch(batchSize or (config.trainBatchSize if training else VALIDATION_BATCH_SIZE),
                            drop_remainder=training)
    return dataset.prefetch(tf.data.AUTOTUNE), sidecar
