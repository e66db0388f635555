"""The 'rows' evaluation strategy (kpcnlib.streaming): each component network streamed down the frame
equals one untiled pass, for any frame and strip size, with the same skipping of what a frame does
not need as tiles."""

import numpy as np
import pytest
import tensorflow as tf

import denoiser
import model as kpcn
from helpers import random_layers
from kpcnlib import tiling
from kpcnlib.streaming import ComponentStream
from kpcnlib.tiling import denoise_image, strip_rows
from test_denoiser import frame_with_empty_regions, tiny_config

KEYS = ("diffuse", "specular", "diffuseLinear", "specularLinear", "default")


@pytest.fixture
def tiny(tmp_path):
    config = tiny_config(tmp_path, checkpointDir=str(tmp_path / "model"))
    model = denoiser.Trainer(config).model
    rng = np.random.default_rng(0)
    for v in model.weights:   # random biases too: a wrong row alignment or a missed zero shows
        v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
    return model, config


def assert_equal_outputs(a, b, rtol=1e-5, atol=1e-6):
    for key in KEYS:
        assert a[key].shape == b[key].shape, key
        np.testing.assert_allclose(a[key], b[key], rtol=rtol, atol=atol, err_msg=key)


@pytest.mark.parametrize("size,tile", [((37, 23), 8), ((9, 41), 4), ((1, 30), 8), ((50, 7), 16), ((64, 64), 30)])
def test_rows_equal_one_untiled_pass(tiny, size, tile):
    model, config = tiny
    layers = random_layers(*size, seed=5)
    layers["depth"][0, 0] = 50.0                       # the depth scale must be the frame's
    whole = denoise_image(model, config, layers, tile_size=1000)
    rows = denoise_image(model, config, layers, tile_size=tile, strategy="rows")
    assert whole["strategy"] == "tiles" and whole["tiles"] == 1
    assert rows["strategy"] == "rows" and rows["tileShape"] == (strip_rows(config, size, tile),
                                                              size[1] + 2 * config.receptiveRadius)
    assert_equal_outputs(rows, whole)
    assert np.all(np.isfinite(rows["default"]))


def test_a_stream_has_no_overlap_and_lags_by_the_receptive_radius(tiny):
    """Fed the extended frame strip by strip, a stream computes each row once and gives, m rows
    later, what the network gives on the whole extended frame."""
    model, config = tiny
    m, half = config.receptiveRadius, config.reconPatchSize // 2
    x = np.random.default_rng(1).normal(size=(1, 40, 19, config.inputChannels)).astype(np.float32)
    network = model.diffuseNetwork
    # the whole pass: SAME convolutions, then the kernel cropped by k // 2: row i is row i + half
    whole = kpcn.reconstruct_component(network(x), x[..., :3], config).numpy()[0]
    stream = ComponentStream(network, config, strip=8, width=19)
    convolved = []   # (input rows, output rows) of each convolution: the 2h-row tail kept + the strip
    convolve = stream._convolve

    def recorded(layer, tail, x):
        y, kept = convolve(layer, tail, x)
        convolved.append((tail.shape[1] + x.shape[1], y.shape[1]))
        return y, kept

    stream._convolve = recorded
    streamed = np.concatenate([stream.step(tf.constant(x[:, i:i + 8])).numpy()[0] for i in range(0, 40, 8)])
    # each convolution's input is its 2h rows kept from the strip before and the 8 new ones, so it
    # computes 8 rows a step: each row of the frame once (traced from the second step: the Python
    # wrapper sees the first, eager, step and the trace)
    h = config.kernelSize // 2
    assert convolved == [(8 + 2 * h, 8)] * (2 * config.numLayers), convolved
    assert streamed.shape == (40, 19 - 2 * half, 3)   # row j: row j - m of the input
    # exact from row m of the input on (the zero tails reach m rows), up to the whole pass's own
    # bottom margin of m rows
    np.testing.assert_allclose(streamed[2 * m:40], whole[m - half:40 - m - half], rtol=1e-5, atol=1e-6)
    stream.reset()   # a new stream is the same stream again
    again = np.concatenate([stream.step(tf.constant(x[:, i:i + 8])).numpy()[0] for i in range(0, 40, 8)])
    np.testing.assert_allclose(again, streamed, rtol=1e-6, atol=1e-7)


def test_empty_and_converged_strips_are_skipped_exactly(tiny):
    model, config = tiny
    layers = frame_with_empty_regions()
    for name, value in (("default", 3.0), ("specular", 3.0), ("diffuse", 0.0)):
        layers[name][:9] = value
        layers[f"{name}Variance"][:9] = 0
    layers["default"][9:] = layers["diffuse"][9:] + layers["specular"][9:]
    kw = dict(tile_size=4, strategy="rows", converged_passthrough=True)
    skipped = denoise_image(model, config, layers, **kw)
    every = denoise_image(model, config, layers, **kw | dict(skip_empty=False))
    tiles = denoise_image(model, config, layers, tile_size=8, converged_passthrough=True)
    assert_equal_outputs(skipped, every)
    assert_equal_outputs(skipped, tiles)
    strip = skipped["tileShape"][0]
    assert skipped["tilesRun"]["specular"] < every["tilesRun"]["specular"] <= skipped["tiles"]
    # naive count: the specular strip runs when its colour over the strip grown by k // 2 is not zero
    # and not all its pixels are converged
    half = config.reconPatchSize // 2
    padded = np.pad(layers["specular"], ((half, half), (0, 0), (0, 0)), mode="symmetric")
    converged = tiling.converged_pixels(layers)
    runs = sum(bool(np.any(padded[y:y + strip + 2 * half])) and not converged[y:y + strip].all()
               for y in range(0, 40, strip))
    assert skipped["tilesRun"]["specular"] == runs
    assert skipped["convergedPixels"] == converged.sum() > 0


def test_dpcn_and_one_component_stream_as_tiles(tmp_path):
    for overrides in (dict(model="DPCN"), dict(decomposition="none")):
        config = tiny_config(tmp_path, checkpointDir=str(tmp_path / "m"), **overrides)
        model = denoiser.Trainer(config).model
        layers = random_layers(33, 21, seed=9)
        assert_equal_outputs(denoise_image(model, config, layers, tile_size=6, strategy="rows"),
                             denoise_image(model, config, layers, tile_size=1000))


@pytest.mark.parametrize("network", ["KPCN", "DPCN"])
@pytest.mark.parametrize("k,kernel_size", [(5, 3), (7, 5), (3, 5)])
def test_streams_of_every_output_trim_equal_tiles(tmp_path, network, k, kernel_size):
    """The stream follows the network's VALID last layers (config.outputTrim t) for every t: t = k // 2
    (the default's case: no logits kept between strips), 0 < t < k // 2 and t = 0 (no VALID layer)."""
    config = tiny_config(tmp_path, checkpointDir=str(tmp_path / "m"), model=network, reconPatchSize=k,
                         kernelSize=kernel_size)
    assert config.outputTrim == {(5, 3): 2, (7, 5): 2, (3, 5): 0}[k, kernel_size]
    model = denoiser.Trainer(config).model
    rng = np.random.default_rng(3)
    for v in model.weights:
        v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
    layers = random_layers(29, 17, seed=4)
    assert_equal_outputs(denoise_image(model, config, layers, tile_size=5, strategy="rows"),
                         denoise_image(model, config, layers, tile_size=1000))


def test_strips_bounded_by_the_tile_and_sized_to_the_frame(tiny):
    _, config = tiny
    assert (config.receptiveRadius, config.kernelSize // 2) == (5, 1)   # m and the halo the cases below use
    # by hand: largest = max(8, (t + 2m)^2 // (W + 2m) - 2 halo); steps = ceil((H + 2m) / largest);
    # strip = max(8, ceil((H + 2m) / steps))
    cases = [((1224, 1632), 256, 40),   # 266^2 // 1642 - 2 = 41; 1234 rows: 31 steps of 40 (not 41)
             ((512, 768), 256, 87),     # 266^2 // 778 - 2 = 88; 522 rows: 6 steps of 87
             ((100, 50), 40, 37),       # 50^2 // 60 - 2 = 39; 110 rows: 3 steps of 37, 1 row past
             ((5000, 300), 64, 15),     # 74^2 // 310 - 2 = 15; 5010 rows: 334 steps of 15
             ((37, 23), 8, 8),          # 18^2 // 33 - 2 = 7 < 8: the floor
             ((3, 4000), 16, 8)]        # a frame wider than the tile's window: the floor (ceil(13 / 2) = 7)
    for shape, tile, expected in cases:
        assert strip_rows(config, shape, tile) == expected, (shape, tile)


def test_auto_streams_frames_larger_than_a_tile(tiny):
    model, config = tiny
    assert tiling.choose_strategy("auto", model, (20, 40), 32) == "rows"
    assert tiling.choose_strategy("auto", model, (20, 30), 32) == "tiles"
    with pytest.raises(ValueError, match="strategy must be one of"):
        tiling.choose_strategy("columns", model, (20, 30), 32)


def test_rows_in_mixed_bfloat16_as_tiles():
    """Under mixed_bfloat16 the stream keeps each layer's compute dtype (its tails too): the same
    outputs as tiles up to bfloat16's rounding (8 significant bits; see test_model's tolerance)."""
    from initialize import Config
    from test_model import TINY
    reference = kpcn.Denoiser(Config.defaults(**TINY))
    config = Config.defaults(**{**TINY, "precision": "mixed_bfloat16"})
    mixed = kpcn.Denoiser(config)
    layers = random_layers(30, 22, seed=3)
    denoise_image(reference, Config.defaults(**TINY), layers, tile_size=1000)   # builds the weights
    denoise_image(mixed, config, layers, tile_size=1000)
    mixed.set_weights(reference.get_weights())
    assert ComponentStream(mixed.diffuseNetwork, config, 8, 30).convolutions[0].compute_dtype == "bfloat16"
    rows = denoise_image(mixed, config, layers, tile_size=6, strategy="rows")
    tiles = denoise_image(mixed, config, layers, tile_size=1000)
    exact = denoise_image(reference, Config.defaults(**TINY), layers, tile_size=1000)
    for key in ("diffuse", "specular", "default"):
        error = np.abs(rows[key] - tiles[key])
        assert error.mean() < 0.015 * np.abs(tiles[key]).mean(), key
        assert np.percentile(error, 99) < 0.02 * np.abs(tiles[key]).max(), key
    assert np.abs(rows["default"] - exact["default"]).max() > 0   # it did compute in bfloat16
