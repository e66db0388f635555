"""The KPCN / DPCN networks (the release's `model.py`; docs/format.md §3-4).

Two identical convolution stacks, one per component (diffuse, specular), read the 27-channel input
of eq. 6 and predict either a k x k kernel per pixel (KPCN, eq. 2-3) or the colour (DPCN, direct prediction, unnumbered in the paper)
in the component's transformed space; eq. 4 recombines the components into the final image.
Tensors are NHWC. For an H x W input the outputs cover the central (H-k+1) x (W-k+1) region,
for KPCN because each kernel needs its whole neighbourhood, for DPCN so both are compared alike;
the networks' last convolutions are VALID, so they compute that region and little more.
"""

from __future__ import annotations

import zlib

import keras
import tensorflow as tf

import metrics
import utilities
from initialize import Config, resolve_precision
from weighted_average import crop_to_valid, softmax_weighted_average

# Largest log-space specular value whose exp is finite in float32 (exp(88) = 1.7e38); only an
# unconstrained DPCN output can reach it, a KPCN output is a convex combination of its inputs.
MAX_LOG_SPECULAR = 88.0
# Network inputs are clamped to +-this inside FeedForward (stability guard, not in the paper): with
# |input| <= 1e10 nine layers of fan-in 2500 cannot overflow float32/bfloat16 for weights of the
# size training produces, so a float32-max firefly or variance cannot turn into Inf - Inf = NaN.
# The colour the kernels are applied to is not clamped. Typical inputs are far below it.
MAX_NETWORK_INPUT = 1e10


# The channels each --networkInputs compresses (format §2): those that carry the radiance's range.
COMPRESSED_CHANNELS = {"paper": (), "log-variance": ("colourVariance",),
                       "log-radiance": ("colour", "gradColour", "colourVariance")}


def compress_network_input(network_input, mode: str):
    """The network input [B, H, W, 27] as the networks see it with --networkInputs=mode ('paper'
    returns it unchanged; the others are not in the paper): each channel of COMPRESSED_CHANNELS[mode] in
    signed log, sign(x) log(1 + |x|) (log(1 + v~) for a variance, which is >= 0), the others as
    they are. A variance spans ten decades where the features span one or two: a firefly's v~ of
    1e8 scales a ReLU network's kernel logits to +-1e5, whose softmax is one-hot and has no
    gradient; a diffuse firefly's c~ of 1e5 does the same, less."""
    compressed = [utilities.INPUT_CHANNEL_LAYOUT[name] for name in COMPRESSED_CHANNELS[mode]]
    if not compressed:
        return network_input
    parts, at = [], 0
    for first, last in sorted(compressed):
        value = network_input[..., first:last]
        parts += [network_input[..., at:first], keras.ops.sign(value) * keras.ops.log1p(keras.ops.abs(value))]
        at = last
    return keras.ops.concatenate(parts + [network_input[..., at:]], axis=-1)


def FeedForward(config: Config, name: str, initialise: bool = True) -> keras.Model:
    """One component network: `numLayers` 5x5 convolutions, stride 1, SAME padding but for the last
    config.validLayers, which are VALID (format §4): [B, H, W, config.inputChannels] ->
    [B, H - 2 t, W - 2 t, config.finalLayerSize] with
    t = config.outputTrim. A VALID convolution computes the central values of the SAME one, and the
    trimmed border holds only outputs that the crop to the kernel's region (reconstruct_component)
    would drop: the outputs kept are those of the all-SAME network, for ~30% fewer operations.

    With config.networkInputs other than 'paper' the input is first compress_network_input's.
    Widths config.layers (27 -> 100 x 8 -> finalLayerSize), ReLU after each but the last,
    Glorot-uniform weights (seeded from config.seed, the network's name and the layer, so a run is
    reproducible) and zero biases; with initialise=False every weight is zero, for a model whose
    weights are loaded next (drawing 2.9 M random numbers a network is half of building the two).
    The output, [B, H - 2 t, W - 2 t, finalLayerSize], is in the compute dtype (bfloat16 under
    mixed_bfloat16, whose variables stay float32), or float32 with config.logitsPrecision = 'float32'.
    """
    policy = keras.mixed_precision.dtype_policy()
    inputs = keras.Input(shape=(None, None, config.inputChannels), name=f"{name}_input")
    x = keras.ops.clip(inputs, -MAX_NETWORK_INPUT, MAX_NETWORK_INPUT)
    x = compress_network_input(x, config.networkInputs)   # the paper's input unless --networkInputs
    widths = config.layers[1:]
    network_seed = zlib.crc32(f"{config.seed}/{name}".encode()) & 0x7FFFFFF
    first_valid = len(widths) - config.validLayers
    for index, width in enumerate(widths):
        last = index == len(widths) - 1
        # The last layer in float32 when asked (--logitsPrecision=float32): bfloat16 logits of
        # |z| ~ 30-100 are rounded to steps of 0.25-0.5, a 13-28% error on each kernel weight.
        dtype = "float32" if last and config.logitsPrecision == "float32" else policy
        x = keras.layers.Conv2D(width, config.kernelSize, padding="valid" if index >= first_valid else "same",
                                activation=None if last else "relu",
                                kernel_initializer=(keras.initializers.GlorotUniform(seed=network_seed + index)
                                                    if initialise else "zeros"),
                                bias_initializer="zeros",
                                dtype=dtype, name=f"{name}_conv{index + 1}")(x)
    # Otherwise the logits stay in the compute dtype (bfloat16 under mixed precision): ApplyKernel
    # widens them to float32 inside its softmax, which saves a float32 copy of 441 channels.
    return keras.Model(inputs, x, name=name)


def ApplyKernel(logits: tf.Tensor, colour: tf.Tensor, trim: int = 0) -> tf.Tensor:
    """Kernel prediction (eq. 2-3): softmax the central logits and apply them to the noisy colour.

    logits: [B, H - 2 trim, W - 2 trim, k*k] for an H x W input (trim: config.outputTrim for
    FeedForward's output); colour: [B, H, W, C].
    Returns [B, H-k+1, W-k+1, C] float32. Softmax and weighted sum run in float32.
    The crop, softmax and weighted_average are one call (weighted_average.softmax_weighted_average):
    the native op (CPU, implementation 'auto') fuses them, reading bfloat16 logits once with no
    float32 copy or softmax tensor in memory; the XLA path builds the float32 softmax
    [B, H-k+1, W-k+1, k*k].
    """
    return softmax_weighted_average(colour, logits, trim=trim)


def reconstruct_component(network_output: tf.Tensor, colour: tf.Tensor, config: Config) -> tf.Tensor:
    """A component's denoised colour in its transformed space, [B, H-k+1, W-k+1, 3] float32:
    ApplyKernel (eq. 2-3) for KPCN, the cropped network output for DPCN (direct prediction,
    unnumbered in the paper). network_output: FeedForward's
    [B, H - 2 t, W - 2 t, C] (t = config.outputTrim) for the [B, H, W, 3] colour."""
    if config.model == "KPCN":
        return ApplyKernel(network_output, colour, config.outputTrim)
    # DPCN: the network output [B, H - 2 t, W - 2 t, 3] cut to the same region
    return tf.cast(crop_to_valid(network_output, config.reconPatchSize - 2 * config.outputTrim), tf.float32)


def combine_components(diffuse: tf.Tensor, specular: tf.Tensor, albedo: tf.Tensor) -> tf.Tensor:
    """Eq. 4: c^ = (albedo + eps) * c^_diffuse + exp(min(c^_specular, 88)) - 1, all [B, h, w, 3] float32
    (the clamp: exp(88) is near float32's largest value, so an extreme log colour stays finite).

    The inverses of utilities.demodulate_albedo and utilities.log_transform, applied to tensors.
    """
    specular = tf.minimum(specular, MAX_LOG_SPECULAR)
    return utilities.ApplyAlbedo(diffuse, albedo) + utilities.exp_transform(specular)


def crop_to_output(t: tf.Tensor, config: Config) -> tf.Tensor:
    """A patch batch [B, P, P, C] cut to the output region [B, P-k+1, P-k+1, C], as float32."""
    return crop_to_valid(tf.cast(t, tf.float32), config.reconPatchSize)


def noisy_final(batch: dict, config: Config) -> tf.Tensor:
    """The noisy image of a batch on the output region (eq. 4 applied to the noisy components):
    diffInput, specInput [B, P, P, 27] -> [B, P-k+1, P-k+1, 3] float32."""
    c = config.outputChannels
    return combine_components(crop_to_output(batch["diffInput"][..., :c], config),
                              crop_to_output(batch["specInput"][..., :c], config),
                              crop_to_output(batch["albedo"], config))


def skips_diffuse_network(config: Config) -> bool:
    """Whether the diffuse network never runs: KPCN without the decomposition (--decomposition=none),
    whose diffuse component is zero everywhere (utilities.merge_components), as the tiling's skip of
    empty components does at evaluation. DPCN's network predicts colour itself and always runs."""
    return config.decomposition == "none" and config.model == "KPCN"


def EvaluateNetwork(data: dict[str, tf.Tensor], diffuseNetwork: keras.Model, specularNetwork: keras.Model,
                    config: Config, training: bool = False) -> dict[str, tf.Tensor]:
    """Both networks on a batch and eq. 4.

    data: diffInput, specInput [B, H, W, 27]; albedo [B, H, W, 3] (the noisy albedo).
    Returns diffuse, specular (transformed spaces) and final (linear radiance), each
    [B, H-k+1, W-k+1, 3] float32, on the central region (the crop of the targets). Without the
    decomposition (skips_diffuse_network) the diffuse output is zero and its network is not run.
    """
    k = config.reconPatchSize
    outputs = {}
    for component, network, key in (("diffuse", diffuseNetwork, "diffInput"),
                                    ("specular", specularNetwork, "specInput")):
        network_input = data[key]
        colour = network_input[..., 0:config.outputChannels]  # c~, channels 0-2 (format §2)
        if component == "diffuse" and skips_diffuse_network(config):
            # eq. 2 on a zero colour is zero whatever the kernel: the same output (and, with
            # unconnected gradients as zeros, the same training step) without half the convolutions
            outputs[component] = crop_to_valid(tf.zeros_like(colour, tf.float32), k)
            continue
        outputs[component] = reconstruct_component(network(network_input, training=training), colour, config)
    albedo = crop_to_valid(tf.cast(data["albedo"], tf.float32), k)
    outputs["final"] = combine_components(outputs["diffuse"], outputs["specular"], albedo)
    return outputs


def Loss(output: tf.Tensor, target: tf.Tensor, errorFunc: str = "L1",
         patchWeights: tf.Tensor | None = None) -> tf.Tensor:
    """Mean loss over all pixels and channels, float32; output, target [B, c, c, 3].

    L1: |x - r|; L2: (x - r)^2; relL2: (x - r)^2 / (r^2 + 0.01), the format §5 relMSE.
    patchWeights [B]: each patch's mean loss times its weight, then the mean over the batch
    (exposure_loss_weights); None: all 1.
    """
    output, target = tf.cast(output, tf.float32), tf.cast(target, tf.float32)
    difference = output - target
    if errorFunc == "L1":
        error = tf.abs(difference)
    elif errorFunc == "L2":
        error = tf.square(difference)
    elif errorFunc == "relL2":
        error = metrics.relative_squared_error(output, target)
    else:
        raise ValueError(f"unknown errorFunc '{errorFunc}' (expected L1, L2 or relL2)")
    if patchWeights is None:
        return tf.reduce_mean(error)
    return tf.reduce_mean(tf.reduce_mean(error, axis=[1, 2, 3]) * tf.cast(patchWeights, tf.float32))


# How each loss of linear colour scales with the exposure s: L1 as s, L2 as s^2, relL2 not at all
# (its denominator scales as s^2 too, up to the 0.01).
EXPOSURE_POWER = {"L1": 1.0, "L2": 2.0, "relL2": 0.0}


def exposure_loss_weights(exposure: tf.Tensor, error_func: str = "L1") -> tf.Tensor:
    """Patch weights [B] that undo the exposure augmentation's weighting of a loss of linear
    colour (the diffuse and the final loss): exposure [B] (2^k, utilities.patch_exposure) ->
    exposure^-p, p = EXPOSURE_POWER[error_func] (config.errorFunc). Without them a patch at +4 stops counts 16x in
    the L1 and one at -4 stops 1/16x (the mean weight over -4..+4 is 3.5). The specular loss is of
    log colour, nearly a shift for bright pixels and linear for dark ones, and keeps weight 1."""
    return tf.pow(tf.cast(exposure, tf.float32), -EXPOSURE_POWER[error_func])


class Denoiser(keras.Model):
    """The diffuse and specular networks as one Keras model (one weights file, one checkpoint).

    call(data) -> EvaluateNetwork(data, ...) outputs. Built under the dtype policy of config.precision
    (`precision`: the resolved one, initialize.resolve_precision). initialise=False: every weight
    zero (FeedForward), for a model whose weights are loaded next (denoiser.load_model).
    """

    def __init__(self, config: Config, initialise: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.config = config
        # The dtype policy applies to layers built while it is set; restore the caller's after.
        self.precision = resolve_precision(config.precision)   # 'auto' -> what this machine runs fast
        previous = keras.mixed_precision.dtype_policy()
        keras.mixed_precision.set_dtype_policy(self.precision)
        try:
            self.diffuseNetwork = FeedForward(config, "diffuse", initialise)
            self.specularNetwork = FeedForward(config, "specular", initialise)
        finally:
            keras.mixed_precision.set_dtype_policy(previous)
        self.built = True  # both networks are functional models, built with their inputs

    def call(self, data, training=False):
        return EvaluateNetwork(data, self.diffuseNetwork, self.specularNetwork, self.config, training)
