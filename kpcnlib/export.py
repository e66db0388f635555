"""A SavedModel of the denoiser that TensorFlow alone can load and run (`--mode=export`)."""

from __future__ import annotations

import math
import os
import shutil

import keras
import tensorflow as tf

import model as kpcn
import utilities
from initialize import Config
from kpcnlib.errors import OutputError, WeightsError
from kpcnlib.exposure import (EXPOSURE_LIMIT, EXPOSURE_PERCENTILE, EXPOSURE_TARGET, LUMINANCE_WEIGHTS,
                              RADIANCE_LAYERS, RADIANCE_VARIANCES)
from kpcnlib.exr import ALL_LAYERS, COLOUR_LAYERS
from kpcnlib.numeric import FLOAT32_MAX
from weighted_average import auto_implementation

__all__ = ["EXPORT_CONFIG", "BUFFER_INPUTS", "denoise_buffers", "export_saved_model", "ExportedDenoiser"]

EXPORT_CONFIG = "kpcn.config.json"
# The inputs of the denoise_buffers endpoint: every layer of format §1 by its name, H x W x channels.
BUFFER_INPUTS = {name: 3 if name in COLOUR_LAYERS else 1 for name in ALL_LAYERS}


def export_saved_model(model: kpcn.Denoiser, config: Config, path: str) -> str:
    """Write `model` as a TensorFlow SavedModel folder that TensorFlow alone can load and run
    (tf.saved_model.load; no code of this repository, no native op: kernel application is traced
    with the XLA implementation). Endpoints, all float32:

      serve(diffInput [B, H, W, 27], specInput [B, H, W, 27], albedo [B, H, W, 3])
          -> {"diffuse", "specular" (transformed spaces), "final" (linear)}: [B, H-k+1, W-k+1, 3]
          (model.EvaluateNetwork and eq. 4; NHWC inputs as in docs/format.md §2; the outputs
          cover the central region)
      diffuse(window [B, H, W, 27]), specular(window [B, H, W, 27]) -> [B, H-k+1, W-k+1, 3]
          (one component network and its reconstruction, what denoise_image runs per tile)
      denoise_buffers(the twelve layers of a buffer file, format §1, by name, H x W x C,
                      convergedPassthrough: bool scalar)
          -> {"default", "diffuse", "specular" (linear, H x W x 3), "exposure" (scalar)}
          (the whole of denoise_image in one graph: see denoise_buffers)

    The folder also holds kpcn.config.json (the config, its precision resolved), which
    `--weights=FOLDER` rebuilds the tiling from. Written to a temporary folder, then renamed; an
    existing `path` is replaced only if it is an exported model (it holds kpcn.config.json), so a
    wrong --output never deletes another folder."""
    if os.path.exists(path) and not os.path.isfile(os.path.join(path, EXPORT_CONFIG)):
        raise OutputError(f"{path}: exists and is not an exported model (no {EXPORT_CONFIG}); it was left as it is")
    config = config.replace(precision=model.precision)
    # A fresh model with the weights, so the export does not depend on how the model was built
    # (e.g. under a training run's distribution strategy).
    weights = model.get_weights()
    model = kpcn.Denoiser(config)
    model.set_weights(weights)
    c = config.outputChannels
    features = lambda name, channels: tf.TensorSpec([None, None, None, channels], tf.float32, name=name)  # noqa: E731
    archive = keras.export.ExportArchive()
    archive.track(model)
    tmp = f"{path.rstrip(os.sep)}.tmp-export"
    shutil.rmtree(tmp, ignore_errors=True)
    with auto_implementation("xla"):
        archive.add_endpoint(
            "serve", lambda diffInput, specInput, albedo: model(
                {"diffInput": diffInput, "specInput": specInput, "albedo": albedo}, training=False),
            input_signature=[features("diffInput", config.inputChannels), features("specInput", config.inputChannels),
                             features("albedo", c)])
        def component(network):   # a closure: the endpoint's only argument is the window
            return lambda window: kpcn.reconstruct_component(network(window, training=False), window[..., :c], config)

        components = {}
        for name in ("diffuse", "specular"):
            components[name] = component(getattr(model, f"{name}Network"))
            archive.add_endpoint(name, components[name], input_signature=[features("window", config.inputChannels)])

        def buffers(default, diffuse, specular, albedo, normal, depth, defaultVariance, diffuseVariance,
                    specularVariance, albedoVariance, normalVariance, depthVariance, convergedPassthrough):
            layers = dict(default=default, diffuse=diffuse, specular=specular, albedo=albedo, normal=normal,
                          depth=depth, defaultVariance=defaultVariance, diffuseVariance=diffuseVariance,
                          specularVariance=specularVariance, albedoVariance=albedoVariance,
                          normalVariance=normalVariance, depthVariance=depthVariance)
            return denoise_buffers(components, config, layers, convergedPassthrough)

        archive.add_endpoint(
            "denoise_buffers", buffers,
            input_signature=[tf.TensorSpec([None, None, n], tf.float32, name=name) for name, n in BUFFER_INPUTS.items()]
            + [tf.TensorSpec([], tf.bool, name="convergedPassthrough")])
        try:
            # forward only: the hand-written gradients of weighted_average are not saved
            archive.write_out(tmp, options=tf.saved_model.SaveOptions(experimental_custom_gradients=False),
                              verbose=False)
        except (OSError, tf.errors.OpError) as e:   # TensorFlow's file errors are OpErrors
            shutil.rmtree(tmp, ignore_errors=True)
            reason = (getattr(e, "message", None) or str(e)).strip().splitlines()[0]
            raise OutputError(f"{path}: cannot write the SavedModel ({reason})") from e
    config.save(os.path.join(tmp, EXPORT_CONFIG))
    # An exported model (checked above) is replaced by two renames, never deleted first: a kill
    # leaves the old model or the new one under `path` (the old one at most aside, under .old-export).
    old = f"{path.rstrip(os.sep)}.old-export"
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(path):
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


# ================================================================================================
# denoise_image as one TensorFlow graph: a buffer file's layers in, the denoised frame out.
# Each step names the NumPy function of the command line's path it computes; the transforms of
# utilities.py that take tensors too (demodulate_albedo, CalcGrad, specular_features, the inverses
# of eq. 4) are used as they are, the few that take NumPy arrays only are written here with
# TensorFlow's operations.
# ================================================================================================

def _finite(x):
    """kpcnlib.numeric.finite: non-finite values set to 0 (same dtype)."""
    return tf.where(tf.math.is_finite(x), x, tf.zeros_like(x))


def _to_float32(x):
    """kpcnlib.numeric.to_float32: clamped to float32's range, so an overflow never becomes Inf."""
    return tf.cast(tf.clip_by_value(x, -FLOAT32_MAX, FLOAT32_MAX), tf.float32)


def _channel_mean(x):
    """The mean over the last axis of 3 channels, summed in NumPy's order, keeping the axis."""
    return ((x[..., 0:1] + x[..., 1:2]) + x[..., 2:3]) / 3.0


def _exposure(default):
    """kpcnlib.exposure.exposure_for on H x W x 3 float32 (non-finite values already 0): the power of
    two that brings the 90th percentile of the luminance to about EXPOSURE_TARGET, clamped to
    +-EXPOSURE_LIMIT stops, 1 for a black (or empty) frame; float64 scalar. The percentile is
    np.percentile's linear interpolation on the float32 luminances."""
    colour = tf.cast(default, tf.float64)
    luminance = sum(colour[..., i] * w for i, w in enumerate(LUMINANCE_WEIGHTS))
    values = tf.sort(tf.reshape(tf.cast(luminance, tf.float32), [-1]))
    count = tf.size(values)
    values = tf.concat([values, [0.0]], 0)   # so the gathers below are valid for an empty frame
    virtual = tf.cast(count - 1, tf.float64) * (EXPOSURE_PERCENTILE / 100)
    below = tf.maximum(tf.cast(tf.floor(virtual), tf.int32), 0)
    above = tf.minimum(below + 1, tf.maximum(count - 1, 0))
    gamma = tf.cast(virtual - tf.cast(below, tf.float64), tf.float32)
    a, b = values[below], values[above]
    level = tf.where(gamma >= 0.5, b - (b - a) * (1 - gamma), a + (b - a) * gamma)   # NumPy's _lerp
    level = tf.cast(level, tf.float64)
    ratio = EXPOSURE_TARGET / tf.where(level > 0, level, 1.0)
    stops = tf.clip_by_value(tf.round(tf.math.log(ratio) / math.log(2.0)), -EXPOSURE_LIMIT, EXPOSURE_LIMIT)
    usable = (count > 0) & (level > 0) & tf.math.is_finite(level)
    return tf.where(usable, tf.pow(tf.constant(2.0, tf.float64), stops), tf.constant(1.0, tf.float64))


def _reflect_index(index, size):
    """kpcnlib.tiling.reflect_index: symmetric reflection into [0, size), for pads of any width."""
    period = 2 * size
    index = tf.math.floormod(index, period)
    return tf.where(index >= size, period - 1 - index, index)


def _network_inputs(layers: dict, config: Config, depth_scale) -> dict:
    """utilities.make_network_inputs on tensors (float64 inside; float32 out) with the frame's
    depth scale: diffInput, specInput H x W x 27 (format §2 order), albedo H x W x 3."""
    f64 = {name: _finite(tf.cast(layers[name], tf.float64)) for name in layers}
    if config.decomposition == "none":
        # utilities.merge_components: the colour variance is defaultVariance (a file without it passes
        # diffuseVariance + specularVariance in its place, which is what merge_components uses then)
        f64["specular"], f64["specularVariance"] = f64["default"], f64["defaultVariance"]
        f64["diffuse"], f64["diffuseVariance"] = tf.zeros_like(f64["default"]), tf.zeros_like(f64["diffuseVariance"])
    elif config.decomposition != "diffuse-specular":
        raise ValueError(f"unknown decomposition '{config.decomposition}' (expected one of {utilities.DECOMPOSITIONS})")
    albedo = tf.maximum(f64["albedo"], 0.0)
    # utilities.normalize_depth with the whole frame's scale
    scale = tf.where(depth_scale > 0, depth_scale, 1.0)
    depth = tf.where(depth_scale > 0, tf.maximum(f64["depth"], 0.0) / scale, 0.0)
    depth_variance = tf.where(depth_scale > 0, f64["depthVariance"] / scale ** 2, 0.0)
    grad = utilities.CalcGrad
    shared = [grad(f64["normal"]), f64["normalVariance"], grad(depth), depth_variance, grad(albedo),
              f64["albedoVariance"]]

    def component(colour, gradient, variance):
        return _to_float32(tf.concat([colour] + shared + [gradient, variance], axis=-1))

    diffuse = utilities.demodulate_albedo(f64["diffuse"], albedo)
    # utilities.demodulated_diffuse_variance (eq. 5), which takes NumPy arrays only
    diffuse_variance = f64["diffuseVariance"] * _channel_mean((albedo + utilities.EPSILON) ** -2.0)
    return {"diffInput": component(diffuse, grad(diffuse), diffuse_variance),
            "specInput": component(*utilities.specular_features(f64["specular"], f64["specularVariance"],
                                                                config.specularVarianceMode)),
            "albedo": _to_float32(albedo)}


def denoise_buffers(components: dict, config: Config, layers: dict, converged_passthrough=True) -> dict:
    """kpcnlib.tiling.denoise_image(exposure="auto") in TensorFlow operations, on one frame in one
    untiled pass (memory grows with the frame; the command line tiles): the graph of the
    SavedModel's denoise_buffers endpoint.

    components: {"diffuse", "specular"}: window [1, h, w, 27] -> [1, h-k+1, w-k+1, 3] (the networks
    and their reconstruction). layers: the twelve layers of format §1 by name (BUFFER_INPUTS),
    H x W x 3 or H x W x 1 float32. `defaultVariance` is used where the command line uses it, in
    the test for converged pixels only: for a file without it, diffuseVariance + specularVariance
    in its place gives the command line's result. converged_passthrough: bool (scalar).

    Steps, as denoise_image: non-finite values to 0 (as read_buffers); the exposure rule
    (kpcnlib.exposure, 'auto') from the noisy colour, radiance x s and variances x s^2 clamped to
    float32's range; symmetric reflection by m = config.receptiveRadius (one more row and column
    at the top and left for the gradients); eq. 6 on the padded frame with the frame's depth
    scale; both networks; the crop to H x W; converged pixels (tiling.converged_pixels, when
    asked) keep their noisy value; eq. 4 in float64 with the MAX_LOG_SPECULAR clamp; the exposure
    undone (exact: a power of two).
    Returns {"default", "diffuse", "specular": H x W x 3 float32 linear (the layers of
    denoiser.py's output file), "exposure": float32 scalar}."""
    default = layers["default"]
    shape = tf.shape(default)
    checks = [tf.debugging.assert_equal(tf.shape(layers[name])[:2], shape[:2],
                                        message=f"{name}: not the size of default (height, width)")
              for name in BUFFER_INPUTS]
    with tf.control_dependencies(checks):
        layers = {name: _finite(tf.identity(layers[name])) for name in BUFFER_INPUTS}
    # kpcnlib.exposure.expose on the frame
    factor = _exposure(layers["default"])
    for names, scale in ((RADIANCE_LAYERS, factor), (RADIANCE_VARIANCES, factor ** 2)):
        for name in names:
            layers[name] = tf.clip_by_value(layers[name] * tf.cast(scale, tf.float32), -FLOAT32_MAX, FLOAT32_MAX)
    height, width = shape[0], shape[1]
    m, half, c = config.receptiveRadius, config.reconPatchSize // 2, config.outputChannels
    rows = _reflect_index(tf.range(-m - 1, height + m), height)
    cols = _reflect_index(tf.range(-m - 1, width + m), width)
    padded = {name: tf.gather(tf.gather(layers[name], rows, axis=0), cols, axis=1) for name in BUFFER_INPUTS}
    depth_scale = tf.reduce_max(tf.maximum(tf.cast(layers["depth"], tf.float64), 0.0))   # tiling.image_depth_scale
    features = _network_inputs(padded, config, depth_scale)
    inner = lambda t: t[1 + m:1 + m + height, 1 + m:1 + m + width]  # noqa: E731  the frame's pixels
    # tiling.converged_pixels
    zero = lambda name: tf.equal(layers[name][..., 0], 0)  # noqa: E731
    converged = (zero("defaultVariance") & zero("diffuseVariance") & zero("specularVariance")
                 & tf.reduce_any(tf.not_equal(layers["default"], 0), axis=-1)
                 & tf.convert_to_tensor(converged_passthrough, tf.bool))[..., None]
    out = {}
    for name, key in (("diffuse", "diffInput"), ("specular", "specInput")):
        valid = components[name](features[key][None, 1:, 1:])[0]
        result = valid[m - half:m - half + height, m - half:m - half + width]
        out[name] = tf.where(converged, inner(features[key])[..., :c], result)
    # tiling._recombine: eq. 4 in float64, back to the frame's own brightness
    albedo = tf.cast(inner(features["albedo"]), tf.float64)
    diffuse_linear = utilities.ApplyAlbedo(tf.cast(out["diffuse"], tf.float64), albedo)
    specular_linear = utilities.exp_transform(tf.minimum(tf.cast(out["specular"], tf.float64), kpcn.MAX_LOG_SPECULAR))
    final = tf.where(converged, tf.cast(layers["default"], tf.float64), diffuse_linear + specular_linear)
    return {"default": _to_float32(final / factor), "diffuse": _to_float32(diffuse_linear / factor),
            "specular": _to_float32(specular_linear / factor), "exposure": tf.cast(factor, tf.float32)}


class ExportedDenoiser:
    """A model exported by export_saved_model, loaded with tf.saved_model.load, for denoise_image."""

    def __init__(self, path: str):
        config_path = os.path.join(path, EXPORT_CONFIG)
        if not os.path.exists(os.path.join(path, "saved_model.pb")):
            raise WeightsError(f"{path}: a folder, but not an exported model (no saved_model.pb)")
        if not os.path.exists(config_path):
            raise WeightsError(f"{path}: no {EXPORT_CONFIG} in the exported model")
        self.config = Config.load(config_path)
        self.precision = self.config.precision
        try:
            self.module = tf.saved_model.load(path)
        except Exception as e:  # TensorFlow raises several types for a damaged SavedModel
            raise WeightsError(f"{path}: cannot be loaded as a SavedModel ({str(e).splitlines()[0]})") from e

    def component(self, name: str):
        return getattr(self.module, name)

    def __call__(self, data: dict, training: bool = False) -> dict:
        return self.module.serve(diffInput=data["diffInput"], specInput=data["specInput"], albedo=data["albedo"])
