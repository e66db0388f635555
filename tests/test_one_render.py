"""One render in (issue 29 item 6) and the variance where no spread exists (kpcnlib.variance).

A single render of every converter form (--beauty/--albedo/--normal, Cycles, Mitsuba's aov, a
channel map) converts, its variances estimated from the image itself (header kpcn.variance =
spatial), and the shipped KPCN denoises it below the noisy input; the converged passthrough stays
off for such files."""

import itertools
import json
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

import denoiser
import initialize
import metrics
from conftest import ROOT
from converters import convert, sources
from kpcnlib import errors, tiling, variance
from kpcnlib.exr import read_buffers

SIZE = 48


# --- the estimate ---------------------------------------------------------------------------------

def slow_spatial_variance(image):
    """The definition, pixel by pixel: KAPPA (x - median of the 8 neighbours)^2 per channel, the
    neighbours reflected at the border without the edge pixel (np.pad 'reflect'), at most
    max(x, 0)^2, then the mean over the channels."""
    image = np.where(np.isfinite(image), image, 0).astype(np.float64)
    height, width, channels = image.shape
    reflect = lambda i, n: -i if i < 0 else (2 * (n - 1) - i if i >= n else i)  # noqa: E731
    out = np.zeros((height, width, 1))
    for y in range(height):
        for x in range(width):
            total = 0.0
            for c in range(channels):
                neighbours = [image[reflect(y + dy, height), reflect(x + dx, width), c]
                              for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
                value = image[y, x, c]
                total += min(variance.KAPPA * (value - np.median(neighbours)) ** 2, max(value, 0) ** 2)
            out[y, x, 0] = total / channels
    return out


def test_the_spatial_variance_is_its_definition_and_exactly_zero_on_a_constant_image():
    rng = np.random.default_rng(4)
    image = rng.lognormal(size=(7, 9, 3)).astype(np.float32)
    image[2, 3] = 0                       # a black pixel: variance 0
    image[4, 4, 1] = -0.2                 # negative (a specular of default - diffuse): variance 0
    image[5, 6] = 40.0                    # a firefly beside dark pixels: bounded by each one's own value
    image[1, 1, 2] = np.nan               # counts as 0
    np.testing.assert_allclose(variance.spatial_variance(image), slow_spatial_variance(image), rtol=1e-6)
    assert variance.spatial_variance(image)[2, 3, 0] == 0 and variance.spatial_variance(image).dtype == np.float32
    # a constant image (any value, however rounded) has no spread
    for value in (0.1, 3.7e-5, 12345.678):
        assert not variance.spatial_variance(np.full((6, 5, 3), value, np.float32)).any()
    # one row, one pixel: still the definition's shape, and finite
    assert variance.spatial_variance(image[:1]).shape == (1, 9, 1)
    assert np.isfinite(variance.spatial_variance(image[:1, :1])).all()
    # bands of rows give the same as the whole
    saved, variance.BAND = variance.BAND, 2
    try:
        np.testing.assert_array_equal(variance.spatial_variance(image), slow_spatial_variance(image).astype(np.float32))
    finally:
        variance.BAND = saved


def test_the_spatial_variance_is_unbiased_for_independent_noise():
    # a pixel mean of sigma^2 variance on a locally constant image: the estimate's mean is sigma^2
    rng = np.random.default_rng(5)
    sigma = 0.05
    image = 1.0 + sigma * rng.normal(size=(300, 300, 3))
    ratio = variance.spatial_variance(image).mean() / sigma ** 2
    assert 0.98 < ratio < 1.02, ratio
    # the sorting network sorts every 0/1 input (so every input: the 0-1 principle)
    for bits in itertools.product((0.0, 1.0), repeat=8):
        values = list(bits)
        for i, j in variance.SORT8:
            values[i], values[j] = min(values[i], values[j]), max(values[i], values[j])
        assert values == sorted(bits)


def test_one_render_gets_spatial_colour_variances_and_zero_feature_variances():
    rng = np.random.default_rng(6)
    layers = {name: rng.random((5, 6, 1 if name == "depth" else 3)).astype(np.float32) for name in sources.LAYERS}
    out = variance.single_render_variances(layers)
    for name in ("default", "diffuse", "specular"):
        np.testing.assert_array_equal(out[f"{name}Variance"], variance.spatial_variance(layers[name]))
        assert out[f"{name}Variance"].any()
    for name in ("albedo", "normal", "depth"):
        assert out[f"{name}Variance"].shape == (5, 6, 1) and not out[f"{name}Variance"].any()
    np.testing.assert_array_equal(convert.combine_renders([layers])["defaultVariance"], out["defaultVariance"])


# --- one real render in every form ------------------------------------------------------------------

@pytest.fixture(scope="module")
def frame():
    """A small real frame (the project's renderer): one 16-spp render's layers and a reference."""
    from renderer import render, scenes

    scene, camera, label = scenes.load("cornell", 100)
    noisy = render.render_layers(scene, camera, SIZE, SIZE, 16, 4, 11)
    reference = render.render_layers(scene, camera, SIZE, SIZE, 512, 4, 12)["default"]
    return {name: noisy[name] for name in sources.LAYERS}, reference


@pytest.fixture(scope="module")
def model():
    return denoiser.load_model(initialize.SHIPPED_WEIGHTS, "float32")


def write_exr(path, channels):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {k: np.ascontiguousarray(v, np.float32) for k, v in channels.items()}).write(str(path))


def planes(prefix, array, suffixes):
    return {f"{prefix}{c}": array[..., i] for i, c in enumerate(suffixes)}


def run_convert(*args):
    return subprocess.run([sys.executable, "-m", "converters.convert", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def check_denoised(path, reference, model, split):
    """The buffer file of one render: marked spatial, passthrough off, and KPCN below the noisy input."""
    buffer = read_buffers(str(path))
    assert buffer.attributes["kpcn.variance"] == "spatial" and buffer.attributes["kpcn.passes"] == 1
    assert not tiling.passthrough_applies(True, buffer.attributes)
    layers = buffer.layers
    assert layers["defaultVariance"].any() and not layers["albedoVariance"].any()
    if not split:
        np.testing.assert_array_equal(layers["specular"], layers["default"])
        assert not layers["diffuse"].any() and not layers["diffuseVariance"].any()
    result = tiling.denoise_image(*model, layers, converged_passthrough=False, exposure="auto")
    assert np.isfinite(result["default"]).all()
    assert result["skipped"] == ([] if split else ["diffuse"])
    noisy, denoised = metrics.relmse(layers["default"], reference), metrics.relmse(result["default"], reference)
    assert denoised < 0.5 * noisy, (denoised, noisy)
    return denoised


def test_a_beauty_with_albedo_and_normal_from_separate_files_or_one_exr(tmp_path, frame, model):
    layers, reference = frame
    write_exr(tmp_path / "beauty.exr", planes("", layers["default"], "RGB"))
    albedo = layers["albedo"].copy()
    albedo[0, 0] = [3.0, 0.5, -1.0]       # as a Cycles Denoising Albedo may be: clipped to [0, 1]
    write_exr(tmp_path / "albedo.exr", planes("", albedo, "RGB"))
    write_exr(tmp_path / "normal.exr", planes("", layers["normal"], "XYZ"))
    write_exr(tmp_path / "depth.exr", {"Z": layers["depth"][..., 0]})
    ok = run_convert(f"--beauty={tmp_path}/beauty.exr", f"--albedo={tmp_path}/albedo.exr",
                     f"--normal={tmp_path}/normal.exr", f"--depth={tmp_path}/depth.exr", f"--output={tmp_path}/a.exr")
    assert ok.returncode == 0, ok.stderr
    assert f"{SIZE}x{SIZE} from one render (beauty, albedo, normal, depth)" in ok.stdout
    check_denoised(tmp_path / "a.exr", reference, model, split=False)
    out = read_buffers(str(tmp_path / "a.exr"))
    np.testing.assert_array_equal(out.layers["default"], layers["default"])
    np.testing.assert_array_equal(out.layers["depth"], layers["depth"])
    np.testing.assert_array_equal(out.layers["albedo"], np.clip(albedo, 0, 1))
    np.testing.assert_array_equal(out.layers["defaultVariance"], variance.spatial_variance(layers["default"]))
    assert out.attributes["kpcn.source"] == "beauty.exr, albedo.exr, normal.exr, depth.exr"

    # one multilayer EXR: the beauty's plain channels, the others by layer (":LAYER" names the beauty's file)
    write_exr(tmp_path / "one.exr", planes("", layers["default"], "RGB") | planes("Albedo.", albedo, "RGB")
              | planes("N.", layers["normal"], "RGB") | {"Z.V": layers["depth"][..., 0]})
    ok = run_convert(f"--beauty={tmp_path}/one.exr", "--albedo=:Albedo", f"--normal={tmp_path}/one.exr:N",
                     "--depth=:Z", f"--output={tmp_path}/b.exr", "--spp=16")
    assert ok.returncode == 0, ok.stderr
    check_denoised(tmp_path / "b.exr", reference, model, split=False)
    b = read_buffers(str(tmp_path / "b.exr"))
    for name in ("default", "albedo", "normal", "depth", "defaultVariance"):
        np.testing.assert_array_equal(b.layers[name], out.layers[name])
    assert b.attributes["kpcn.spp"] == 16 and b.attributes["kpcn.source"] == "one.exr"

    # no depth: the depth layer is 0, and it still denoises
    layers_no_depth = convert.convert_plain(str(tmp_path / "c.exr"), f"{tmp_path}/beauty.exr",
                                            f"{tmp_path}/albedo.exr", f"{tmp_path}/normal.exr")
    assert not layers_no_depth["depth"].any()
    check_denoised(tmp_path / "c.exr", reference, model, split=False)


def test_the_beauty_form_says_what_is_missing_in_one_line(tmp_path, frame):
    layers, _ = frame
    write_exr(tmp_path / "beauty.exr", planes("", layers["default"], "RGB") | planes("alb.", layers["albedo"], "RGB"))
    no_normal = run_convert(f"--beauty={tmp_path}/beauty.exr", "--albedo=:alb", f"--output={tmp_path}/o.exr")
    assert no_normal.returncode == 2 and "add --normal" in no_normal.stderr
    wrong = run_convert(f"--beauty={tmp_path}/beauty.exr", "--albedo=:alb", "--normal=:nrm",
                        f"--output={tmp_path}/o.exr")
    assert wrong.returncode == 1 and len(wrong.stderr.splitlines()) == 1, wrong.stderr
    assert "beauty.exr: no normal (nrm.X/nrm.Y/nrm.Z or nrm.R/nrm.G/nrm.B); its layers: alb" in wrong.stderr
    plain_albedo = run_convert(f"--beauty={tmp_path}/beauty.exr", f"--albedo={tmp_path}/beauty.exr",
                               "--normal=:alb", f"--output={tmp_path}/o.exr")
    assert plain_albedo.returncode == 0, plain_albedo.stderr   # FILE alone: its plain R/G/B
    mixed = run_convert(f"--beauty={tmp_path}/beauty.exr", "--albedo=:alb", "--normal=:alb", "--from=cycles",
                        f"--output={tmp_path}/o.exr")
    assert mixed.returncode == 2 and "one render by itself" in mixed.stderr
    write_exr(tmp_path / "small.exr", planes("", layers["albedo"][:10], "RGB"))
    with pytest.raises(errors.BufferFileError, match=f"small.exr: {SIZE}x10 \\(albedo\\), but .*beauty.exr is "
                                                     f"{SIZE}x{SIZE}"):
        sources.read_plain(f"{tmp_path}/beauty.exr", f"{tmp_path}/small.exr", ":alb")


def test_the_old_failures_name_the_one_render_path(tmp_path, frame):
    # a plain render given as Cycles or aov output: the error says how to convert one render
    layers, _ = frame
    write_exr(tmp_path / "render.exr",
              planes("", layers["default"], "RGB") | planes("albedo.", layers["albedo"], "RGB"))
    for source in ("cycles", "mitsuba-aov"):
        result = run_convert(f"--from={source}", f"--output={tmp_path}/o.exr", f"{tmp_path}/render.exr")
        assert result.returncode == 1 and len(result.stderr.splitlines()) == 1, result.stderr
        assert "--beauty=B.exr --albedo=A.exr --normal=N.exr" in result.stderr
    none = run_convert(f"--output={tmp_path}/o.exr")
    assert none.returncode == 2 and "--beauty=B.exr --albedo=A.exr --normal=N.exr" in none.stderr
    help_text = run_convert("--help").stdout
    assert "--beauty" in help_text and "--albedo" in help_text and "from the image itself" in help_text


def test_one_render_of_cycles_and_of_a_channel_map(tmp_path, frame, model):
    layers, reference = frame
    # Cycles' layout of the same render: Combined, its diffuse as (DiffDir + DiffInd) x DiffCol
    colour = np.maximum(layers["albedo"], 1e-3)
    cycles = (planes("ViewLayer.Combined.", layers["default"], "RGB")
              | planes("ViewLayer.DiffDir.", layers["diffuse"] / colour, "RGB")
              | planes("ViewLayer.DiffInd.", np.zeros_like(colour), "RGB") | planes("ViewLayer.DiffCol.", colour, "RGB")
              | planes("ViewLayer.Normal.", layers["normal"], "XYZ") | {"ViewLayer.Depth.Z": layers["depth"][..., 0]})
    write_exr(tmp_path / "cycles.exr", cycles)
    ok = run_convert("--from=cycles", f"--output={tmp_path}/c.exr", f"{tmp_path}/cycles.exr")
    assert ok.returncode == 0 and "from one render" in ok.stdout, ok.stderr
    check_denoised(tmp_path / "c.exr", reference, model, split=True)   # Cycles has the split: kept

    write_exr(tmp_path / "mapped.exr", planes("rgb.", layers["default"], "RGB") | planes("a.", layers["albedo"], "RGB")
              | planes("n.", layers["normal"], "XYZ") | {"z": layers["depth"][..., 0]})
    (tmp_path / "map.json").write_text(json.dumps({"default": ["rgb.R", "rgb.G", "rgb.B"],
                                                   "albedo": ["a.R", "a.G", "a.B"],
                                                   "normal": ["n.X", "n.Y", "n.Z"], "depth": ["z"]}))
    mapped = convert.convert([str(tmp_path / "mapped.exr")], str(tmp_path / "m.exr"), "exr",
                             channel_map=str(tmp_path / "map.json"))
    np.testing.assert_array_equal(mapped["specularVariance"], variance.spatial_variance(layers["default"]))
    check_denoised(tmp_path / "m.exr", reference, model, split=False)


def test_one_render_of_mitsubas_aov_integrator(tmp_path, model):
    import renderer
    from renderer import render, scenes

    mi = renderer.mitsuba()
    scene, camera, _ = scenes.load("cornell", 100)
    integrator = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal,dd.y:depth",
                               "image": {"type": "path"}})
    sensor = render.make_sensor(mi, camera, SIZE, SIZE, 16)
    mi.render(scene, sensor=sensor, integrator=integrator, spp=16, seed=3)
    sensor.film().bitmap().write(str(tmp_path / "aov.exr"))
    reference = np.mean([np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=256, seed=10 + s))[..., :3]
                         for s in range(2)], axis=0)
    ok = run_convert("--from=mitsuba-aov", f"--output={tmp_path}/a.exr", f"{tmp_path}/aov.exr")
    assert ok.returncode == 0, ok.stderr
    check_denoised(tmp_path / "a.exr", reference, model, split=False)


def test_the_passthrough_is_on_for_spread_variances_only():
    assert tiling.passthrough_applies(True, {"kpcn.spp": 16, "kpcn.variance": "passes"})
    assert tiling.passthrough_applies(True, {})                       # files of before: as if 2 spp
    assert not tiling.passthrough_applies(True, {"kpcn.spp": 16, "kpcn.variance": "spatial"})
    assert not tiling.passthrough_applies(True, {"kpcn.variance": "spatial"})
    assert not tiling.passthrough_applies(True, {"kpcn.spp": 1})
    assert not tiling.passthrough_applies(False, {"kpcn.spp": 16})
    assert tiling.passthrough_applies(True, 16) and not tiling.passthrough_applies(True, 1)


def test_the_denoisers_missing_layer_names_the_one_render_path(tmp_path):
    # what a user meets first: a render given to the denoiser as it is
    write_exr(tmp_path / "render.exr", {c: np.ones((4, 5)) for c in "RGB"})
    with pytest.raises(errors.BufferFileError, match="missing layer 'diffuse'.*converters.convert --beauty="):
        read_buffers(str(tmp_path / "render.exr"))
