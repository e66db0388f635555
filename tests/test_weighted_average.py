"""weighted_average (SPEC section 3) against a naive loop, exact small cases and gradients."""

import numpy as np
import pytest
import tensorflow as tf

from weighted_average import weighted_average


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


@pytest.mark.parametrize("k, batch, height, width, channels", [
    (1, 1, 4, 5, 3),
    (3, 2, 7, 5, 3),
    (5, 3, 9, 12, 3),
    (3, 1, 6, 11, 1),
    (5, 2, 8, 7, 4),
    (7, 1, 7, 9, 2),
])
def test_matches_naive_loop(k, batch, height, width, channels):
    rng = np.random.default_rng(k * 100 + channels)
    image = rng.normal(size=(batch, height, width, channels)).astype(np.float32)
    weights = rng.normal(size=(batch, height - k + 1, width - k + 1, k * k)).astype(np.float32)
    out = weighted_average(image, weights).numpy()
    assert out.shape == (batch, height - k + 1, width - k + 1, channels) and out.dtype == np.float32
    np.testing.assert_allclose(out, naive_weighted_average(image, weights), rtol=1e-5, atol=1e-5)


def test_one_hot_kernel_returns_the_input_pixel():
    k = 5
    rng = np.random.default_rng(1)
    image = rng.random((2, 10, 9, 3)).astype(np.float32)
    ho, wo = 10 - k + 1, 9 - k + 1
    # Each output pixel picks a random tap (i, j) of its neighbourhood.
    taps = rng.integers(0, k * k, size=(2, ho, wo))
    weights = np.eye(k * k, dtype=np.float32)[taps]
    out = weighted_average(image, weights).numpy()
    b, y, x = np.meshgrid(np.arange(2), np.arange(ho), np.arange(wo), indexing="ij")
    expected = image[b, y + taps // k, x + taps % k]
    np.testing.assert_array_equal(out, expected)
    # The centre tap returns the centre pixel: the identity on the valid region.
    centre = np.zeros((2, ho, wo, k * k), np.float32)
    centre[..., (k * k) // 2] = 1
    np.testing.assert_array_equal(weighted_average(image, centre).numpy(), image[:, 2:-2, 2:-2])


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(2)
    image = tf.constant(rng.normal(size=(2, 6, 7, 2)), tf.float32)
    weights = tf.constant(rng.normal(size=(2, 4, 5, 9)), tf.float32)
    theoretical, numerical = tf.test.compute_gradient(weighted_average, [image, weights], delta=1e-2)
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

    @tf.function(jit_compile=jit)
    def value_and_grad(image, weights):
        with tf.GradientTape() as tape:
            tape.watch(weights)
            out = weighted_average(image, weights)
            loss = tf.reduce_sum(out ** 2)
        return out, tape.gradient(loss, weights)

    out, grad = value_and_grad(image, weights)
    np.testing.assert_allclose(out.numpy(), naive_weighted_average(image.numpy(), weights.numpy()), rtol=1e-5)
    assert grad.shape == weights.shape and np.isfinite(grad.numpy()).all()


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="k\\*k for an odd k"):
        weighted_average(tf.zeros([1, 6, 6, 3]), tf.zeros([1, 3, 3, 16]))
    with pytest.raises(ValueError, match="weights height 5 must be image height 6 - k \\+ 1 = 4"):
        weighted_average(tf.zeros([1, 6, 6, 3]), tf.zeros([1, 5, 4, 9]))
    with pytest.raises(ValueError, match="rank 4"):
        weighted_average(tf.zeros([6, 6, 3]), tf.zeros([1, 4, 4, 9]))
