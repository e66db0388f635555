"""weighted_average (format §3) against a naive loop, exact small cases and gradients."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

import weighted_average as WA
from weighted_average import softmax_weighted_average, weighted_average

from conftest import ROOT

IMPLEMENTATIONS = ["native", "xla"]


def naive_weighted_average(image, weights):
    """out[b, y, x, c] = sum_{i,j} weights[b, y, x, i*k + j] * image[b, y+i, x+j, c], as a loop."""
    batch, height, width, channels = image.shape
    k = int(round(np.sqrt(weights.shape[-1])))
    out = np.zeros((batch, height - k + 1, width - k + 1, channels))
    for b in range(batch):
        for y in range(height - k + 1):
            for x in range(width - k + 1):
                for i in range(k):
                    for j in range(k):
                        out[b, y, x] += weights[b, y, x, i * k + j] * image[b, y + i, x + j].astype(np.float64)
    return out


def test_native_op_is_built():
    """`make test` builds it (native/build.py); without it everything silently runs on XLA."""
    assert WA.native_op() is not None, "native op missing: run `make native`"


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("k, batch, height, width, channels", [
    (1, 1, 4, 5, 3),
    (3, 2, 7, 5, 3),
    (5, 3, 9, 12, 3),
    (3, 1, 6, 11, 1),
    (5, 2, 8, 7, 4),
    (7, 1, 7, 9, 2),
])
def test_matches_naive_loop(k, batch, height, width, channels, implementation):
    rng = np.random.default_rng(k * 100 + channels)
    image = rng.normal(size=(batch, height, width, channels)).astype(np.float32)
    weights = rng.normal(size=(batch, height - k + 1, width - k + 1, k * k)).astype(np.float32)
    out = weighted_average(image, weights, implementation).numpy()
    assert out.shape == (batch, height - k + 1, width - k + 1, channels) and out.dtype == np.float32
    np.testing.assert_allclose(out, naive_weighted_average(image, weights), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_one_hot_kernel_returns_the_input_pixel(implementation):
    k = 5
    rng = np.random.default_rng(1)
    image = rng.random((2, 10, 9, 3)).astype(np.float32)
    ho, wo = 10 - k + 1, 9 - k + 1
    # Each output pixel picks a random tap (i, j) of its neighbourhood.
    taps = rng.integers(0, k * k, size=(2, ho, wo))
    weights = np.eye(k * k, dtype=np.float32)[taps]
    out = weighted_average(image, weights, implementation).numpy()
    b, y, x = np.meshgrid(np.arange(2), np.arange(ho), np.arange(wo), indexing="ij")
    expected = image[b, y + taps // k, x + taps % k]
    np.testing.assert_array_equal(out, expected)
    # The centre tap returns the centre pixel: the identity on the valid region.
    centre = np.zeros((2, ho, wo, k * k), np.float32)
    centre[..., (k * k) // 2] = 1
    np.testing.assert_array_equal(weighted_average(image, centre, implementation).numpy(), image[:, 2:-2, 2:-2])


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_gradients_match_finite_differences(implementation):
    rng = np.random.default_rng(2)
    image = tf.constant(rng.normal(size=(2, 6, 7, 2)), tf.float32)
    weights = tf.constant(rng.normal(size=(2, 4, 5, 9)), tf.float32)
    theoretical, numerical = tf.test.compute_gradient(lambda a, b: weighted_average(a, b, implementation),
                                                      [image, weights], delta=1e-2)
    for t, n in zip(theoretical, numerical):
        np.testing.assert_allclose(t, n, rtol=1e-3, atol=1e-3)


def test_gradients_match_autodiff_of_the_naive_formula():
    """The hand-written gradient against TensorFlow's own gradient of the k*k slice sum."""
    rng = np.random.default_rng(3)
    k = 5
    image = tf.constant(rng.normal(size=(2, 9, 8, 3)), tf.float32)
    weights = tf.constant(rng.normal(size=(2, 5, 4, k * k)), tf.float32)
    upstream = tf.constant(rng.normal(size=(2, 5, 4, 3)), tf.float32)

    def autodiff_reference(image, weights):
        return tf.add_n([weights[..., i * k + j, None] * image[:, i:i + 5, j:j + 4, :]
                         for i in range(k) for j in range(k)])

    grads = []
    for fn in (weighted_average, autodiff_reference):
        with tf.GradientTape() as tape:
            tape.watch([image, weights])
            loss = tf.reduce_sum(fn(image, weights) * upstream)
        grads.append(tape.gradient(loss, [image, weights]))
    for ours, reference in zip(*grads):
        np.testing.assert_allclose(ours.numpy(), reference.numpy(), rtol=1e-5, atol=1e-5)


def test_bfloat16_inputs_accumulate_in_float32():
    rng = np.random.default_rng(4)
    image = rng.random((1, 8, 8, 3)).astype(np.float32)
    weights = rng.random((1, 4, 4, 25)).astype(np.float32)
    bf_image, bf_weights = (tf.cast(tf.constant(a), tf.bfloat16) for a in (image, weights))
    out = weighted_average(bf_image, bf_weights)
    assert out.dtype == tf.float32
    # Exact reference on the bfloat16-rounded inputs: only float32 accumulation error remains.
    rounded = naive_weighted_average(tf.cast(bf_image, tf.float32).numpy(), tf.cast(bf_weights, tf.float32).numpy())
    np.testing.assert_allclose(out.numpy(), rounded, rtol=1e-6)
    with tf.GradientTape() as tape:
        tape.watch(bf_weights)
        loss = tf.reduce_sum(weighted_average(bf_image, bf_weights))
    assert tape.gradient(loss, bf_weights).dtype == tf.bfloat16


@pytest.mark.parametrize("jit", [False, True])
def test_works_inside_tf_function_and_xla(jit):
    rng = np.random.default_rng(5)
    image = tf.constant(rng.random((2, 7, 9, 3)), tf.float32)
    weights = tf.constant(rng.random((2, 5, 7, 9)), tf.float32)

    # The native op has no XLA kernel: jit-compiled code asks for the XLA implementation.
    implementation = "xla" if jit else "auto"

    @tf.function(jit_compile=jit)
    def value_and_grad(image, weights):
        with tf.GradientTape() as tape:
            tape.watch(weights)
            out = weighted_average(image, weights, implementation)
            loss = tf.reduce_sum(out ** 2)
        return out, tape.gradient(loss, weights)

    out, grad = value_and_grad(image, weights)
    expected = naive_weighted_average(image.numpy(), weights.numpy())
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-5)
    # d(sum out^2) / d weights[b, y, x, i*k + j] = 2 out[b, y, x] . image[b, y+i, x+j], as a loop
    k, naive_grad = 3, np.zeros(weights.shape)
    for i in range(k):
        for j in range(k):
            window = image.numpy()[:, i:i + expected.shape[1], j:j + expected.shape[2]]
            naive_grad[..., i * k + j] = 2 * (expected * window).sum(axis=-1)
    np.testing.assert_allclose(grad.numpy(), naive_grad, rtol=1e-4, atol=1e-5)


def test_auto_implementation_nests_restores_and_refuses_other_names():
    """What 'auto' means inside `with auto_implementation(...)` (an export traces with 'xla'): the
    innermost block's choice, the enclosing one's again after it, the default after an exception."""
    default = WA._resolve("auto")
    with WA.auto_implementation("xla"):
        assert WA._resolve("auto") == "xla" and WA._resolve("native") == "native"   # explicit names stay
        with WA.auto_implementation("native"):
            assert WA._resolve("auto") == "native"
        assert WA._resolve("auto") == "xla"
    with pytest.raises(KeyError):
        with WA.auto_implementation("xla"):
            raise KeyError("inside the block")
    assert WA._resolve("auto") == default
    with pytest.raises(ValueError, match="'native' or 'xla', got 'cuda'"):
        with WA.auto_implementation("cuda"):
            pass
    assert WA._resolve("auto") == default


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="k\\*k for an odd k"):
        weighted_average(tf.zeros([1, 6, 6, 3]), tf.zeros([1, 3, 3, 16]))
    with pytest.raises(ValueError, match="weights height 5 must be image height 6 - k \\+ 1 = 4"):
        weighted_average(tf.zeros([1, 6, 6, 3]), tf.zeros([1, 5, 4, 9]))
    with pytest.raises(ValueError, match="rank 4"):
        weighted_average(tf.zeros([6, 6, 3]), tf.zeros([1, 4, 4, 9]))


def softmax_reference(image, logits):
    k = int(round(np.sqrt(logits.shape[-1])))
    r = (k - 1) // 2
    central = logits[:, r:logits.shape[1] - r, r:logits.shape[2] - r].astype(np.float64)
    e = np.exp(central - central.max(-1, keepdims=True))
    return naive_weighted_average(image, e / e.sum(-1, keepdims=True))


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("k, shape", [(3, (2, 7, 6, 3)), (5, (1, 9, 11, 3)), (5, (2, 8, 7, 2)), (1, (1, 3, 4, 3))])
def test_softmax_weighted_average_matches_reference(k, shape, implementation):
    rng = np.random.default_rng(k)
    image = rng.normal(size=shape).astype(np.float32)
    logits = (3 * rng.normal(size=shape[:3] + (k * k,))).astype(np.float32)
    out = softmax_weighted_average(image, logits, implementation).numpy()
    np.testing.assert_allclose(out, softmax_reference(image, logits), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("trim", [0, 1, 2])
def test_native_softmax_gradients_match_xla(trim):
    """The native op's own gradient of the logits (KpcnSoftmaxWeightedAverageGrad) against XLA's
    autodiff-free loops, for logits covering the image (trim 0) or its kernel region only (trim 2)."""
    from weighted_average import native_op
    assert hasattr(native_op(), "kpcn_softmax_weighted_average_grad")   # the test is of the native gradient
    rng = np.random.default_rng(11)
    image = tf.constant(rng.normal(size=(2, 9, 8, 3)), tf.float32)
    logits = tf.constant(2 * rng.normal(size=(2, 9 - 2 * trim, 8 - 2 * trim, 25)), tf.float32)
    upstream = tf.constant(rng.normal(size=(2, 5, 4, 3)), tf.float32)
    grads = {}
    for implementation in IMPLEMENTATIONS:
        with tf.GradientTape() as tape:
            tape.watch([image, logits])
            loss = tf.reduce_sum(softmax_weighted_average(image, logits, implementation, trim=trim) * upstream)
        grads[implementation] = tape.gradient(loss, [image, logits])
    for native, xla in zip(grads["native"], grads["xla"]):
        np.testing.assert_allclose(native.numpy(), xla.numpy(), rtol=1e-4, atol=1e-6)
    border = 2 - trim   # logits outside the kernel's region get no gradient
    if border:
        assert not np.any(grads["native"][1].numpy()[:, :border]) and not np.any(grads["native"][1].numpy()[:, :, -border:])
    assert np.all(grads["native"][1].numpy()[:, border:logits.shape[1] - border, border:logits.shape[2] - border] != 0)


def test_native_softmax_reads_bfloat16_logits_in_float32():
    rng = np.random.default_rng(12)
    image = rng.random((1, 9, 9, 3)).astype(np.float32)
    logits = tf.cast(tf.constant(rng.normal(size=(1, 9, 9, 25)), tf.float32), tf.bfloat16)
    widened = tf.cast(logits, tf.float32).numpy()
    out = softmax_weighted_average(image, logits, "native")
    assert out.dtype == tf.float32
    np.testing.assert_allclose(out.numpy(), softmax_reference(image, widened), rtol=1e-5)
    with tf.GradientTape() as tape:
        tape.watch(logits)
        loss = tf.reduce_sum(softmax_weighted_average(image, logits, "native"))
    assert tape.gradient(loss, logits).dtype == tf.bfloat16


def test_softmax_weighted_average_refuses_logits_of_another_size():
    with pytest.raises(ValueError, match="logits cover 6x5 pixels, the image is 6x6"):
        softmax_weighted_average(tf.zeros([1, 6, 6, 3]), tf.zeros([1, 6, 5, 9]))


def test_unknown_implementation_is_refused():
    with pytest.raises(ValueError, match="implementation must be one of"):
        weighted_average(tf.zeros([1, 3, 3, 3]), tf.zeros([1, 1, 1, 9]), "cuda")


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_extreme_logits_and_colours_stay_finite(implementation):
    logits = np.zeros((1, 7, 7, 9), np.float32)
    logits[..., ::2], logits[..., 1::2] = 1e4, -1e4
    image = np.full((1, 7, 7, 3), 1e5, np.float32)
    image[0, 3, 3] = 3e38  # near the float32 maximum; its weight is one of the 1e4 logits
    out = softmax_weighted_average(image, logits, implementation).numpy()
    assert np.isfinite(out).all()
    # The five taps with logit 1e4 share the weight equally; pixels whose even tap reaches the
    # bright pixel give 3e38 / 5, still finite.
    np.testing.assert_allclose(out, softmax_reference(image, logits), rtol=1e-5)
    assert out.max() == pytest.approx(6e37, rel=1e-5)


def test_a_native_build_that_fails_is_one_line_and_leaves_the_xla_path(tmp_path):
    native = tmp_path / "native"
    native.mkdir()
    shutil.copy(os.path.join(ROOT, "native", "build.py"), native / "build.py")
    (native / "weighted_average_op.cc").write_text("this is not C++\n")
    result = subprocess.run([sys.executable, str(native / "build.py")], capture_output=True, text=True,
                            timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("native/build.py:")]
    assert len(lines) == 1 and "did not build" in lines[0] and "XLA" in lines[0]
    assert not any(p.name.endswith(".so") or ".tmp" in p.name for p in native.iterdir())


def test_native_softmax_and_its_gradient_are_bitwise_repeatable():
    """The same inputs give the same bits on every call, whatever memory the op's buffers get (a
    buffer's alignment once changed Eigen's exp on its first elements, and a stopped and resumed
    training run then ended with other weights than an uninterrupted one)."""
    rng = np.random.default_rng(5)
    image = tf.constant(rng.normal(size=(2, 13, 13, 3)), tf.float32)
    logits = tf.constant(3 * rng.normal(size=(2, 13, 13, 25)), tf.float32)
    upstream = tf.constant(rng.normal(size=(2, 9, 9, 3)), tf.float32)

    def run():
        with tf.GradientTape() as tape:
            tape.watch(logits)
            out = softmax_weighted_average(image, logits, "native")
            loss = tf.reduce_sum(out * upstream)
        return out.numpy(), tape.gradient(loss, logits).numpy()

    first = run()
    for _ in range(20):
        again = run()
        np.testing.assert_array_equal(again[0], first[0])
        np.testing.assert_array_equal(again[1], first[1])
