"""converters: renders of Blender Cycles, Mitsuba's aov integrator and any EXR -> buffer files."""

import json
import os
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

import denoiser
import initialize
import renderer
from conftest import ROOT
from converters import convert, sources
from kpcnlib import errors, tiling
from kpcnlib.exr import read_buffers, read_exr_channels

H, W, K = 20, 24, 4


def write_exr(path, channels, parts=None):
    """channels in one part, or with parts=[part name, ...] each channel in the part its name
    starts with (Blender 5: one part per pass, `<view layer>.<pass>`)."""
    header = lambda: {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}  # noqa: E731
    channels = {k: np.ascontiguousarray(v, np.float32) for k, v in channels.items()}
    if parts is None:
        OpenEXR.File(header(), channels).write(str(path))
        return
    OpenEXR.File([OpenEXR.Part(header(), {k: v for k, v in channels.items() if k.rsplit(".", 1)[0] == part}, part)
                  for part in parts]).write(str(path))


def cycles_passes(seed):
    """Per-render passes as Cycles defines them: Combined is the sum of the light passes, each
    light pass (direct + indirect) times its colour, plus emission and environment."""
    rng = np.random.default_rng(seed)
    p = {name: rng.random((H, W, 3)).astype(np.float32) for name in
         ("DiffDir", "DiffInd", "GlossDir", "GlossInd", "TransDir", "TransInd", "Emit", "Env")}
    p["DiffCol"] = np.full((H, W, 3), [0.8, 0.5, 0.2], np.float32)   # the colour is noise-free
    p["GlossCol"] = p["TransCol"] = np.full((H, W, 3), 0.3, np.float32)
    p["Combined"] = ((p["DiffDir"] + p["DiffInd"]) * p["DiffCol"] + (p["GlossDir"] + p["GlossInd"]) * p["GlossCol"]
                     + (p["TransDir"] + p["TransInd"]) * p["TransCol"] + p["Emit"] + p["Env"])
    normal = rng.normal(size=(H, W, 3))
    p["Normal"] = (normal / np.linalg.norm(normal, axis=-1, keepdims=True)).astype(np.float32)
    p["Depth"] = (2 + rng.random((H, W))).astype(np.float32)
    p["Depth"][:3] = 1e10   # Cycles' depth where the ray leaves the scene
    return p


def write_cycles(path, passes, view_layer="ViewLayer", long_names=False, denoising_albedo=None):
    """A Cycles multilayer EXR: Blender 2.8-4.4's layout (short pass names, one part), or with
    long_names Blender 5's (full pass names, one part per pass)."""
    rename = {"DiffDir": "Diffuse Direct", "DiffInd": "Diffuse Indirect", "DiffCol": "Diffuse Color",
              "GlossDir": "Glossy Direct", "Emit": "Emission", "Env": "Environment"} if long_names else {}
    prefix = f"{view_layer}." if view_layer else ""
    channels = {}
    for name, value in passes.items():
        label = f"{prefix}{rename.get(name, name)}"
        if name == "Depth":
            channels[f"{label}.Z"] = value
        elif name == "Normal":
            channels.update({f"{label}.{c}": value[..., i] for i, c in enumerate("XYZ")})
        else:
            channels.update({f"{label}.{c}": value[..., i] for i, c in enumerate("RGB")})
    channels[f"{prefix}Combined.A"] = np.ones((H, W), np.float32)
    if denoising_albedo is not None:
        channels.update({f"{prefix}Denoising Albedo.{c}": denoising_albedo[..., i] for i, c in enumerate("RGB")})
    write_exr(path, channels, sorted({name.rsplit(".", 1)[0] for name in channels}) if long_names else None)


def expected_variance(stack):
    """Naive reference: per pixel, the variance of the mean of K samples, averaged over channels."""
    k = len(stack)
    mean = sum(stack) / k
    return (sum((s - mean) ** 2 for s in stack) / (k - 1) / k).mean(axis=-1, keepdims=True)


def test_four_cycles_renders_become_one_buffer_file_of_means_and_spreads(tmp_path):
    renders = [cycles_passes(seed) for seed in range(K)]
    paths = [tmp_path / f"r{i}.exr" for i in range(K)]
    for path, passes in zip(paths, renders):
        write_cycles(path, passes)
    convert.convert([str(p) for p in paths], str(tmp_path / "frame.exr"), "cycles", spp=16)
    out = read_buffers(str(tmp_path / "frame.exr"))
    diffuse = [(r["DiffDir"] + r["DiffInd"]) * r["DiffCol"] for r in renders]
    specular = [r["Combined"] - d for r, d in zip(renders, diffuse)]
    np.testing.assert_allclose(out.layers["default"], np.mean([r["Combined"] for r in renders], 0), rtol=1e-6)
    np.testing.assert_allclose(out.layers["diffuse"], np.mean(diffuse, 0), rtol=1e-5)
    # specular holds everything that is not diffuse: glossy, transmission, emission, environment
    rest = [(r["GlossDir"] + r["GlossInd"]) * r["GlossCol"] + (r["TransDir"] + r["TransInd"]) * r["TransCol"]
            + r["Emit"] + r["Env"] for r in renders]
    np.testing.assert_allclose(out.layers["specular"], np.mean(rest, 0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.layers["defaultVariance"], expected_variance([r["Combined"] for r in renders]),
                               rtol=1e-4)
    np.testing.assert_allclose(out.layers["diffuseVariance"], expected_variance(diffuse), rtol=1e-4)
    np.testing.assert_allclose(out.layers["specularVariance"], expected_variance(specular), rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(out.layers["albedo"], renders[0]["DiffCol"])   # no denoising albedo: DiffCol
    assert not out.layers["albedoVariance"].any()
    np.testing.assert_allclose(out.layers["normal"], np.mean([r["Normal"] for r in renders], 0), rtol=1e-5, atol=1e-6)
    # a miss (1e10) is depth 0
    assert not out.layers["depth"][:3].any() and not out.layers["depthVariance"][:3].any()
    np.testing.assert_allclose(out.layers["depth"][3:, :, 0], np.mean([r["Depth"][3:] for r in renders], 0), rtol=1e-6)
    assert out.attributes["kpcn.passes"] == K and out.attributes["kpcn.spp"] == 16 * K

    # it denoises (the shipped model; a 20 x 24 frame is one tile)
    model, config = denoiser.load_model(initialize.SHIPPED_WEIGHTS, "float32")
    result = tiling.denoise_image(model, config, out.layers)
    assert result["default"].shape == (H, W, 3) and np.isfinite(result["default"]).all()
    assert result["skipped"] == []


def test_cycles_files_of_blender_5_the_denoising_albedo_clipped_and_no_view_layer(tmp_path):
    renders = [cycles_passes(seed) for seed in range(2)]
    albedo = np.full((H, W, 3), 0.6, np.float32)
    # Cycles' Denoising Albedo past a mirror: the light's radiance (measured up to 57), the sky's colour
    albedo[2, 3], albedo[4, 5], albedo[6, 7] = [25.0, 20.0, 12.0], [0.45, 0.6, 1.7], [-0.1, 0.3, 0.2]
    for i, passes in enumerate(renders):
        write_cycles(tmp_path / f"long{i}.exr", passes, long_names=True, denoising_albedo=albedo)
        write_cycles(tmp_path / f"short{i}.exr", passes, view_layer="")
    assert len(OpenEXR.File(str(tmp_path / "long0.exr")).parts) > 1   # Blender 5: a part per pass
    long = convert.convert([str(tmp_path / f"long{i}.exr") for i in range(2)], str(tmp_path / "a.exr"))
    short = convert.convert([str(tmp_path / f"short{i}.exr") for i in range(2)], str(tmp_path / "b.exr"))
    np.testing.assert_array_equal(long["albedo"], np.clip(albedo, 0, 1))
    assert long["albedo"][2, 3].tolist() == [1, 1, 1] and long["albedo"][4, 5].tolist() == pytest.approx([0.45, 0.6, 1])
    for layer in ("default", "diffuse", "specular", "normal", "depth"):
        np.testing.assert_array_equal(long[layer], short[layer])


def test_a_missing_pass_is_named_with_what_to_enable(tmp_path):
    passes = cycles_passes(0)
    del passes["DiffInd"], passes["Depth"]
    write_cycles(tmp_path / "a.exr", passes)
    with pytest.raises(errors.BufferFileError, match=r"a.exr: view layer 'ViewLayer' lacks the pass\(es\) DiffInd, Depth; "
                                                r"enable DiffInd: Passes > Light > Diffuse: Indirect"):
        sources.read_cycles(str(tmp_path / "a.exr"))
    write_exr(tmp_path / "flat.exr", {c: np.zeros((H, W)) for c in "RGB"})
    with pytest.raises(errors.BufferFileError, match="flat.exr: no Cycles Combined pass"):
        sources.read_cycles(str(tmp_path / "flat.exr"))
    write_cycles(tmp_path / "b.exr", cycles_passes(0), view_layer="Other")
    with pytest.raises(errors.BufferFileError, match="no view layer 'ViewLayer'.*found: Other"):
        sources.read_cycles(str(tmp_path / "b.exr"), "ViewLayer")


def test_equal_seeds_and_other_sizes_are_refused(tmp_path):
    write_cycles(tmp_path / "a.exr", cycles_passes(0))
    write_cycles(tmp_path / "b.exr", cycles_passes(0))
    with pytest.raises(errors.BufferFileError, match="b.exr: the same image as .*a.exr; render each pass with its own seed"):
        convert.convert([str(tmp_path / "a.exr"), str(tmp_path / "b.exr")], str(tmp_path / "o.exr"))
    global H
    saved, H = H, 10
    try:
        write_cycles(tmp_path / "c.exr", cycles_passes(1))
    finally:
        H = saved
    with pytest.raises(errors.BufferFileError, match="c.exr: 24x10, but .*a.exr is 24x20"):
        convert.convert([str(tmp_path / "a.exr"), str(tmp_path / "c.exr")], str(tmp_path / "o.exr"))
    assert not os.path.exists(tmp_path / "o.exr")


def test_cli_converts_and_names_bad_input_in_one_line(tmp_path):
    for i in range(2):
        write_cycles(tmp_path / f"r{i}.exr", cycles_passes(i))
    run = lambda *args: subprocess.run([sys.executable, "-m", "converters.convert", *args], cwd=ROOT,  # noqa: E731
                                       capture_output=True, text=True, timeout=120)
    ok = run("--from=cycles", f"--output={tmp_path}/out.exr", f"{tmp_path}/r0.exr", f"{tmp_path}/r1.exr")
    assert ok.returncode == 0 and "24x20 from 2 renders" in ok.stdout, ok.stderr
    loaded = subprocess.run([sys.executable, "-c", "import sys, converters.convert; print('tensorflow' in sys.modules)"],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert loaded.stdout.strip() == "False"   # the converter does not load TensorFlow
    # one render converts too (tests/test_one_render.py), its variance from the image itself
    one = run("--from=cycles", f"--output={tmp_path}/one.exr", f"{tmp_path}/r0.exr")
    assert one.returncode == 0 and "24x20 from one render" in one.stdout, one.stderr
    assert read_buffers(str(tmp_path / "one.exr")).attributes["kpcn.variance"] == "spatial"
    assert read_buffers(str(tmp_path / "out.exr")).attributes["kpcn.variance"] == "passes"
    none = run("--from=cycles", f"--output={tmp_path}/out.exr")
    assert none.returncode == 2 and "K >= 2 with different seeds" in none.stderr
    bad = run("--from=cycles", f"--output={tmp_path}/x.exr", f"{tmp_path}/r0.exr", f"{tmp_path}/missing.exr")
    assert bad.returncode == 1 and "missing.exr: no such file" in bad.stderr and len(bad.stderr.splitlines()) == 1


def test_mitsuba_aov_renders_of_a_built_in_scene(tmp_path):
    mi = renderer.mitsuba()
    from renderer import render, scenes

    scene, camera, _ = scenes.load("cornell", 0)
    sensor = render.make_sensor(mi, camera, 32, 24, 4)
    integrator = mi.load_dict({"type": "aov", "aovs": "albedo:albedo,nn:sh_normal,dd.y:depth",
                               "image": {"type": "path"}})
    paths = []
    for seed in range(K):
        mi.render(scene, sensor=sensor, integrator=integrator, spp=4, seed=seed + 1)
        paths.append(str(tmp_path / f"aov{seed}.exr"))
        sensor.film().bitmap().write(paths[-1])
    channels = [read_exr_channels(p)[1] for p in paths]
    beauty = [np.stack([c[n] for n in "RGB"], -1) for c in channels]
    for aovs in ("", "albedo:albedo,nn:sh_normal,dd.y:depth"):   # detected, or named as in the XML
        layers = convert.convert(paths, str(tmp_path / "frame.exr"), "mitsuba-aov", aovs=aovs)
        np.testing.assert_allclose(layers["default"], np.mean(beauty, 0), rtol=1e-5)
        np.testing.assert_allclose(layers["defaultVariance"], expected_variance(beauty), rtol=1e-3, atol=1e-12)
        np.testing.assert_allclose(layers["albedo"], np.mean([np.stack([c[f"albedo.{n}"] for n in "RGB"], -1)
                                                              for c in channels], 0), rtol=1e-5)
        np.testing.assert_allclose(layers["depth"][..., 0], np.mean([c["dd.y.T"] for c in channels], 0), rtol=1e-5)
    # no split: the beauty is specular (the default), diffuse zero and skipped
    np.testing.assert_array_equal(layers["specular"], layers["default"])
    assert not layers["diffuse"].any()
    out = read_buffers(str(tmp_path / "frame.exr"))
    model, config = denoiser.load_model(initialize.SHIPPED_WEIGHTS, "float32")
    result = tiling.denoise_image(model, config, out.layers)
    assert np.isfinite(result["default"]).all() and result["skipped"] == ["diffuse"]
    as_diffuse = convert.convert(paths, str(tmp_path / "d.exr"), "mitsuba-aov", split_missing="diffuse")
    np.testing.assert_array_equal(as_diffuse["diffuse"], layers["default"])
    assert not as_diffuse["specular"].any()
    # an aov render without a normal says what to add
    del channels[0]["nn.X"]
    write_exr(tmp_path / "no_normal.exr", channels[0])
    with pytest.raises(errors.BufferFileError, match="no_normal.exr: no normal in the aov render"):
        sources.read_mitsuba_aov(str(tmp_path / "no_normal.exr"), "albedo:albedo,nn:sh_normal,dd.y:depth")


def test_a_channel_map_reads_any_layout_and_adds_passes(tmp_path):
    rng = np.random.default_rng(3)
    renders = []
    for i in range(3):
        c = {name: rng.random((H, W)).astype(np.float32) for name in
             ("dd.R", "dd.G", "dd.B", "di.R", "di.G", "di.B", "spec.R", "spec.G", "spec.B",
              "alb.R", "alb.G", "alb.B", "N.X", "N.Y", "N.Z", "Z")}
        write_exr(tmp_path / f"c{i}.exr", c)
        renders.append(c)
    mapping = {"diffuse": [["dd.R", "dd.G", "dd.B"], ["di.R", "di.G", "di.B"]], "specular": ["spec.R", "spec.G", "spec.B"],
               "albedo": ["alb.R", "alb.G", "alb.B"], "normal": ["N.X", "N.Y", "N.Z"], "depth": ["Z"]}
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    layers = convert.convert([str(tmp_path / f"c{i}.exr") for i in range(3)], str(tmp_path / "o.exr"), "exr",
                             channel_map=str(tmp_path / "map.json"))
    rgb = lambda c, p: np.stack([c[f"{p}.{n}"] for n in "RGB"], -1)  # noqa: E731
    diffuse = [rgb(c, "dd") + rgb(c, "di") for c in renders]
    np.testing.assert_allclose(layers["diffuse"], np.mean(diffuse, 0), rtol=1e-6)
    np.testing.assert_allclose(layers["default"], np.mean([d + rgb(c, "spec") for d, c in zip(diffuse, renders)], 0),
                               rtol=1e-6)
    np.testing.assert_allclose(layers["diffuseVariance"], expected_variance(diffuse), rtol=1e-4)
    (tmp_path / "bad.json").write_text(json.dumps({"default": ["spec.R", "spec.G", "spec.B"], "albedo": ["alb.R", "alb.G", "alb.B"]}))
    with pytest.raises(errors.BufferFileError, match="bad.json: names no channels for normal, depth"):
        sources.channel_map_layers(str(tmp_path / "c0.exr"), sources.load_channel_map(str(tmp_path / "bad.json")),
                                   map_path=str(tmp_path / "bad.json"))
    (tmp_path / "typo.json").write_text(json.dumps({"diffuze": ["R", "G", "B"]}))
    with pytest.raises(errors.BufferFileError, match=r"typo.json: unknown layers \['diffuze'\]"):
        sources.load_channel_map(str(tmp_path / "typo.json"))


@pytest.mark.parametrize("value", [{"R": "alb.R", "G": "alb.G", "B": "alb.B"}, 1, True, "alb.R", []])
def test_a_channel_map_value_of_another_type_is_one_error_naming_the_file(tmp_path, value):
    (tmp_path / "map.json").write_text(json.dumps({"albedo": value}))
    with pytest.raises(errors.BufferFileError, match=r"map.json: 'albedo' must be 3 channel name\(s\) or a list of such"):
        sources.load_channel_map(str(tmp_path / "map.json"))


def test_malformed_aovs_and_an_output_over_an_input_are_usage_errors(tmp_path, capsys):
    write_exr(tmp_path / "a.exr", {c: np.ones((H, W), np.float32) for c in ("R", "G", "B")})
    before = (tmp_path / "a.exr").read_bytes()
    run = lambda *flags: convert.COMMAND.run(convert.main, ["convert", *flags])  # noqa: E731
    assert run("--from=mitsuba-aov", "--aovs=albedo,nn:sh_normal", f"--output={tmp_path}/o.exr", str(tmp_path / "a.exr")) == 2
    assert "--aovs: 'albedo' is not <name>:<type>" in capsys.readouterr().err
    assert run("--from=cycles", f"--output={tmp_path}/a.exr", str(tmp_path / "a.exr")) == 2
    assert f"--output={tmp_path}/a.exr is one of the renders it is made from" in capsys.readouterr().err
    assert run(f"--beauty={tmp_path}/a.exr", f"--albedo={tmp_path}/a.exr", f"--normal={tmp_path}/a.exr",
               f"--output={tmp_path}/./a.exr") == 2
    assert "is one of the renders it is made from" in capsys.readouterr().err
    assert (tmp_path / "a.exr").read_bytes() == before
