"""Buffer files and the 27-channel input, against NumPy references written from docs/format.md."""

import os
import subprocess
import sys
import warnings

import numpy as np
import OpenEXR
import pytest
import tensorflow as tf

import utilities as U
from conftest import ROOT
from helpers import random_layers
from kpcnlib.bands import ArraySource, BufferBands, band_writer, layer_bands
from kpcnlib import errors, tiling
from kpcnlib.exr import ALL_LAYERS, REQUIRED_REFERENCE_LAYERS, read_buffers, write_buffers
from kpcnlib.files import write_text_atomic

EPS = 0.00316


# ---------------------------------------------------------------- references from the text of docs/format.md
def grad_reference(image):
    """format §2: Gx[:, x] = I[:, x] - I[:, x-1], Gy[y, :] = I[y, :] - I[y-1, :], first column/row 0."""
    h, w, c = image.shape
    out = np.zeros((h, w, 2 * c))
    for y in range(h):
        for x in range(w):
            for k in range(c):
                if x > 0:
                    out[y, x, k] = image[y, x, k] - image[y, x - 1, k]
                if y > 0:
                    out[y, x, c + k] = image[y, x, k] - image[y - 1, x, k]
    return out


def input_reference(layers, mode):
    """The format §2 table, channel group by channel group."""
    L = {k: v.astype(np.float64) for k, v in layers.items()}
    max_depth = L["depth"].max()
    d = L["depth"] / max_depth
    dvar = L["depthVariance"] / max_depth ** 2
    albedo = L["albedo"]
    diff_c = L["diffuse"] / (albedo + EPS)
    diff_v = L["diffuseVariance"] * np.mean((albedo + EPS) ** -2, axis=-1, keepdims=True)
    spec_c = np.log(1 + np.maximum(L["specular"], 0))
    if mode == "paper":
        spec_v = L["specularVariance"] / (np.mean(spec_c, axis=-1, keepdims=True) + 1e-5) ** 2
    else:
        spec_v = L["specularVariance"] / (1 + np.mean(np.maximum(L["specular"], 0), axis=-1, keepdims=True)) ** 2
    out = {}
    for key, c, v in (("diffInput", diff_c, diff_v), ("specInput", spec_c, spec_v)):
        x = np.zeros(c.shape[:2] + (27,))
        x[..., 0:3] = c
        x[..., 3:9] = grad_reference(L["normal"])
        x[..., 9:10] = L["normalVariance"]
        x[..., 10:12] = grad_reference(d)
        x[..., 12:13] = dvar
        x[..., 13:19] = grad_reference(albedo)
        x[..., 19:20] = L["albedoVariance"]
        x[..., 20:26] = grad_reference(c)
        x[..., 26:27] = v
        out[key] = x
    return out


# ---------------------------------------------------------------- transforms
def test_calcgrad_hand_computed_3x3():
    image = np.array([[1, 2, 4], [3, 3, 3], [0, 5, 1]], dtype=np.float32)[..., None]
    expected_gx = np.array([[0, 1, 2], [0, 0, 0], [0, 5, -4]])
    expected_gy = np.array([[0, 0, 0], [2, 1, -1], [-3, 2, -2]])
    g = U.CalcGrad(image)
    assert g.shape == (3, 3, 2)
    np.testing.assert_array_equal(g[..., 0], expected_gx)
    np.testing.assert_array_equal(g[..., 1], expected_gy)


def test_calcgrad_matches_loop_reference_on_random_data():
    image = np.random.default_rng(0).normal(size=(5, 8, 3))
    g = U.CalcGrad(image)
    assert g.shape == (5, 8, 6)
    np.testing.assert_allclose(g, grad_reference(image), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(U.CalcGrad(tf.constant(image)).numpy(), g)   # tensors alike


def test_albedo_demodulation_round_trip():
    rng = np.random.default_rng(1)
    diffuse, albedo = rng.random((6, 5, 3)) * 10, rng.random((6, 5, 3))
    irradiance = U.demodulate_albedo(diffuse, albedo)
    np.testing.assert_allclose(irradiance, diffuse / (albedo + EPS))
    np.testing.assert_allclose(U.ApplyAlbedo(irradiance, albedo), diffuse, rtol=1e-12)
    # float32 round trip to float tolerance
    d32, a32 = diffuse.astype(np.float32), albedo.astype(np.float32)
    np.testing.assert_allclose(U.ApplyAlbedo(U.demodulate_albedo(d32, a32), a32), d32, rtol=1e-6)


def test_log_exp_round_trip_and_negative_clamp():
    specular = np.random.default_rng(2).random((4, 4, 3)) * 1e4
    np.testing.assert_allclose(U.log_transform(specular), np.log(1 + specular))
    np.testing.assert_allclose(U.exp_transform(U.log_transform(specular)), specular, rtol=1e-12)
    s32 = specular.astype(np.float32)
    np.testing.assert_allclose(U.exp_transform(U.log_transform(s32)), s32, rtol=1e-5)
    assert U.log_transform(np.array([-3.0]))[0] == 0.0


def test_without_decomposition_the_whole_colour_is_the_specular_component():
    from helpers import random_layers

    layers = random_layers(7, 6, seed=8)
    layers.pop("defaultVariance", None)   # evaluation reads REQUIRED_NOISY_LAYERS only
    merged = U.merge_components(layers)
    np.testing.assert_array_equal(merged["specular"], layers["default"])
    assert not merged["diffuse"].any() and not merged["diffuseVariance"].any()
    np.testing.assert_allclose(merged["specularVariance"], layers["diffuseVariance"] + layers["specularVariance"])
    with_own = dict(layers, defaultVariance=layers["diffuseVariance"] * 3)
    np.testing.assert_array_equal(U.merge_components(with_own)["specularVariance"], with_own["defaultVariance"])
    x = U.make_network_inputs(layers, decomposition="none")
    assert not x["diffInput"][..., :3].any()
    np.testing.assert_allclose(x["specInput"][..., :3], np.log1p(layers["default"]), rtol=1e-6)
    # eq. 4's inverse gives the colour back: albedo * 0 + exp(log(1 + default)) - 1
    np.testing.assert_allclose(U.ApplyAlbedo(x["diffInput"][..., :3], x["albedo"])
                               + U.exp_transform(x["specInput"][..., :3]), layers["default"], rtol=1e-5)
    targets = U.make_targets(layers, decomposition="none")
    assert not targets["diffGt"].any()
    np.testing.assert_allclose(U.exp_transform(targets["specGt"]), layers["default"], rtol=1e-5)
    # the features shared by both components are those of the decomposed frame
    split = U.make_network_inputs(layers)
    np.testing.assert_array_equal(x["diffInput"][..., 3:20], split["diffInput"][..., 3:20])
    with pytest.raises(ValueError, match="unknown decomposition"):
        U.make_network_inputs(layers, decomposition="three-way")


def test_transforms_accept_tensorflow_tensors():
    tf = pytest.importorskip("tensorflow")
    x = np.array([[0.5, 2.0, 100.0]], dtype=np.float32)
    albedo = np.array([[0.2, 0.0, 1.0]], dtype=np.float32)
    np.testing.assert_allclose(U.exp_transform(U.log_transform(tf.constant(x))).numpy(), x, rtol=1e-5)
    np.testing.assert_allclose(U.ApplyAlbedo(tf.constant(x), albedo).numpy(), x * (albedo + EPS), rtol=1e-6)


@pytest.mark.parametrize("mode", ["paper", "delta"])
def test_specular_variance_modes(mode):
    rng = np.random.default_rng(3)
    specular, variance = rng.random((3, 4, 3)) * 3, rng.random((3, 4, 1))
    got = U.log_specular_variance(variance, specular, mode)
    if mode == "paper":
        expected = variance / (np.log1p(specular).mean(-1, keepdims=True) + 1e-5) ** 2
    else:
        expected = variance / (1 + specular.mean(-1, keepdims=True)) ** 2
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    with pytest.raises(ValueError, match="specularVarianceMode"):
        U.log_specular_variance(variance, specular, "bogus")


def test_delta_mode_is_the_first_order_variance_of_the_log():
    """Var[log(1+X)] ~ Var[X] / (1+E[X])^2 for small noise: check against a Monte Carlo estimate."""
    rng = np.random.default_rng(4)
    mean, sigma = 2.0, 0.01
    samples = mean + sigma * rng.standard_normal(200_000)
    measured = np.var(np.log1p(samples))
    predicted = U.log_specular_variance(np.full((1, 1, 1), sigma ** 2), np.full((1, 1, 3), mean), "delta")[0, 0, 0]
    assert abs(measured / predicted - 1) < 0.02


def test_depth_normalisation():
    depth = np.array([[0.0, 2.0], [4.0, -1.0]])[..., None]
    d, v = U.normalize_depth(depth, np.full_like(depth, 8.0))
    np.testing.assert_allclose(d[..., 0], [[0, 0.5], [1, 0]])
    np.testing.assert_allclose(v, 0.5)
    d, v = U.normalize_depth(np.zeros((2, 2, 1)), np.ones((2, 2, 1)))
    assert not d.any() and not v.any()


# ---------------------------------------------------------------- the 27 channels
@pytest.mark.parametrize("mode", ["paper", "delta"])
def test_network_input_matches_spec_table_channel_by_channel(layers, mode):
    got = U.make_network_inputs(layers, mode)
    expected = input_reference(layers, mode)
    for key in ("diffInput", "specInput"):
        assert got[key].shape == (7, 9, 27) and got[key].dtype == np.float32
        for name, (lo, hi) in U.INPUT_CHANNEL_LAYOUT.items():
            np.testing.assert_allclose(got[key][..., lo:hi], expected[key][..., lo:hi], rtol=2e-6, atol=1e-6,
                                       err_msg=f"{key} {name} (channels {lo}-{hi - 1})")
    np.testing.assert_array_equal(got["finalInput"], layers["default"])
    np.testing.assert_array_equal(got["albedo"], layers["albedo"])


def test_channel_layout_covers_27_channels_in_order():
    spans = sorted(U.INPUT_CHANNEL_LAYOUT.values())
    assert spans[0][0] == 0 and spans[-1][1] == U.INPUT_CHANNELS == 27
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))


def test_targets_use_the_reference_albedo():
    ref = random_layers(5, 6, seed=9)
    t = U.make_targets(ref)
    np.testing.assert_allclose(t["diffGt"], ref["diffuse"] / (ref["albedo"] + EPS), rtol=1e-6)
    np.testing.assert_allclose(t["specGt"], np.log1p(ref["specular"]), rtol=1e-6)
    np.testing.assert_array_equal(t["finalGt"], ref["default"])


def test_convert_exr_to_tensor(tmp_path, layers):
    noisy, ref = str(tmp_path / "noisy.exr"), str(tmp_path / "ref.exr")
    write_buffers(noisy, layers)
    reference = random_layers(7, 9, seed=5)
    write_buffers(ref, reference)
    data = U.ConvertExrToTensor(noisy, ref, specularVarianceMode="delta")
    assert set(data) == {"diffInput", "specInput", "finalInput", "albedo", "specular", "specularVariance",
                         "diffGt", "specGt", "finalGt", "specGtLinear"}
    expected = input_reference(layers, "delta")
    np.testing.assert_allclose(data["specInput"], expected["specInput"], rtol=2e-6, atol=1e-6)
    np.testing.assert_allclose(data["diffGt"], reference["diffuse"] / (reference["albedo"] + EPS), rtol=1e-6)
    assert all(v.dtype == np.float32 for v in data.values())
    assert set(U.ConvertExrToTensor(noisy)) == {"diffInput", "specInput", "finalInput", "albedo", "specular",
                                                 "specularVariance"}


def test_convert_refuses_reference_of_another_size(tmp_path, layers):
    noisy, ref = str(tmp_path / "noisy.exr"), str(tmp_path / "ref.exr")
    write_buffers(noisy, layers)
    write_buffers(ref, random_layers(8, 9))
    with pytest.raises(errors.BufferFileError, match="ref.exr.*noisy.exr"):
        U.ConvertExrToTensor(noisy, ref)


# ---------------------------------------------------------------- buffer files
def test_exr_write_read_is_bit_exact_with_attributes(tmp_path, layers):
    path = str(tmp_path / "frame.exr")
    attributes = {"kpcn.spp": 16, "kpcn.passes": 4, "kpcn.seed": 7, "kpcn.scene": "cornell", "kpcn.renderer": "test"}
    write_buffers(path, layers, attributes)
    buffers = read_buffers(path)
    assert buffers.attributes == attributes
    assert set(buffers.layers) == set(ALL_LAYERS)
    for name, array in layers.items():
        np.testing.assert_array_equal(buffers.layers[name], array, err_msg=name)
    assert buffers.nonfinite == {}
    assert [p.name for p in tmp_path.iterdir()] == ["frame.exr"]  # no temporary left behind


def test_half_float_files_are_read_as_float32(tmp_path, layers):
    path = str(tmp_path / "half.exr")
    write_buffers(path, layers, half=True)
    buffers = read_buffers(path)
    assert all(a.dtype == np.float32 for a in buffers.layers.values())
    np.testing.assert_array_equal(buffers.layers["diffuse"], layers["diffuse"].astype(np.float16).astype(np.float32))


def write_raw(path, channels):
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in channels.items()}).write(path)


def test_release_layout_variants(tmp_path, layers):
    """Plain RGB for default, X/Y/Z normals, depth as Z, 3-channel variances."""
    ch = {}
    for i, c in enumerate("RGB"):
        ch[c] = layers["default"][..., i]
    for name in ("diffuse", "specular", "albedo"):
        for i, c in enumerate("RGB"):
            ch[f"{name}.{c}"] = layers[name][..., i]
    for i, c in enumerate("XYZ"):
        ch[f"normal.{c}"] = layers["normal"][..., i]
    ch["depth.Z"] = layers["depth"][..., 0]
    rng = np.random.default_rng(0)
    three = rng.random((7, 9, 3)).astype(np.float32)
    for i, c in enumerate("RGB"):
        ch[f"diffuseVariance.{c}"] = three[..., i]
    for i, c in enumerate("XYZ"):
        ch[f"normalVariance.{c}"] = three[..., i]
    for name in ("specular", "albedo", "depth"):
        ch[f"{name}Variance.Y"] = layers[name + "Variance"][..., 0]
    path = str(tmp_path / "release.exr")
    write_raw(path, ch)
    buffers = read_buffers(path)
    np.testing.assert_array_equal(buffers.layers["default"], layers["default"])
    np.testing.assert_array_equal(buffers.layers["normal"], layers["normal"])
    np.testing.assert_array_equal(buffers.layers["depth"], layers["depth"])
    np.testing.assert_allclose(buffers.layers["diffuseVariance"][..., 0], three.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(buffers.layers["normalVariance"][..., 0], three.mean(-1), rtol=1e-6)
    assert "defaultVariance" not in buffers.layers


def test_depth_as_r_channel(tmp_path, layers):
    path = str(tmp_path / "depth_r.exr")
    write_buffers(path, {k: v for k, v in layers.items() if k != "depth"})
    ch = {name: OpenEXR.File(path, separate_channels=True).channels()[name].pixels
          for name in OpenEXR.File(path, separate_channels=True).channels()}
    ch["depth.R"] = layers["depth"][..., 0]
    write_raw(path, ch)
    np.testing.assert_array_equal(read_buffers(path).layers["depth"], layers["depth"])


@pytest.mark.parametrize("missing", ["albedo", "specularVariance", "depth", "normal"])
def test_missing_layer_names_the_layer_and_the_file(tmp_path, layers, missing):
    path = str(tmp_path / "incomplete.exr")
    write_buffers(path, {k: v for k, v in layers.items() if k != missing})
    with pytest.raises(errors.BufferFileError, match=f"incomplete.exr: missing layer '{missing}'"):
        read_buffers(path)


def test_reference_needs_only_colour_layers(tmp_path, layers):
    path = str(tmp_path / "ref.exr")
    write_buffers(path, {k: layers[k] for k in REQUIRED_REFERENCE_LAYERS})
    assert set(read_buffers(path, REQUIRED_REFERENCE_LAYERS).layers) == set(REQUIRED_REFERENCE_LAYERS)


def test_nonfinite_values_become_zero_and_are_counted(tmp_path, layers):
    bad = dict(layers)
    bad["specular"] = layers["specular"].copy()
    bad["specular"][2, 3, 0] = np.nan
    bad["specular"][4, 1, 2] = np.inf
    bad["depth"] = layers["depth"].copy()
    bad["depth"][0, 0, 0] = -np.inf
    path = str(tmp_path / "nan.exr")
    write_buffers(path, bad)
    with pytest.warns(errors.NonFiniteInputWarning) as record:
        buffers = read_buffers(path)
    messages = sorted(str(w.message) for w in record)
    assert len(messages) == 2
    assert messages[0].endswith("nan.exr: layer 'depth' has 1 non-finite values (first at y=0, x=0); they were set to 0")
    assert messages[1].endswith("nan.exr: layer 'specular' has 2 non-finite values (first at y=2, x=3); they were set to 0")
    assert buffers.nonfinite == {"specular": 2, "depth": 1}
    assert buffers.layers["specular"][2, 3, 0] == 0 and buffers.layers["depth"][0, 0, 0] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", errors.NonFiniteInputWarning)
        data = U.ConvertExrToTensor(path)
    assert all(np.isfinite(v).all() for v in data.values())


def test_make_network_inputs_zeroes_nonfinite_arrays(layers):
    bad = dict(layers)
    bad["albedo"] = np.full_like(layers["albedo"], np.nan)
    data = U.make_network_inputs(bad)
    assert all(np.isfinite(v).all() for v in data.values())
    np.testing.assert_allclose(data["diffInput"][..., :3], layers["diffuse"] / EPS, rtol=1e-6)


def test_unreadable_files_name_the_file(tmp_path, layers):
    with pytest.raises(errors.BufferFileError, match="nothere.exr: no such file"):
        read_buffers(str(tmp_path / "nothere.exr"))
    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"this is not an exr file" * 10)
    with pytest.raises(errors.BufferFileError, match="garbage.exr: not an OpenEXR file"):
        read_buffers(str(garbage))
    good = str(tmp_path / "good.exr")
    write_buffers(good, layers)
    data = open(good, "rb").read()
    truncated = tmp_path / "truncated.exr"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(errors.BufferFileError, match="truncated.exr"):
        read_buffers(str(truncated))


def test_write_refuses_bad_layers_and_keeps_the_old_file(tmp_path, layers):
    path = str(tmp_path / "frame.exr")
    write_buffers(path, layers)
    before = open(path, "rb").read()
    with pytest.raises(ValueError, match="frame.exr: layer 'albedo' must be H x W x 3"):
        write_buffers(path, {**layers, "albedo": layers["albedo"][..., :2]})
    with pytest.raises(ValueError, match="frame.exr: layer 'depth' is"):
        write_buffers(path, {**layers, "depth": np.zeros((3, 3, 1))})
    with pytest.raises(ValueError, match="unknown layers"):
        write_buffers(path, {**layers, "visibility": layers["depth"]})
    assert open(path, "rb").read() == before
    assert [p.name for p in tmp_path.iterdir()] == ["frame.exr"]


# --- band-wise reading and writing ---------------------------------------------------------------

def test_bands_of_a_buffer_file_are_the_slices_of_the_whole(tmp_path):
    layers = random_layers(37, 23, seed=4)
    layers["depth"][5, 3] = np.nan
    layers["specularVariance"] = np.repeat(layers["specularVariance"], 3, axis=-1)   # a 3-channel variance
    write_buffers(str(tmp_path / "a.exr"), {k: v for k, v in layers.items() if k != "specularVariance"})
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {name: ch.pixels for name, ch in OpenEXR.File(str(tmp_path / "a.exr"), separate_channels=True)
                .channels().items()}
    channels.update({f"specularVariance.{c}": layers["specularVariance"][..., i] for i, c in enumerate("RGB")})
    channels = {k: np.asarray(v, np.float16 if k.startswith("albedo") else np.float32) for k, v in channels.items()}
    OpenEXR.File(header, channels).write(str(tmp_path / "a.exr"))   # half albedo, 3-channel variance
    with pytest.warns(errors.NonFiniteInputWarning):
        whole = read_buffers(str(tmp_path / "a.exr"))
    bands = BufferBands(str(tmp_path / "a.exr"))
    assert bands.shape == (37, 23)
    with pytest.warns(errors.NonFiniteInputWarning, match="y=5, x=3"):
        parts = [bands.rows(y, min(y + 10, 37)) for y in range(0, 37, 10)]
    for layer, array in whole.layers.items():
        np.testing.assert_array_equal(np.concatenate([p[layer] for p in parts]), array, err_msg=layer)
    assert bands.nonfinite == whole.nonfinite == {"depth": 1}
    assert tiling.image_depth_scale(bands) == U.depth_scale(whole.layers["depth"])
    del channels["normal.R"]
    OpenEXR.File(header, channels).write(str(tmp_path / "b.exr"))
    with pytest.raises(errors.BufferFileError, match="b.exr: missing layer 'normal'"):
        BufferBands(str(tmp_path / "b.exr"))
    with pytest.raises(errors.BufferFileError, match="c.exr: no such file"):
        BufferBands(str(tmp_path / "c.exr"))


INTERRUPTED_INSIDE_HEADER = """
import signal, sys
import OpenEXR
from kpcnlib.bands import BufferBands
finished = []

class InterruptedInsideHeader:   # the legacy reader, with a Ctrl-C while it is inside header()
    def __init__(self, path):
        self.file = real(path)

    def header(self):
        signal.raise_signal(signal.SIGINT)
        header = self.file.header()
        finished.append(True)
        return header

    def channels(self, *arguments):
        return self.file.channels(*arguments)

real, OpenEXR.InputFile = OpenEXR.InputFile, InterruptedInsideHeader
try:
    BufferBands(sys.argv[1])
    print("no interrupt")
except KeyboardInterrupt:
    print("interrupted after the header" if finished else "interrupted inside the header")
OpenEXR.InputFile = real
print(BufferBands(sys.argv[1]).rows(0, 6)["albedo"].shape)
try:
    signal.raise_signal(signal.SIGINT)
except KeyboardInterrupt:
    print("Python's handler again")
"""


def test_a_ctrl_c_while_a_header_is_read_comes_after_it(tmp_path):
    # OpenEXR's legacy header() crashes the process when a KeyboardInterrupt is raised inside it (the
    # Python objects it builds), so BufferBands holds the interrupt until the header is read, then
    # delivers it. In a process of its own: without that, this one would crash.
    path = str(tmp_path / "a.exr")
    write_buffers(path, random_layers(6, 5, seed=2))
    result = subprocess.run([sys.executable, "-c", INTERRUPTED_INSIDE_HEADER, path], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.splitlines() == ["interrupted after the header", "(6, 5, 3)", "Python's handler again"]


def test_layer_bands_cover_a_layer_top_to_bottom_reading_only_it():
    layers = random_layers(600, 7, seed=2)
    asked = []

    class Recording(ArraySource):
        def rows(self, y0, y1, names=None):
            asked.append((y0, y1, names))
            return super().rows(y0, y1, names)

    source = Recording(layers)
    parts = list(layer_bands(source, "depth", band=256))
    assert [p.shape[0] for p in parts] == [256, 256, 88]
    np.testing.assert_array_equal(np.concatenate(parts), layers["depth"])
    assert asked == [(0, 256, ("depth",)), (256, 512, ("depth",)), (512, 600, ("depth",))]
    assert tiling.image_depth_scale(source) == U.depth_scale(layers["depth"])


def test_band_writer_writes_what_write_buffers_writes_or_nothing(tmp_path):
    layers = {k: v for k, v in random_layers(30, 17, seed=5).items() if k in ("default", "depth")}
    with band_writer(str(tmp_path / "a.exr"), 17, 30, {"default": 3, "depth": 1}, {"kpcn.source": "x.exr",
                                                                                    "kpcn.spp": 4}) as write:
        for y in range(0, 30, 8):
            write({k: v[y:y + 8] for k, v in layers.items()})
    back = read_buffers(str(tmp_path / "a.exr"), ("default", "depth"))
    for k in layers:
        np.testing.assert_array_equal(back.layers[k], layers[k])
    assert back.attributes == {"kpcn.source": "x.exr", "kpcn.spp": 4}
    with pytest.raises(errors.OutputError, match="b.exr: 16 of 30 lines written"):
        with band_writer(str(tmp_path / "b.exr"), 17, 30, {"default": 3, "depth": 1}) as write:
            write({k: v[:16] for k, v in layers.items()})
    assert not os.path.exists(tmp_path / "b.exr") and os.listdir(tmp_path) == ["a.exr"]


def test_atomic_outputs_get_the_permissions_open_would_give(tmp_path, layers):
    """mkstemp makes its file 0600; a finished output must be as readable as one open() writes."""
    mask = os.umask(0o022)
    try:
        write_text_atomic(str(tmp_path / "a.json"), "{}\n")
        write_buffers(str(tmp_path / "b.exr"), dict(layers))
        with open(tmp_path / "c.txt", "w") as f:
            f.write("x")
    finally:
        os.umask(mask)
    expected = os.stat(tmp_path / "c.txt").st_mode & 0o777
    assert expected == 0o644
    assert [os.stat(tmp_path / n).st_mode & 0o777 for n in ("a.json", "b.exr")] == [expected, expected]


def test_features_are_assembled_in_float32_as_the_float64_concatenation_cast():
    from kpcnlib.numeric import concatenate_float32, to_float32
    rng = np.random.default_rng(2)
    parts = [rng.normal(0, 10, (5, 7, n)) for n in (3, 1, 2)]
    parts[0][0, 0, 0], parts[1][1, 1, 0], parts[2][2, 2, 1] = 1e300, -1e300, 3.4e38 * 1.5   # beyond float32
    parts.append(rng.normal(0, 1, (5, 7, 4)).astype(np.float32))
    expected = to_float32(np.concatenate(parts, axis=-1))
    got = concatenate_float32(parts)
    assert got.dtype == np.float32 and got.shape == (5, 7, 10) and np.all(np.isfinite(got))
    np.testing.assert_array_equal(got, expected)
    # and by hand, not through to_float32: the values beyond float32 at its largest, the others cast
    top = np.finfo(np.float32).max
    assert (got[0, 0, 0], got[1, 1, 3], got[2, 2, 5]) == (top, -top, top)
    inside = np.ones(got.shape, bool)
    inside[0, 0, 0] = inside[1, 1, 3] = inside[2, 2, 5] = False
    np.testing.assert_array_equal(got[inside], np.concatenate(parts, axis=-1)[inside].astype(np.float32))
