"""FeedForward, ApplyKernel, EvaluateNetwork and Loss (format §3-5)."""

import keras
import numpy as np
import pytest
import tensorflow as tf

import model as M
import utilities as U
from helpers import random_layers
from initialize import Config
from weighted_average import softmax_weighted_average

TINY = dict(reconPatchSize=5, numLayers=3, numKernels=8, patchSize=13, precision="float32")


def batch_from_layers(layers_list, mode="paper"):
    inputs = [U.make_network_inputs(layers, mode) for layers in layers_list]
    return {key: tf.constant(np.stack([x[key] for x in inputs])) for key in ("diffInput", "specInput", "albedo")}


def neighbourhood_min_max(colour, k):
    windows = np.lib.stride_tricks.sliding_window_view(colour, (k, k), axis=(1, 2))  # B,h,w,C,k,k
    return windows.min(axis=(-1, -2)), windows.max(axis=(-1, -2))


def test_full_size_network_parameters_and_shapes():
    config = Config.defaults(precision="float32")
    network = M.FeedForward(config, "diffuse")
    # the paper's 9 layers of 100 5x5 filters on 27 input channels, the last 21^2 = 441 (weights + biases)
    expected = 25 * 27 * 100 + 7 * 25 * 100 * 100 + 25 * 100 * 441 + 8 * 100 + 441
    assert network.count_params() == expected == 2_921_241
    convs = [layer for layer in network.layers if isinstance(layer, keras.layers.Conv2D)]
    assert [c.filters for c in convs] == [100] * 8 + [441]
    assert all(c.kernel_size == (5, 5) for c in convs)
    # the last five VALID: together they take the kernel's margin of 10 off each side (format §4)
    assert [c.padding for c in convs] == ["same"] * 4 + ["valid"] * 5
    assert (config.validLayers, config.outputTrim) == (5, 10)
    assert [c.activation.__name__ for c in convs] == ["relu"] * 8 + ["linear"]
    assert all(not np.any(c.bias.numpy()) for c in convs)
    # Glorot uniform: |w| <= sqrt(6 / (fan_in + fan_out)).
    limit = np.sqrt(6 / (25 * 100 + 25 * 100))
    assert np.abs(convs[3].kernel.numpy()).max() <= limit + 1e-7

    denoiser = M.Denoiser(config)
    assert denoiser.count_params() == 2 * expected   # two identical networks: diffuse and specular
    data = {"diffInput": tf.random.uniform([2, 65, 65, 27]), "specInput": tf.random.uniform([2, 65, 65, 27]),
            "albedo": tf.random.uniform([2, 65, 65, 3])}
    logits = network(data["diffInput"])
    assert logits.shape == (2, 45, 45, 441)
    assert M.ApplyKernel(logits, data["diffInput"][..., :3], config.outputTrim).shape == (2, 45, 45, 3)
    outputs = denoiser(data)
    assert {k: tuple(v.shape) for k, v in outputs.items()} == {c: (2, 45, 45, 3) for c in ("diffuse", "specular", "final")}


def test_dpcn_outputs_colour_on_the_same_crop():
    config = Config.defaults(model="DPCN", precision="float32")
    denoiser = M.Denoiser(config)
    assert denoiser.diffuseNetwork.output_shape == (None, None, None, 3)
    data = {"diffInput": tf.random.uniform([1, 65, 65, 27]), "specInput": tf.random.uniform([1, 65, 65, 27]),
            "albedo": tf.random.uniform([1, 65, 65, 3])}
    outputs = denoiser(data)
    assert outputs["diffuse"].shape == (1, 45, 45, 3)
    # DPCN's component output is the network output on the central crop.
    raw = all_same_network(denoiser.diffuseNetwork, data["diffInput"]).numpy()
    np.testing.assert_allclose(outputs["diffuse"].numpy(), raw[:, 10:-10, 10:-10], rtol=1e-6, atol=1e-7)


def all_same_network(network, x):
    """The network with every convolution SAME (the paper's network, computed on every pixel)."""
    convs = [layer for layer in network.layers if isinstance(layer, keras.layers.Conv2D)]
    x = tf.clip_by_value(x, -M.MAX_NETWORK_INPUT, M.MAX_NETWORK_INPUT)
    for layer in convs:
        x = layer.activation(tf.nn.bias_add(tf.nn.conv2d(x, layer.kernel, 1, "SAME"), layer.bias))
    return x


@pytest.mark.parametrize("k, layers, valid", [(21, 9, 5), (11, 9, 2), (5, 3, 1), (3, 3, 0), (21, 3, 3)])
def test_the_valid_last_layers_give_the_all_same_networks_outputs_on_the_kernels_region(k, layers, valid):
    """FeedForward's last convolutions are VALID where the kernel's margin holds them: its output is the
    all-SAME network's cut by outputTrim a side, and the component outputs (KPCN and DPCN) are the
    all-SAME network's reconstructed with the full crop. Random weights and biases."""
    for model in ("KPCN", "DPCN"):
        config = Config.defaults(reconPatchSize=k, numLayers=layers, numKernels=6, precision="float32", model=model)
        assert config.validLayers == valid and config.outputTrim == 2 * valid
        network = M.FeedForward(config, "diffuse")
        rng = np.random.default_rng(k + layers)
        for v in network.weights:
            v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
        x = tf.constant(rng.uniform(0, 1, (2, 31, 29, 27)).astype(np.float32))
        same = all_same_network(network, x).numpy()
        t = config.outputTrim
        # float32 sums of 2,500 products a layer, nine layers deep, to outputs of up to ~1e4: their rounding
        # depends on the CPU's kernels (AVX2 against AVX-512 orders them differently: 2e-3 apart on an
        # output of 81, 19 of 87,318, on an AMD EPYC), so the tolerance is relative to the outputs' scale
        scale = np.abs(same).max()
        np.testing.assert_allclose(network(x).numpy(), same[:, t:31 - t, t:29 - t], rtol=1e-5, atol=1e-6 * scale)
        colour = x[..., :3]
        r = k // 2
        expected = (softmax_weighted_average(colour, same) if model == "KPCN" else same[:, r:31 - r, r:29 - r])
        np.testing.assert_allclose(M.reconstruct_component(network(x), colour, config).numpy(), expected,
                                   rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("trim", [0, 1, 2])
def test_apply_kernel_is_eq_2_and_3_and_stays_in_the_neighbourhood(trim):
    """ApplyKernel against a NumPy loop of eq. 2 (softmax over the k x k logits of each pixel) and
    eq. 3 (their weighted average of the noisy neighbourhood), for logits that cover the whole input
    (trim 0) or only the kernels' region (trim = config.outputTrim); its output, a convex combination,
    lies between the neighbourhood's minimum and maximum."""
    k, r = 5, 2
    rng = np.random.default_rng(trim)
    logits = (5 * rng.normal(size=(2, 11 - 2 * trim, 9 - 2 * trim, k * k))).astype(np.float32)
    colour = rng.normal(size=(2, 11, 9, 3)).astype(np.float32)
    out = M.ApplyKernel(tf.constant(logits), colour, trim).numpy()
    expected = np.zeros((2, 11 - 2 * r, 9 - 2 * r, 3))
    for b in range(2):
        for y in range(11 - 2 * r):
            for x in range(9 - 2 * r):
                z = logits[b, y + r - trim, x + r - trim].astype(np.float64)   # pixel (y + r, x + r) of the input
                w = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
                window = colour[b, y:y + k, x:x + k].reshape(k * k, 3)            # row-major, as the logits
                expected[b, y, x] = w @ window
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-6)
    low, high = neighbourhood_min_max(colour, k)
    assert out.shape == low.shape
    assert np.all(out >= low - 1e-5) and np.all(out <= high + 1e-5)


def test_kpcn_returns_a_constant_image():
    config = Config.defaults(**TINY)
    denoiser = M.Denoiser(config)
    layers = random_layers(13, 15, seed=2)
    data = batch_from_layers([layers])
    constant = {key: tf.concat([tf.fill(value.shape[:-1] + [3], 0.7), value[..., 3:]], -1)
                if key != "albedo" else value for key, value in data.items()}
    outputs = denoiser(constant)
    np.testing.assert_allclose(outputs["diffuse"].numpy(), 0.7, rtol=1e-5)
    np.testing.assert_allclose(outputs["specular"].numpy(), 0.7, rtol=1e-5)


def test_eq4_inverts_the_input_transforms():
    """Feeding the (cropped) transformed components to eq. 4 gives back default = diffuse + specular."""
    layers = random_layers(9, 9, seed=3)
    x = U.make_network_inputs(layers)
    k = 3
    crop = lambda a: M.crop_to_valid(tf.constant(a[None]), k)  # noqa: E731
    final = M.combine_components(crop(x["diffInput"][..., :3]), crop(x["specInput"][..., :3]), crop(x["albedo"]))
    np.testing.assert_allclose(final.numpy()[0], layers["default"][1:-1, 1:-1], rtol=1e-5, atol=1e-6)


def test_bfloat16_agrees_with_float32():
    keras.utils.set_random_seed(0)
    layers = [random_layers(21, 19, seed=s) for s in (4, 5)]
    # 'delta' variances: the 'paper' mode divides by the squared mean log specular, which puts
    # values of 1e9 into channel 26 where specular is near 0; the softmax of an untrained network
    # is then an argmax that any rounding can flip.
    data = batch_from_layers(layers, mode="delta")
    reference = M.Denoiser(Config.defaults(**TINY))
    reference(data)
    mixed = M.Denoiser(Config.defaults(**{**TINY, "precision": "mixed_bfloat16"}))
    mixed(data)
    mixed.set_weights(reference.get_weights())
    assert mixed.diffuseNetwork.layers[1].compute_dtype == "bfloat16"
    out32, out16 = reference(data), mixed(data)
    for key in ("diffuse", "specular", "final"):
        assert out16[key].dtype == tf.float32
        a, b = out32[key].numpy(), out16[key].numpy()
        # bfloat16 keeps 8 significant bits (relative step 2^-8 = 0.4%); three layers and the
        # softmax compound it. Measured over 6 seeds: mean error <= 0.74% of the mean value,
        # 99th percentile <= 0.5% of the largest; a few near-ties of the softmax differ more.
        error = np.abs(b - a)
        assert error.mean() < 0.015 * np.abs(a).mean(), key
        assert np.percentile(error, 99) < 0.02 * np.abs(a).max(), key
    # The comparison is not vacuous: the bfloat16 model really computed in bfloat16.
    assert np.abs(out16["final"].numpy() - out32["final"].numpy()).max() > 0


def test_float32_logits_under_mixed_precision():
    keras.utils.set_random_seed(0)
    data = batch_from_layers([random_layers(21, 19, seed=4)], mode="delta")
    mixed = M.Denoiser(Config.defaults(**{**TINY, "precision": "mixed_bfloat16"}))
    wide = M.Denoiser(Config.defaults(**{**TINY, "precision": "mixed_bfloat16", "logitsPrecision": "float32"}))
    mixed(data), wide(data)
    wide.set_weights(mixed.get_weights())   # the same variables: weights load either way
    for network in (wide.diffuseNetwork, wide.specularNetwork):
        assert network.layers[-1].compute_dtype == "float32" and network.layers[-2].compute_dtype == "bfloat16"
    assert mixed.diffuseNetwork.layers[-1].compute_dtype == "bfloat16"
    logits = wide.diffuseNetwork(data["diffInput"])
    assert logits.dtype == tf.float32
    # float32 logits are not on the bfloat16 grid (8 significant bits)
    values = logits.numpy().ravel()
    assert np.any(values != values.astype(tf.bfloat16.as_numpy_dtype).astype(np.float32))
    assert np.all(mixed.diffuseNetwork(data["diffInput"]).numpy().astype(np.float32)
                  == mixed.diffuseNetwork(data["diffInput"]).numpy().astype(tf.bfloat16.as_numpy_dtype).astype(np.float32))


def test_extreme_logits_and_colours_give_finite_output():
    k = 5
    logits = np.zeros((1, 9, 9, k * k), np.float32)
    logits[..., ::2] = 1e4
    logits[..., 1::2] = -1e4
    colour = np.full((1, 9, 9, 3), 1e5, np.float32)
    out = M.ApplyKernel(tf.constant(logits), tf.constant(colour)).numpy()
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, 1e5, rtol=1e-5)
    final = M.combine_components(tf.constant(out), tf.fill(out.shape, 1e4), tf.ones(out.shape))
    assert np.isfinite(final.numpy()).all()


@pytest.mark.parametrize("mode, channels", [("log-variance", [26]),
                                           ("log-radiance", [0, 1, 2, 20, 21, 22, 23, 24, 25, 26])])
def test_compressed_inputs_are_the_paper_network_on_the_signed_log_of_those_channels(mode, channels):
    """--networkInputs: the same weights (the same seed) as the paper's network, which sees the
    named channels of format §2 (colour 0-2, its gradients 20-25, its variance 26) as
    sign(x) log(1 + |x|) and every other channel as it is."""
    paper = M.FeedForward(Config.defaults(**TINY), "specular")
    compressed = M.FeedForward(Config.defaults(**TINY, networkInputs=mode), "specular")
    for a, b in zip(paper.weights, compressed.weights):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    rng = np.random.default_rng(3)
    x = (rng.choice([-1, 1], (2, 13, 13, 27)) * 10.0 ** rng.uniform(-3, 9, (2, 13, 13, 27))).astype(np.float32)
    expected = x.copy()   # every channel over twelve decades, of either sign
    expected[..., channels] = np.sign(x[..., channels]) * np.log1p(np.abs(x[..., channels]))
    np.testing.assert_allclose(compressed(x).numpy(), paper(expected).numpy(), rtol=1e-5, atol=1e-5)
    assert not np.allclose(compressed(x).numpy(), paper(x).numpy(), rtol=1e-2)


@pytest.mark.parametrize("mode", ["log-variance", "log-radiance"])
def test_a_firefly_variance_makes_the_paper_networks_kernels_one_hot_but_not_the_compressed_ones(mode):
    """The claims' validation patches hold colour variances of up to 1e8 at fireflies (findings,
    twelfth session): with the paper's input they scale a ReLU network's logits with them, and
    every kernel that sees one is one-hot (a softmax with no gradient); in log they stay soft.
    Random weights of the tiny networks, one firefly variance in a patch of the others' range."""
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 1, (1, 13, 13, 27)).astype(np.float32)
    x[0, 6, 6, 26] = 1e8
    for inputs, one_hot in (("paper", True), (mode, False)):
        config = Config.defaults(**TINY, networkInputs=inputs)
        logits = M.FeedForward(config, "specular")(x).numpy()   # [1, 9, 9, 25]
        weights = tf.nn.softmax(logits).numpy().max(axis=-1)
        seen = weights[0, 2:7, 2:7]   # output pixels within the network's reach of the firefly
        assert (seen.min() > 1 - 1e-6) == one_hot, (inputs, seen.min())
        assert (weights.max() < 1 - 1e-3) != one_hot, (inputs, weights.max())


@pytest.mark.parametrize("inputs", ["paper", "log-radiance"])
def test_gradients_reach_every_weight(inputs):
    config = Config.defaults(**TINY, networkInputs=inputs)
    denoiser = M.Denoiser(config)
    layers = [random_layers(13, 13, seed=s) for s in (6, 7)]
    data = batch_from_layers(layers)
    target = tf.random.uniform([2, 9, 9, 3])
    with tf.GradientTape() as tape:
        loss = M.Loss(denoiser(data, training=True)["final"], target, "relL2")
    grads = tape.gradient(loss, denoiser.trainable_variables)
    assert len(grads) == 2 * 2 * config.numLayers
    assert all(g is not None and np.isfinite(g.numpy()).all() and np.any(g.numpy()) for g in grads)


LOSS_REFERENCES = {"L1": lambda x, r: np.abs(x - r), "L2": lambda x, r: (x - r) ** 2,
                   "relL2": lambda x, r: (x - r) ** 2 / (r ** 2 + 0.01)}


@pytest.mark.parametrize("name", LOSS_REFERENCES)
def test_losses(name):
    rng = np.random.default_rng(8)
    x, r = rng.normal(size=(2, 4, 5, 3)), rng.normal(size=(2, 4, 5, 3))
    got = M.Loss(tf.constant(x, tf.float32), tf.constant(r, tf.float32), name).numpy()
    np.testing.assert_allclose(got, LOSS_REFERENCES[name](x, r).mean(), rtol=1e-5)


@pytest.mark.parametrize("name, power", [("L1", 1), ("L2", 2), ("relL2", 0)])
def test_patch_weights_weigh_each_patch_mean(name, power):
    rng = np.random.default_rng(9)
    x, r = rng.normal(size=(3, 4, 4, 3)), rng.normal(size=(3, 4, 4, 3))
    exposure = np.array([0.25, 1.0, 8.0])
    weights = M.exposure_loss_weights(tf.constant(exposure, tf.float32), name).numpy()
    np.testing.assert_allclose(weights, exposure ** -power, rtol=1e-6)
    got = M.Loss(tf.constant(x, tf.float32), tf.constant(r, tf.float32), name, tf.constant(weights)).numpy()
    # NumPy: the mean over patches of each patch's mean error times its weight
    expected = np.mean([weights[i] * LOSS_REFERENCES[name](x[i], r[i]).mean() for i in range(3)])
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    if power:   # the weights change the loss (relL2 keeps weight 1 for every exposure)
        assert LOSS_REFERENCES[name](x, r).mean() != pytest.approx(got, rel=1e-3)


def test_unknown_loss_is_refused():
    with pytest.raises(ValueError, match="errorFunc 'L3'"):
        M.Loss(tf.zeros([1]), tf.zeros([1]), "L3")


def test_without_the_decomposition_kpcn_skips_the_diffuse_network_with_the_same_outputs_and_gradients():
    """--decomposition=none: the diffuse colour is zero, so eq. 2 gives zero whatever the diffuse
    network predicts. EvaluateNetwork does not run it (half a step's convolutions) and gives the
    outputs and the specular and final losses' gradients of running it; DPCN still runs it."""
    config = Config.defaults(**TINY, decomposition="none")
    merged = [U.merge_components(random_layers(13, 13, seed=s)) for s in (3, 4)]
    batch = {key: tf.constant(np.stack([U.make_network_inputs(layers, decomposition="none")[key]
                                        for layers in merged])) for key in ("diffInput", "specInput", "albedo")}
    assert M.skips_diffuse_network(config) and not M.skips_diffuse_network(config.replace(model="DPCN"))
    assert not M.skips_diffuse_network(config.replace(decomposition="diffuse-specular"))
    denoiser = M.Denoiser(config)
    calls = []
    diffuse = denoiser.diffuseNetwork
    counting = lambda x, training=False: calls.append(1) or diffuse(x, training=training)  # noqa: E731
    both = config.replace(decomposition="diffuse-specular")   # the same networks, both run
    with tf.GradientTape(persistent=True) as tape:
        skipped = M.EvaluateNetwork(batch, counting, denoiser.specularNetwork, config)
        assert not calls
        ran = M.EvaluateNetwork(batch, counting, denoiser.specularNetwork, both)
        assert calls
        losses = [M.Loss(out["final"], tf.ones_like(out["final"])) + M.Loss(out["specular"], tf.zeros_like(out["specular"]))
                  for out in (skipped, ran)]
    for name in ("diffuse", "specular", "final"):
        np.testing.assert_array_equal(skipped[name].numpy(), ran[name].numpy())
    assert not np.any(skipped["diffuse"].numpy())
    variables = denoiser.diffuseNetwork.trainable_variables + denoiser.specularNetwork.trainable_variables
    skipped_gradients = tape.gradient(losses[0], variables)
    ran_gradients = tape.gradient(losses[1], variables)
    n = len(denoiser.diffuseNetwork.trainable_variables)
    assert all(g is None for g in skipped_gradients[:n])   # denoiser._gradients makes them zeros
    skipped_gradients = [tf.zeros_like(v) if g is None else g for g, v in zip(skipped_gradients, variables)]
    assert all(not np.any(g.numpy()) for g in ran_gradients[:n])   # the diffuse network never mattered
    for a, b in zip(skipped_gradients, ran_gradients, strict=True):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6, atol=1e-12)
    assert np.any(ran_gradients[-1].numpy())
