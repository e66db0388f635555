"""The kernel application op of KPCN (eq. 3; docs/format.md §3).

    out[b, y, x, c] = sum_{i, j < k} weights[b, y, x, i*k + j] * image[b, y + i, x + j, c]

image [B, H, W, C], weights [B, H-k+1, W-k+1, k*k] -> out [B, H-k+1, W-k+1, C]. No normalisation
(the softmax of eq. 2 is applied by model.ApplyKernel).

The sum is accumulated over the k*k shifted views of the image, so no [B, H', W', k*k, C] patch
tensor is ever built: the forward pass holds the inputs and one [B, H', W', C] accumulator. Each
pass is an XLA-compiled function, so the k*k multiply-adds fuse into one loop over the output
(without XLA, TensorFlow would run 2*k*k separate kernels, about 6x slower). The gradient is
written by hand for the same reason: the automatic gradient of k*k slices pads each of them to
full size, which is k*k times the memory and was measured 200x slower. Both gradients are again
sums of shifted views:

    d image[b, Y, X, c] = sum_{i, j} weights[b, Y-i, X-j, i*k+j] * g[b, Y-i, X-j, c]
    d weights[b, y, x, i*k+j] = sum_c g[b, y, x, c] * image[b, y+i, x+j, c]

Inputs may be float32 or bfloat16; products are accumulated in float32 and the output is float32.

Two implementations of the forward pass, chosen by `implementation`:
  'xla'    the shifted sums above, XLA-compiled; runs anywhere, also inside jit_compile functions.
  'native' native/weighted_average_op.cc, a TensorFlow CPU op built by `make` (native/build.py):
           one pass over the weights, with the softmax of eq. 2 fused in for `softmax_weighted_average`
           (2.5x faster than XLA + tf.nn.softmax at 1 Mpx, k = 21, on the 2-core CPU). It has no
           XLA kernel, so code compiled with jit_compile must ask for 'xla'.
  'auto'   (default) 'native' when the library is built, KPCN_NATIVE is not 0 and there is no GPU,
           else 'xla'.
Both use the same hand-written gradients, except that the native softmax_weighted_average takes the
logits' gradient (the softmax's backward through d weights) from the native op
KpcnSoftmaxWeightedAverageGrad, one pass per output pixel with no [B, H', W', k*k] intermediate.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os

import tensorflow as tf

_LIBRARY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "native", "_weighted_average_op.so")
IMPLEMENTATIONS = ("auto", "native", "xla")


@functools.lru_cache(maxsize=None)
def native_op():
    """The loaded native op module, or None when it is not built or KPCN_NATIVE=0."""
    if os.environ.get("KPCN_NATIVE", "1") == "0" or not os.path.exists(_LIBRARY):
        return None
    return tf.load_op_library(_LIBRARY)


@functools.lru_cache(maxsize=None)
def _gpus() -> bool:
    return bool(tf.config.list_physical_devices("GPU"))


# What 'auto' means inside `auto_implementation(...)` (None: choose as the docstring says).
_AUTO_OVERRIDE: list[str] = []


@contextlib.contextmanager
def auto_implementation(implementation: str):
    """Make 'auto' mean `implementation` while the block runs, e.g. 'xla' when tracing a model
    for export (a SavedModel that uses the native op cannot be loaded without its library)."""
    if implementation not in ("native", "xla"):
        raise ValueError(f"auto_implementation: 'native' or 'xla', got '{implementation}'")
    _AUTO_OVERRIDE.append(implementation)
    try:
        yield
    finally:
        _AUTO_OVERRIDE.pop()


def _resolve(implementation: str) -> str:
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"weighted_average: implementation must be one of {IMPLEMENTATIONS}, got '{implementation}'")
    if implementation == "auto" and _AUTO_OVERRIDE:
        implementation = _AUTO_OVERRIDE[-1]
    if implementation == "auto":
        # The native op is a CPU kernel: with a GPU, the XLA implementation runs on the GPU instead.
        return "native" if native_op() is not None and not _gpus() else "xla"
    if implementation == "native" and native_op() is None:
        raise RuntimeError(f"weighted_average: the native op is not built ({_LIBRARY}); run `make native`")
    return implementation


def crop_to_valid(tensor: tf.Tensor, k: int) -> tf.Tensor:
    """The central (H-k+1) x (W-k+1) region of a [B, H, W, C] tensor."""
    r = (k - 1) // 2
    return tensor[:, r:tf.shape(tensor)[1] - r, r:tf.shape(tensor)[2] - r, :]


def kernel_size(weights: tf.Tensor) -> int:
    """The odd kernel side k of a [B, H', W', k*k] weights tensor (from its static last axis)."""
    kk = weights.shape[-1]
    if kk is None:
        raise ValueError("weighted_average: the last axis of weights (k*k) must be known statically")
    k = math.isqrt(kk)
    if k * k != kk or k % 2 == 0:
        raise ValueError(f"weighted_average: the last axis of weights must be k*k for an odd k, got {kk}")
    return k


@tf.function(jit_compile=True)
def _shifted_sum(image: tf.Tensor, weights: tf.Tensor) -> tf.Tensor:
    """sum_{i,j} weights[..., i*k+j, None] * image[:, i:i+H', j:j+W', :] (the forward pass)."""
    k = kernel_size(weights)
    height, width = tf.shape(weights)[1], tf.shape(weights)[2]
    out = tf.zeros(tf.concat([tf.shape(weights)[:3], tf.shape(image)[3:]], axis=0), tf.float32)
    for i in range(k):
        for j in range(k):
            out += weights[..., i * k + j, None] * image[:, i:i + height, j:j + width, :]
    return out


@tf.function(jit_compile=True)
def _weights_gradient(image: tf.Tensor, grad: tf.Tensor, k: int) -> tf.Tensor:
    """d weights [B, H', W', k*k] = sum_c grad * shifted image."""
    height, width = tf.shape(grad)[1], tf.shape(grad)[2]
    planes = [tf.reduce_sum(grad * image[:, i:i + height, j:j + width, :], axis=-1)
              for i in range(k) for j in range(k)]
    return tf.stack(planes, axis=-1)


@tf.function(jit_compile=True)
def _image_gradient(weights: tf.Tensor, grad: tf.Tensor) -> tf.Tensor:
    """d image [B, H, W, C]: the forward sum run backwards, over views of zero-padded inputs."""
    k = kernel_size(weights)
    pad = [[0, 0], [k - 1, k - 1], [k - 1, k - 1], [0, 0]]
    weights_padded, grad_padded = tf.pad(weights, pad), tf.pad(grad, pad)
    height, width = tf.shape(grad)[1] + k - 1, tf.shape(grad)[2] + k - 1  # the image size
    out = tf.zeros(tf.concat([[tf.shape(grad)[0], height, width], tf.shape(grad)[3:]], axis=0), tf.float32)
    for i in range(k):
        for j in range(k):
            y, x = k - 1 - i, k - 1 - j
            out += (weights_padded[:, y:y + height, x:x + width, i * k + j, None]
                    * grad_padded[:, y:y + height, x:x + width, :])
    return out


def _weighted_average_f32(image: tf.Tensor, weights: tf.Tensor, implementation: str) -> tf.Tensor:
    @tf.custom_gradient
    def forward(image, weights):
        k = kernel_size(weights)

        def gradient(grad):
            grad = tf.cast(grad, tf.float32)
            return _image_gradient(weights, grad), _weights_gradient(image, grad, k)

        if implementation == "native":
            return native_op().kpcn_weighted_average(image, weights, crop=0, normalize=False), gradient
        return _shifted_sum(image, weights), gradient

    return forward(image, weights)


def softmax_weighted_average(image: tf.Tensor, logits: tf.Tensor, implementation: str = "auto",
                             trim: int = 0) -> tf.Tensor:
    """weighted_average(image, softmax(central crop of logits)): eq. 2 and 3 (model.ApplyKernel).

    image: [B, H, W, C]; logits: [B, H - 2 trim, W - 2 trim, k*k] (float32 or bfloat16), one
    kernel per pixel of the image's central region of that size (trim = 0: one per image pixel;
    model.FeedForward's output lacks config.outputTrim a side), of which the central
    (H-k+1) x (W-k+1) are used. Returns [B, H-k+1, W-k+1, C] float32; the softmax is taken in
    float32. The native implementation never builds the softmax tensor; its gradient recomputes it.
    """
    image = tf.cast(tf.convert_to_tensor(image), tf.float32)
    logits = tf.convert_to_tensor(logits)
    k = kernel_size(logits)
    if image.shape.rank != 4 or logits.shape.rank != 4:
        raise ValueError(f"softmax_weighted_average: image and logits must be rank 4, got {image.shape} and {logits.shape}")
    r = (k - 1) // 2 - trim   # the crop of the logits to the kernel's region
    if r < 0:
        raise ValueError(f"softmax_weighted_average: trim {trim} is more than the kernel's margin {(k - 1) // 2}")
    if image.shape[1:3].is_fully_defined() and logits.shape[1:3].is_fully_defined() \
            and (image.shape[1] - 2 * trim, image.shape[2] - 2 * trim) != tuple(logits.shape[1:3]):
        raise ValueError(f"softmax_weighted_average: logits cover {logits.shape[1]}x{logits.shape[2]} pixels, "
                         f"the image is {image.shape[1]}x{image.shape[2]}: they must be the image less {trim} a side")
    if _resolve(implementation) == "xla":
        return weighted_average(image, tf.nn.softmax(tf.cast(crop_to_valid(logits, 2 * r + 1), tf.float32)), "xla")

    @tf.custom_gradient
    def forward(image, logits):
        def gradient(grad):
            grad = tf.cast(grad, tf.float32)
            weights = tf.nn.softmax(tf.cast(crop_to_valid(logits, 2 * r + 1), tf.float32))
            op = native_op()
            if hasattr(op, "kpcn_softmax_weighted_average_grad"):   # absent from a library built before it
                # the same as below in one pass, with no k*k tensor but its output (a training step
                # needs only this: the image's gradient, unused there, is pruned from the graph)
                d_logits = op.kpcn_softmax_weighted_average_grad(image, logits, grad, crop=r)
            else:
                d_weights = _weights_gradient(image, grad, k)
                # softmax backward: dz = w * (dw - sum_q w dw); then the crop's gradient pads with 0
                d_crop = weights * (d_weights - tf.reduce_sum(weights * d_weights, axis=-1, keepdims=True))
                d_logits = tf.pad(d_crop, [[0, 0], [r, r], [r, r], [0, 0]])
            return _image_gradient(weights, grad), tf.cast(d_logits, logits.dtype)

        out = native_op().kpcn_weighted_average(image, logits, crop=r, normalize=True)
        return out, gradient

    return forward(image, logits)


def weighted_average(image: tf.Tensor, weights: tf.Tensor, implementation: str = "auto") -> tf.Tensor:
    """Apply per-pixel k x k kernels: eq. 3, the weighted average of each pixel's neighbourhood (format §3).

    image: [B, H, W, C] float32 or bfloat16. weights: [B, H-k+1, W-k+1, k*k], k odd.
    implementation: 'auto', 'native' or 'xla' (module docstring).
    Returns [B, H-k+1, W-k+1, C] float32. Gradients flow to both inputs (returned in their dtypes).
    """
    image = tf.convert_to_tensor(image)
    weights = tf.convert_to_tensor(weights)
    if image.shape.rank != 4 or weights.shape.rank != 4:
        raise ValueError(f"weighted_average: image and weights must be rank 4, got {image.shape} and {weights.shape}")
    k = kernel_size(weights)
    for axis, name in ((1, "height"), (2, "width")):
        if image.shape[axis] is not None and weights.shape[axis] is not None \
                and weights.shape[axis] != image.shape[axis] - k + 1:
            raise ValueError(f"weighted_average: weights {name} {weights.shape[axis]} must be image {name} "
                             f"{image.shape[axis]} - k + 1 = {image.shape[axis] - k + 1} (k = {k})")
    # The casts sit outside the custom gradient, so TensorFlow casts the gradients back.
    return _weighted_average_f32(tf.cast(image, tf.float32), tf.cast(weights, tf.float32), _resolve(implementation))
