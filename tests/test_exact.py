"""Checks against hand-computed values and brute-force references, each of which a plausible wrong
implementation fails (the README's Reliability section says which)."""

import ast
import os

import numpy as np
import pytest
import tensorflow as tf

import denoiser
import initialize
import metrics
import model as M
import utilities as U
import weighted_average as W
from conftest import ROOT
from helpers import random_layers
from initialize import Config


# --- metrics: hand-computed ------------------------------------------------------------------------

def test_relmse_by_hand_with_epsilon_0_01():
    x = np.array([[[1.0, 0.0, 2.0]]])
    r = np.array([[[0.5, 0.1, 2.0]]])
    # ((0.5)^2 / (0.25 + 0.01) + (0.1)^2 / (0.01 + 0.01) + 0) / 3 = (0.961538... + 0.5) / 3
    assert metrics.relmse(x, r) == pytest.approx((0.25 / 0.26 + 0.01 / 0.02) / 3, rel=1e-12)
    assert metrics.RELMSE_EPSILON == 0.01


def relmse_written_again(source: str) -> list[int]:
    """Lines where code writes relMSE's denominator itself: a square plus 0.01, or RELMSE_EPSILON."""
    def square(node):
        return ((isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "square")
                or (isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Pow, ast.Mult))))

    found = []
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add) and isinstance(node.right, ast.Constant)
                and node.right.value == 0.01 and square(node.left)) or (isinstance(node, (ast.Name, ast.Attribute)) and
                                                  getattr(node, "id", getattr(node, "attr", "")) == "RELMSE_EPSILON"):
            found.append(node.lineno)
    return sorted(found)


def test_relmse_has_one_definition_that_the_loss_validation_and_reports_use():
    rng = np.random.default_rng(0)
    x, r = rng.uniform(0, 3, (2, 6, 6, 3)), rng.uniform(0, 3, (2, 6, 6, 3))
    # the training loss relL2 (on tensors) and the metric (on arrays) are the same formula
    loss = float(M.Loss(tf.constant(x, tf.float32), tf.constant(r, tf.float32), "relL2"))
    assert loss == pytest.approx(metrics.relmse(x, r), rel=1e-5)
    np.testing.assert_allclose(metrics.relative_squared_error(tf.constant(x), tf.constant(r)).numpy(),
                               metrics.relative_squared_error(x, r))
    # no other project file writes the formula again
    for folder, _, names in os.walk(ROOT):
        relative = os.path.relpath(folder, ROOT)
        if relative.startswith((".", "tests")):
            continue
        for name in names:
            path = os.path.join(folder, name)
            if name.endswith(".py") and os.path.relpath(path, ROOT) != "metrics.py":
                assert not relmse_written_again(open(path).read()), path
    assert relmse_written_again("e = (x - r) ** 2 / (np.square(r) + 0.01)\nf = RELMSE_EPSILON\n"
                                "g = a / (r * r + 0.01)\nh = x / (x + 0.01)\n") == [1, 2, 3]


def test_psnr_and_mse_by_hand_on_the_ldr_image():
    r = np.zeros((2, 2, 3))
    x = np.zeros((2, 2, 3))
    x[0, 0, 0] = 0.5 ** 2.2            # displays as 0.5 after the gamma of the LDR transform
    x[1, 1, 2] = 7.0                   # clipped to 1 before the gamma
    expected_mse = (0.25 + 1.0) / 12
    assert metrics.mse(x, r) == pytest.approx(expected_mse, rel=1e-9)
    assert metrics.psnr(x, r) == pytest.approx(10 * np.log10(1 / expected_mse), rel=1e-9)
    assert metrics.psnr(r, r) == float("inf")


def test_ssim_is_computed_on_the_ldr_image():
    rng = np.random.default_rng(0)
    r = rng.random((16, 16, 3)) * 4          # HDR values above 1
    x = r * 1.5                              # brighter, but both clip to the same LDR image where r > 1
    from skimage.metrics import structural_similarity
    expected = structural_similarity(np.clip(x, 0, 1) ** (1 / 2.2), np.clip(r, 0, 1) ** (1 / 2.2),
                                     channel_axis=-1, data_range=1.0)
    assert metrics.ssim(x, r) == pytest.approx(expected, rel=1e-12)
    assert metrics.ssim(r, r) == pytest.approx(1.0)


def test_edge_relmse_by_hand_on_one_bright_pixel():
    # a 4 x 5 grey reference, black but one pixel (2, 4) at 1 (LDR 1): central differences give
    # strength 1 at (2, 4) (one-sided in x) and at (3, 4) (one-sided in y), 0.5 at (2, 3) and (1, 4),
    # 0 elsewhere; 10% of 20 pixels is those two
    r = np.zeros((4, 5, 3))
    r[2, 4] = 1.0
    expected = np.zeros((4, 5), bool)
    expected[2:4, 4] = True
    np.testing.assert_array_equal(metrics.edge_pixels(r), expected)
    x = r.copy()
    x[3, 4] += 0.5                         # an error on an edge pixel
    x[0, 0] += 0.5                         # and one off the edges, which the edge relMSE leaves out
    # (2, 4) exact, (3, 4) 0.5^2 / (0^2 + 0.01) per channel: 6 values, 3 of them 25
    assert metrics.edge_relmse(x, r) == pytest.approx(3 * 0.25 / 0.01 / 6, rel=1e-12)
    assert metrics.relmse(x, r) == pytest.approx(6 * 25 / 60, rel=1e-12)
    assert metrics.all_metrics(x, r)["edgeRelMSE"] == metrics.edge_relmse(x, r)


def test_edge_relmse_against_a_loop():
    rng = np.random.default_rng(3)
    h, w = 13, 17
    r = rng.uniform(0, 1.5, (h, w, 3))       # some values above 1: clipped in the LDR image
    x = r + rng.normal(0, 0.2, (h, w, 3))
    luma = [[sum(wt * min(max(r[y, i, c], 0.0), 1.0) ** (1 / 2.2) for c, wt in enumerate((0.2126, 0.7152, 0.0722)))
             for i in range(w)] for y in range(h)]

    def difference(y, i, dy, dx):          # central inside, one-sided at the border
        before = (max(y - dy, 0), max(i - dx, 0))
        after = (min(y + dy, h - 1), min(i + dx, w - 1))
        steps = (after[0] - before[0]) + (after[1] - before[1])
        return (luma[after[0]][after[1]] - luma[before[0]][before[1]]) / steps

    strength = {(y, i): (difference(y, i, 0, 1) ** 2 + difference(y, i, 1, 0) ** 2) ** 0.5
                for y in range(h) for i in range(w)}
    count = -(-h * w // 10)                # ceil(10%)
    edges = sorted(strength, key=lambda p: -strength[p])[:count]
    expected = np.mean([(x[y, i, c] - r[y, i, c]) ** 2 / (r[y, i, c] ** 2 + 0.01) for y, i in edges for c in range(3)])
    assert int(metrics.edge_pixels(r).sum()) == count == 23
    assert metrics.edge_relmse(x, r) == pytest.approx(expected, rel=1e-10)
    own = metrics.edge_pixels(x)           # the estimate's edges are other pixels
    assert metrics.relmse(x[own], r[own]) != pytest.approx(expected, rel=1e-3)


# --- initialisation ---------------------------------------------------------------------------------

def test_glorot_uniform_weights_have_its_bound_and_standard_deviation():
    config = Config.defaults(numLayers=3, numKernels=64, precision="float32")
    network = M.FeedForward(config, "diffuse")
    for layer in network.layers:
        if not hasattr(layer, "kernel"):
            continue
        kernel = layer.kernel.numpy()
        k, _, fan_in_channels, fan_out_channels = kernel.shape
        fan_in, fan_out = k * k * fan_in_channels, k * k * fan_out_channels
        limit = np.sqrt(6 / (fan_in + fan_out))
        assert np.abs(kernel).max() <= limit * (1 + 1e-6)   # float32 rounding of the bound
        # uniform on [-limit, limit]: standard deviation limit / sqrt(3), mean 0 (all-zero weights fail)
        assert kernel.std() == pytest.approx(limit / np.sqrt(3), rel=0.03), layer.name
        assert abs(kernel.mean()) < 0.05 * limit
        assert not np.any(layer.bias.numpy())


# --- the patch pdf against a brute-force window sum ------------------------------------------------

def brute_force_pdf(layers, p, colour_term=True, normal_term=True):
    layers = {k: np.asarray(v, np.float64) for k, v in layers.items()}
    colour = (layers["diffuseVariance"][..., 0] + layers["specularVariance"][..., 0]) / (
        layers["default"].mean(axis=-1) ** 2 + 0.01)
    normal = layers["normalVariance"][..., 0]
    hardness = np.zeros(colour.shape)
    if colour_term:
        hardness += colour / colour.mean()
    if normal_term:
        hardness += normal / normal.mean()
    h, w = hardness.shape
    scores = np.array([[hardness[y:y + p, x:x + p].sum() for x in range(w - p + 1)] for y in range(h - p + 1)])
    return (1 - U.UNIFORM_SAMPLING_SHARE) * scores / scores.sum() + U.UNIFORM_SAMPLING_SHARE / scores.size


def test_patch_pdf_is_the_window_sum_of_both_terms():
    layers = random_layers(23, 19, seed=5)
    np.testing.assert_allclose(U.patch_sampling_pdf(layers, 7), brute_force_pdf(layers, 7), rtol=1e-9)
    # each term on its own: the other term constant (so its share is uniform) or zero (so it is left out)
    only_colour = dict(layers, normalVariance=np.zeros_like(layers["normalVariance"]))
    np.testing.assert_allclose(U.patch_sampling_pdf(only_colour, 7),
                               brute_force_pdf(only_colour, 7, normal_term=False), rtol=1e-9)
    only_normal = dict(layers, diffuseVariance=np.zeros_like(layers["diffuseVariance"]),
                       specularVariance=np.zeros_like(layers["specularVariance"]))
    np.testing.assert_allclose(U.patch_sampling_pdf(only_normal, 7),
                               brute_force_pdf(only_normal, 7, colour_term=False), rtol=1e-9)


def brute_force_patch_variance_pdf(layers, p):
    """Spatial variance over each window of log(1 + colour) and of the normals, each term / its mean."""
    colour = np.log1p(np.maximum(np.asarray(layers["default"], np.float64), 0))
    normal = np.asarray(layers["normal"], np.float64)
    h, w = colour.shape[:2]
    terms = [np.array([[image[y:y + p, x:x + p].reshape(-1, image.shape[-1]).var(axis=0).sum()
                        for x in range(w - p + 1)] for y in range(h - p + 1)]) for image in (colour, normal)]
    scores = sum(term / term.mean() for term in terms)
    return (1 - U.UNIFORM_SAMPLING_SHARE) * scores / scores.sum() + U.UNIFORM_SAMPLING_SHARE / scores.size


def test_patch_variance_pdf_is_the_spatial_variance_over_each_patch():
    layers = random_layers(21, 17, seed=6)
    pdf = U.patch_sampling_pdf(layers, 6, "patch-variance")
    np.testing.assert_allclose(pdf, brute_force_patch_variance_pdf(layers, 6), rtol=1e-7)
    # a flat frame has no spatial variation: uniform; a frame with one textured corner favours it
    flat = {k: np.ones_like(v) for k, v in layers.items()}
    np.testing.assert_allclose(U.patch_sampling_pdf(flat, 6, "patch-variance"), 1 / pdf.size)
    corner = dict(flat, default=flat["default"].copy())
    corner["default"][:6, :6] = np.random.default_rng(0).random((6, 6, 3)) * 5
    corner_pdf = U.patch_sampling_pdf(corner, 6, "patch-variance")
    assert corner_pdf[0, 0] == corner_pdf.max() > 10 * corner_pdf[-1, -1]
    np.testing.assert_allclose(U.patch_sampling_pdf(layers, 6, "uniform"), 1 / pdf.size)
    with pytest.raises(ValueError, match="unknown patchSampling"):
        U.patch_sampling_pdf(layers, 6, "gharbi")


# --- gradients of the fused softmax kernel application ---------------------------------------------

@pytest.mark.parametrize("implementation", ["xla", "native"])
def test_fused_softmax_kernel_application_gradients(implementation):
    if implementation == "native" and W.native_op() is None:
        pytest.skip("the native op is not built (make native)")
    rng = np.random.default_rng(4)
    image = tf.constant(rng.random((1, 7, 8, 2)), tf.float64)
    logits = tf.constant(rng.normal(0, 1, (1, 7, 8, 9)), tf.float64)

    def f(image, logits):
        return W.softmax_weighted_average(tf.cast(image, tf.float32), tf.cast(logits, tf.float32), implementation)

    theoretical, numerical = tf.test.compute_gradient(f, [image, logits], delta=1e-3)
    for t, n in zip(theoretical, numerical):
        np.testing.assert_allclose(t, n, rtol=2e-2, atol=2e-3)


# --- DPCN trains --------------------------------------------------------------------------------------

def test_a_few_dpcn_steps_lower_its_loss(tmp_path):
    from test_denoiser import tiny_config, write_frames

    write_frames(tmp_path, count=2)
    config = tiny_config(tmp_path, model="DPCN", learningRate=3e-3)
    U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    batch = next(iter(U.InputExr(config.outputDir, config, training=False, batchSize=4)[0]))
    batch = {k: v for k, v in batch.items() if k not in ("frame", "position")}
    trainer = denoiser.Trainer(config)
    first = [float(x) for x in trainer._component_step(batch)]
    for _ in range(30):
        last = [float(x) for x in trainer._component_step(batch)]
    assert last[0] < 0.7 * first[0] and last[1] < 0.7 * first[1], (first, last)


# --- bfloat16 against float32 on the shipped model's real logits -----------------------------------

def test_bfloat16_logits_of_the_shipped_model_stay_close_to_float32():
    from reports.stability import synthetic_frame

    layers = synthetic_frame(48, 48, seed=3)
    data = U.make_network_inputs(layers)
    x = tf.constant(data["diffInput"][None])
    f32, _ = denoiser.load_model(initialize.SHIPPED_WEIGHTS, "float32")
    bf16, _ = denoiser.load_model(initialize.SHIPPED_WEIGHTS, "mixed_bfloat16")
    a = f32.diffuseNetwork(x).numpy()
    b = bf16.diffuseNetwork(x).numpy().astype(np.float32)
    assert bf16.diffuseNetwork.layers[-1].compute_dtype == "bfloat16"
    # the trained logits reach tens; bfloat16 keeps 8 bits, and nine layers compound the rounding
    scale = np.abs(a).max()
    assert scale > 5
    assert np.abs(b - a).max() < 0.1 * scale and np.abs(b - a).mean() < 0.01 * scale
    # the kernels (softmax over each pixel's logits) agree to a few percent of their weight mass
    ka, kb = tf.nn.softmax(a).numpy(), tf.nn.softmax(b).numpy()
    assert np.abs(ka - kb).sum(axis=-1).mean() < 0.1
