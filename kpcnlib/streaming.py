"""A component network run down a frame's rows as a stream: every convolution computed once.

Tiles pay for their overlap: a tile's window is the tile grown by the receptive radius m (28 px)
on each side, so at 256-px tiles a third of the network's work is on pixels another tile also
computes (1 - t^2 / (t + 2m)^2). A stream has no such overlap. The frame, extended by m on every
side (kpcnlib.tiling's reflection), goes through the network a strip of s rows at a time at its
full width. Each 5x5 convolution (halo h = 2) is VALID in the rows and SAME in the columns, and
keeps the last 2h rows of its input from the strip before as its `tail`, so it computes each output
row once: s input rows in, s output rows out, h rows later. (The network's last, VALID layers,
model.FeedForward, are VALID in the columns too, as in the network.) The kernel application (eq. 2-3,
model.ApplyKernel) reads each output pixel's own logits and the noisy colour around it: the colour
comes through a delay line, and logits are kept between strips only where the network's output
is wider than the kernel's region (config.outputTrim t < k // 2: 2 (k // 2 - t) rows; none by
default, where the 441-channel logits are never copied). A stream's outputs lag its inputs by
exactly m rows (t rows of outputs wait in a tail for that).

Exactness: the tails start as zeros, as if the frame began with zero rows above the stream's first
row. That changes only the first m output rows of a stream (2 rows per convolution, k // 2 for the
kernel), which are discarded: a stream started at extended row a gives every output row from a + m
on equal to one untiled pass (tests/test_streaming.py). A stream that starts at the top of the
extended frame (a = 0) thus gives the frame from its first row, as tiles do.

Shapes are NHWC: strips [1, s, We, 27] in, [1, s, We - 2 (k // 2), 3] float32 out (We: the
extended width W + 2m); the logits [1, s + 2 (k // 2 - t), We - 2t, k^2].
"""

from __future__ import annotations

import keras
import tensorflow as tf

import model as kpcn
from initialize import Config

__all__ = ["ComponentStream", "TracedFromTheSecondCall"]


class TracedFromTheSecondCall:
    """A function run eagerly on its first call and through its tf.function from the second on.

    Tracing both networks costs more than a 256^2 frame's whole computation on a fast CPU (1.2 s a
    component measured here, against ~0.25 s of convolutions on AMX), and eager execution gives
    the same values with the same kernels. A traced graph is faster per call (the convolution, bias
    and ReLU fused), so a frame of several windows, or a batch of frames, traces it once, at its
    second call."""

    def __init__(self, function, **tf_function_options):
        self.eager, self.traced = function, tf.function(function, **tf_function_options)
        self.calls = 0

    def __call__(self, *arguments):
        self.calls += 1
        return (self.eager if self.calls == 1 else self.traced)(*arguments)


class ComponentStream:
    """One component network (model.FeedForward) and its reconstruction (model.reconstruct_component)
    on a stream of strips of `strip` rows of an extended frame `width` pixels wide.

    reset() starts a new stream; step(rows) takes the next [1, strip, width, 27] input rows and
    returns the [1, strip, width - 2 (k // 2), 3] float32 outputs for the rows `config.receptiveRadius`
    above them (the first of a stream's outputs are of rows before it started: discard them).
    The step is traced once per (strip, width)."""

    def __init__(self, network: keras.Model, config: Config, strip: int, width: int):
        self.convolutions = [layer for layer in network.layers if isinstance(layer, keras.layers.Conv2D)]
        if len(self.convolutions) != config.numLayers or any(
                layer.kernel_size != (config.kernelSize, config.kernelSize) or layer.strides != (1, 1)
                for layer in self.convolutions):
            raise ValueError(f"{network.name}: not a chain of {config.numLayers} {config.kernelSize}x"
                             f"{config.kernelSize} stride-1 convolutions")
        self.config, self.strip, self.width = config, strip, width
        self.halo = config.kernelSize // 2
        self.kernel_half = config.reconPatchSize // 2
        self.trim = config.outputTrim
        self.kpcn = config.model == "KPCN"
        c = config.outputChannels
        # the rows each stage keeps from the strip before: each convolution 2h rows of its input (the
        # network's last, VALID layers are VALID in the columns too, each 2h narrower: model.FeedForward)
        self._shapes, self._dtypes, w = [], [], width
        for layer in self.convolutions:
            self._shapes.append((1, 2 * self.halo, w, layer.kernel.shape[2]))
            self._dtypes.append(layer.compute_dtype)
            w -= 2 * self.halo if layer.padding == "valid" else 0
        if w != width - 2 * self.trim:
            raise ValueError(f"{network.name}: its output is not {self.trim} px narrower on each side (config.outputTrim)")
        if self.kpcn:
            # the logits of 2 (half - t) rows before (0 by default: the logits are the kernel's region),
            # the noisy colour of the L h + 2 half rows before, and t rows of outputs
            self._shapes += [(1, 2 * (self.kernel_half - self.trim), w, config.finalLayerSize),
                             (1, config.numLayers * self.halo + 2 * self.kernel_half, width, c),
                             (1, self.trim, width - 2 * self.kernel_half, c)]
            self._dtypes += [self.convolutions[-1].compute_dtype, "float32", "float32"]
        self._step = TracedFromTheSecondCall(self._step_graph)
        self.reset()

    def reset(self) -> None:
        """A new stream: every tail zero."""
        self.tails = tuple(tf.zeros(shape, dtype) for shape, dtype in zip(self._shapes, self._dtypes))

    def step(self, rows: tf.Tensor) -> tf.Tensor:
        out, self.tails = self._step(self.tails, rows)
        return out

    def _convolve(self, layer, tail, x):
        """One 5x5 convolution on the rows [tail; x]: VALID in the rows (2h fewer), and in the
        columns as the layer is (SAME, or VALID: 2h fewer), as keras' Conv2D computes it (its compute
        dtype, bias, activation)."""
        rows = tf.concat([tail, tf.cast(x, tail.dtype)], axis=1)
        columns = self.halo if layer.padding == "same" else 0
        y = tf.nn.conv2d(rows, tf.cast(layer.kernel, rows.dtype), strides=1,
                         padding=[[0, 0], [0, 0], [columns, columns], [0, 0]])
        y = tf.nn.bias_add(y, tf.cast(layer.bias, rows.dtype))
        return layer.activation(y), rows[:, -2 * self.halo:]

    def _step_graph(self, tails, rows):
        c, half, t = self.config.outputChannels, self.kernel_half, self.trim
        x = tf.clip_by_value(rows, -kpcn.MAX_NETWORK_INPUT, kpcn.MAX_NETWORK_INPUT)   # as FeedForward
        new_tails = []
        for layer, tail in zip(self.convolutions, tails):
            x, kept = self._convolve(layer, tail, x)
            new_tails.append(kept)
        # x: [1, s, We - 2t, C], the rows L h above the input's
        if not self.kpcn:
            # DPCN: the last layer's output is the colour, cropped as crop_to_valid does
            return tf.cast(x[:, :, half - t:self.width - t - half], tf.float32), tuple(new_tails)
        logit_tail, colour_tail, output_tail = tails[-3:]
        # Only the logits of the output pixels are read (each pixel's own kernel), so with t = half
        # they go to the kernel application as they come, with no copy: its outputs are then t rows
        # early, and t rows of them (3 channels, not k^2) wait in output_tail.
        logits = tf.concat([logit_tail, x], axis=1) if logit_tail.shape[1] else x   # s + 2 (half - t) rows
        colour = tf.concat([colour_tail, rows[..., :c]], axis=1)                    # L h + 2 half + s rows
        out = kpcn.ApplyKernel(logits, colour[:, t:t + 2 * half + self.strip], trim=t)   # [1, s, We - 2 half, c]
        delayed = tf.concat([output_tail, out], axis=1) if t else out
        new_tails += [logits[:, logits.shape[1] - logit_tail.shape[1]:], colour[:, -colour_tail.shape[1]:],
                      delayed[:, self.strip:]]
        return delayed[:, :self.strip], tuple(new_tails)
