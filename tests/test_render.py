"""The renderer: layer semantics, agreement with Mitsuba's `path`, variance, scenes, CLI, dataset."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from renderer import render, scenes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def mi():
    return render.mitsuba()


def box_scene(mi, objects: dict, walls_bsdf=None, light_radiance=8.0):
    """A closed 2x2x2 box with a ceiling light; `objects` are added as given."""
    T = mi.ScalarTransform4f
    walls_bsdf = walls_bsdf or {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.5, 0.4]}}
    scene = {"type": "scene"}
    for name, (position, axis, angle) in {"floor": ([0, -1, 0], [1, 0, 0], -90),
                                          "ceiling": ([0, 1, 0], [1, 0, 0], 90),
                                          "back": ([0, 0, -1], [0, 1, 0], 0),
                                          "left": ([-1, 0, 0], [0, 1, 0], 90),
                                          "right": ([1, 0, 0], [0, 1, 0], -90)}.items():
        scene[name] = {"type": "rectangle", "to_world": T().translate(position).rotate(axis, angle),
                       "bsdf": walls_bsdf}
    scene["light"] = {"type": "rectangle",
                      "to_world": T().translate([0, 0.99, 0]).rotate([1, 0, 0], 90).scale(0.4),
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [light_radiance] * 3}}}
    scene.update(objects)
    camera = {"fov": 45, "to_world": T().look_at(origin=[0, 0, 3.5], target=[0, 0, 0], up=[0, 1, 0])}
    return mi.load_dict(scene), camera


def mixed_scene(mi):
    """Glass, a mirror and roughplastic: the scene of the agreement test."""
    return box_scene(mi, {
        "glass": {"type": "sphere", "center": [-0.45, -0.6, 0.2], "radius": 0.35,
                  "bsdf": {"type": "dielectric", "int_ior": 1.5}},
        "mirror": {"type": "sphere", "center": [0.45, -0.6, -0.3], "radius": 0.35,
                   "bsdf": {"type": "conductor", "material": "none"}},
        "plastic": {"type": "sphere", "center": [0.0, 0.1, -0.5], "radius": 0.3,
                    "bsdf": {"type": "roughplastic", "alpha": 0.2,
                             "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.8]}}},
    })


def pass_means(mi, scene, camera, integrator, size, spp, seeds):
    """Per-seed image of `integrator` (passes x H x W x 3, float64)."""
    sensor = render.make_sensor(mi, camera, size, size, spp)
    return np.stack([np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=spp, seed=s),
                              dtype=np.float64)[..., :3] for s in seeds])


def test_image_mean_agrees_with_mitsuba_path(mi):
    scene, camera = mixed_scene(mi)
    ours = pass_means(mi, scene, camera, mi.load_dict({"type": "kpcn_split_path"}), 24, 256, range(100, 108))
    path = pass_means(mi, scene, camera, mi.load_dict({"type": "path"}), 24, 256, range(200, 208))
    # z-test per colour channel on the image mean, with the spread of the independent passes.
    for c in range(3):
        a, b = ours[..., c].mean(axis=(1, 2)), path[..., c].mean(axis=(1, 2))
        z = (a.mean() - b.mean()) / np.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
        assert abs(z) < 4.5, f"channel {c}: ours {a.mean():.5f}, path {b.mean():.5f}, z = {z:.2f}"
    # ... and it is not a vacuous test: the image is lit and a bias of 1% would show (z > 4.5).
    standard_error = ours.mean(axis=(1, 2, 3)).std(ddof=1) / np.sqrt(len(ours))
    assert ours.mean() > 0.05 and standard_error < 0.01 / 4.5 * ours.mean()


def test_components_add_up_and_specular_is_not_negative(mi):
    scene, camera = mixed_scene(mi)
    layers = render.render_layers(scene, camera, 20, 20, spp=16, passes=2, seed=3)
    np.testing.assert_allclose(layers["diffuse"] + layers["specular"], layers["default"], rtol=1e-5, atol=1e-6)
    assert layers["specular"].min() > -1e-5 * max(1.0, layers["default"].max())
    assert layers["diffuse"].min() >= 0
    assert layers["diffuse"].mean() > 0.01 and layers["specular"].mean() > 0.01


def test_lambertian_scene_is_all_diffuse_except_the_visible_light(mi):
    scene, camera = box_scene(mi, {})
    layers = render.render_layers(scene, camera, 24, 24, spp=16, passes=2, seed=5)
    light_only = layers["albedo"].max(axis=-1) == 0     # the emitter has no diffuse reflectance
    walls_only = np.all(np.abs(layers["albedo"] - [0.6, 0.5, 0.4]) < 1e-6, axis=-1)
    assert light_only.any() and walls_only.mean() > 0.8
    assert np.abs(layers["specular"][walls_only]).max() < 1e-5
    assert layers["diffuse"][light_only].max() == 0
    assert layers["specular"][light_only].min() > 7.9     # the light's radiance, 8


def test_conductor_scene_has_no_diffuse_component(mi):
    conductor = {"type": "roughconductor", "material": "Cu", "alpha": 0.3}
    scene, camera = box_scene(mi, {}, walls_bsdf=conductor)
    layers = render.render_layers(scene, camera, 16, 16, spp=8, passes=2, seed=6)
    assert layers["diffuse"].max() == 0 and layers["albedo"].max() == 0
    assert layers["specular"].mean() > 0


def test_a_bsdf_that_ignores_the_lobe_mask_is_all_specular(mi):
    # Mitsuba's principled, loaded as itself (not through the scene loaders, which wrap it), ignores
    # the context's lobe mask: its "diffuse" evaluation is the whole BSDF. Counted as diffuse (as
    # renderer 1 did), its highlights were divided by the base colour; unsplittable, it is specular.
    principled = {"type": "principled", "metallic": 0.0, "roughness": 0.3,
                  "base_color": {"type": "rgb", "value": [0.05, 0.3, 0.6]}}
    scene, camera = box_scene(mi, {}, walls_bsdf=principled)
    layers = render.render_layers(scene, camera, 16, 16, spp=8, passes=2, seed=6)
    walls = layers["albedo"].max(axis=-1) > 0
    assert walls.mean() > 0.8 and layers["default"][walls].mean() > 0.01
    assert layers["diffuse"].max() == 0
    np.testing.assert_allclose(layers["specular"], layers["default"], rtol=1e-6, atol=1e-7)
    # the albedo stays Mitsuba's diffuse reflectance of it (the base colour): a feature only
    assert np.all(np.abs(layers["albedo"] - [0.05, 0.3, 0.6]) < 1e-6, axis=-1).mean() > 0.7


def burley_diffuse(wi, wo, base_color, roughness, flatness=0.0):
    """Burley 2012 ("Physically Based Shading at Disney", 5.3), in its own form: the diffuse
    f_d = base/pi (1 + (F_D90 - 1)(1 - cos_l)^5)(1 + (F_D90 - 1)(1 - cos_v)^5), F_D90 = 0.5 + 2 r cos_d^2,
    blended by `flatness` with the Hanrahan-Krueger-like subsurface term; times cos_o. (N, 3)."""
    cos_i, cos_o = wi[:, 2:], wo[:, 2:]
    half = (wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True)
    cos_d = np.sum(half * wo, axis=1, keepdims=True)
    fl, fv = (1 - cos_i) ** 5, (1 - cos_o) ** 5
    fd90 = 0.5 + 2 * roughness * cos_d ** 2
    diffuse = (1 + (fd90 - 1) * fl) * (1 + (fd90 - 1) * fv)
    fss90 = roughness * cos_d ** 2
    fss = (1 + (fss90 - 1) * fl) * (1 + (fss90 - 1) * fv)
    subsurface = 1.25 * (fss * (1 / (cos_i + cos_o) - 0.5) + 0.5)
    return np.asarray(base_color) / np.pi * ((1 - flatness) * diffuse + flatness * subsurface) * cos_o


@pytest.mark.parametrize("flatness", [None, 0.6])
def test_split_principled_is_principled_with_its_diffuse_lobe_apart(mi, flatness):
    import drjit as dr
    parameters = {"base_color": {"type": "rgb", "value": [0.2, 0.5, 0.8]}, "metallic": 0.3, "spec_trans": 0.2,
                  "roughness": 0.4, "sheen": 0.5, "clearcoat": 0.5}
    if flatness is not None:
        parameters["flatness"] = flatness
    principled = mi.load_dict({"type": "principled", **parameters})
    split = mi.load_dict({"type": "kpcn_principled", **parameters})
    rng = np.random.default_rng(0)

    def upper_hemisphere(n):
        v = rng.normal(size=(n, 3))
        v[:, 2] = np.abs(v[:, 2]) + 1e-3
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    n = 512
    wi, wo = upper_hemisphere(n), upper_hemisphere(n)
    wo[-64:, 2] *= -1                                    # some transmission directions too
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi, si.sh_frame, si.n = mi.Vector3f(wi.T), mi.Frame3f(mi.Vector3f(0, 0, 1)), mi.Vector3f(0, 0, 1)
    directions = mi.Vector3f(wo.T)
    whole, diffuse_only, rest_only = mi.BSDFContext(), mi.BSDFContext(), mi.BSDFContext()
    diffuse_only.type_mask = mi.BSDFFlags.Diffuse
    rest_only.type_mask = int(mi.BSDFFlags.All) & ~int(mi.BSDFFlags.Diffuse)
    value = lambda bsdf, ctx: np.array(bsdf.eval(ctx, si, directions), dtype=np.float64).T
    # sampled and evaluated as principled: the same values, densities and samples
    np.testing.assert_array_equal(value(split, whole), value(principled, whole))
    np.testing.assert_array_equal(np.array(split.pdf(whole, si, directions)),
                                  np.array(principled.pdf(whole, si, directions)))
    u1, u2 = mi.Float(rng.uniform(size=n)), mi.Point2f(rng.uniform(size=(2, n)))
    (bs_a, w_a), (bs_b, w_b) = split.sample(whole, si, u1, u2), principled.sample(whole, si, u1, u2)
    np.testing.assert_array_equal(np.array(bs_a.wo), np.array(bs_b.wo))
    np.testing.assert_array_equal(np.array(w_a), np.array(w_b))
    # its diffuse lobe is Burley's, weighted (1 - metallic)(1 - spec_trans); the rest is the remainder
    weight = (1 - 0.3) * (1 - 0.2)
    expected = weight * burley_diffuse(wi, wo, [0.2, 0.5, 0.8], 0.4, flatness or 0.0)
    expected[wo[:, 2] < 0] = 0
    np.testing.assert_allclose(value(split, diffuse_only), expected, rtol=2e-5, atol=1e-7)
    rest = value(split, rest_only)
    assert rest.min() >= 0 and rest.max() > 0
    np.testing.assert_allclose(value(split, diffuse_only) + rest, value(principled, whole), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.array(split.eval_diffuse_reflectance(si)).T[0], weight * np.array([0.2, 0.5, 0.8]),
                               rtol=1e-6)


def test_a_scene_dict_gets_the_split_principled_at_any_depth(mi):
    from renderer import integrator
    scene = {"type": "scene", "a": {"type": "sphere", "bsdf": {"type": "twosided", "inner": {"type": "principled",
                                                                                           "metallic": 0.5}}},
             "b": {"type": "cube", "bsdf": {"type": "roughplastic"}}}
    split = integrator.with_split_principled(scene)
    assert split["a"]["bsdf"]["inner"] == {"type": integrator.PRINCIPLED_SPLIT_NAME, "metallic": 0.5}
    assert split["b"] == scene["b"] and scene["a"]["bsdf"]["inner"]["type"] == "principled"   # a copy
    assert any("SplitPrincipledBSDF" in str(shape.bsdf()) for shape in mi.load_dict(split).shapes())


def principled_walls_xml(tmp_path, metallic: float) -> str:
    """The box of box_scene as an XML file: principled walls (inside `twosided`) with a base colour
    texture next to the file (a relative path), a ceiling light and a camera."""
    from PIL import Image
    texture = np.zeros((8, 8, 3), dtype=np.uint8)
    texture[...] = (40, 120, 200)
    texture[::2, ::2] = (200, 160, 60)
    Image.fromarray(texture).save(tmp_path / "checks.png")
    walls = ""
    for position, axis, angle in (("0,-1,0", "1,0,0", -90), ("0,1,0", "1,0,0", 90), ("0,0,-1", "0,1,0", 0),
                                  ("-1,0,0", "0,1,0", 90), ("1,0,0", "0,1,0", -90)):
        walls += (f'<shape type="rectangle"><transform name="to_world"><rotate value="{axis}" angle="{angle}"/>'
                  f'<translate value="{position}"/></transform><ref id="walls"/></shape>')
    text = f"""<scene version="3.0.0">
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0,0,3.5" target="0,0,0" up="0,1,0"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/></film>
    </sensor>
    <bsdf type="twosided" id="walls"><bsdf type="principled">
        <texture type="bitmap" name="base_color"><string name="filename" value="checks.png"/></texture>
        <float name="roughness" value="0.3"/><float name="metallic" value="{metallic}"/>
    </bsdf></bsdf>
    {walls}
    <shape type="rectangle"><transform name="to_world"><scale value="0.4"/><rotate value="1,0,0" angle="90"/>
        <translate value="0,0.99,0"/></transform>
        <emitter type="area"><rgb name="radiance" value="8"/></emitter></shape>
</scene>"""
    path = tmp_path / "principled_box.xml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("metallic", [0.0, 1.0])
def test_principled_of_an_xml_scene_is_split(mi, tmp_path, metallic):
    path = principled_walls_xml(tmp_path, metallic)
    scene, camera, _ = scenes.load(path)
    assert any("SplitPrincipledBSDF" in str(shape.bsdf()) for shape in scene.shapes())   # inside twosided
    layers = render.render_layers(scene, camera, 16, 16, spp=16, passes=2, seed=6)
    walls = (layers["depth"][..., 0] > 0) & (layers["default"].max(axis=-1) < 4)   # not the light (8)
    assert walls.mean() > 0.8 and layers["default"][walls].mean() > 0.01
    np.testing.assert_allclose(layers["diffuse"] + layers["specular"], layers["default"], rtol=1e-5, atol=1e-6)
    assert layers["specular"].min() > -1e-5 * layers["default"].max()
    if metallic == 0:   # a dielectric: mostly diffuse, its highlights specular, the texture the albedo
        assert layers["diffuse"][walls].mean() > 0.5 * layers["default"][walls].mean()
        assert layers["specular"][walls].mean() > 0.01 * layers["default"][walls].mean()
        assert layers["albedo"][walls].max() > 0.5 and layers["albedo"][walls].min() < 0.2
    else:               # a metal: no diffuse lobe, no albedo
        assert layers["diffuse"].max() == 0 and layers["albedo"].max() == 0
    # the wrapper renders principled's beauty: the same scene loaded by Mitsuba itself, same seed
    plain = mi.load_file(path)
    sensor = render.make_sensor(mi, camera, 16, 16, 16)
    integrator = mi.load_dict({"type": "kpcn_split_path"})
    ours, theirs = (np.array(mi.render(s, sensor=sensor, integrator=integrator, spp=16, seed=9))[..., :3]
                    for s in (scene, plain))
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-7)


def test_a_bsdf_that_honours_the_lobe_mask_is_still_split(mi):
    plastic = {"type": "roughplastic", "alpha": 0.2, "diffuse_reflectance": {"type": "rgb", "value": [0.5] * 3}}
    scene, camera = box_scene(mi, {}, walls_bsdf=plastic)
    layers = render.render_layers(scene, camera, 16, 16, spp=8, passes=2, seed=6)
    walls = layers["albedo"].max(axis=-1) > 0
    diffuse, specular = layers["diffuse"][walls].mean(), layers["specular"][walls].mean()
    assert diffuse > 0.01 and specular > 0.01


def test_albedo_is_followed_through_a_mirror(mi):
    T = mi.ScalarTransform4f
    scene, camera = box_scene(mi, {"mirror": {"type": "rectangle", "bsdf": {"type": "conductor", "material": "none"},
                                              "to_world": T().translate([0, 0, -0.9]).rotate([0, 1, 0], 25)
                                              .scale(0.5)}})
    layers = render.render_layers(scene, camera, 16, 16, spp=4, passes=2, seed=7)
    centre = layers["albedo"][8, 8]
    np.testing.assert_allclose(centre, [0.6, 0.5, 0.4], rtol=1e-5)   # the right wall, seen in the mirror
    angle = np.radians(25)
    np.testing.assert_allclose(layers["normal"][8, 8], [np.sin(angle), 0, np.cos(angle)], atol=1e-5)
    assert abs(layers["depth"][8, 8, 0] - 4.4) < 0.05
    assert layers["diffuse"][8, 8].mean() > 0


@pytest.mark.parametrize("method", ["passes", "moments"])
def test_variance_layers_match_the_spread_of_independent_renders(mi, method):
    scene, camera = mixed_scene(mi)
    renders = [render.render_layers(scene, camera, 16, 16, spp=16, passes=4, seed=1000 + r,
                                    variance_method=method) for r in range(12)]
    for layer in ("default", "diffuse", "normal", "depth"):
        values = np.stack([r[layer] for r in renders])                          # R x H x W x C
        empirical = values.var(axis=0, ddof=1).mean(axis=-1)                      # H x W
        estimated = np.mean([r[layer + "Variance"][..., 0] for r in renders], axis=0)
        ratio = empirical.mean() / estimated.mean()
        assert 0.7 < ratio < 1.4, f"{method} {layer}: empirical / estimated variance = {ratio:.3f}"


@pytest.mark.parametrize("method, spp, passes", [("moments", 6, 0), ("passes", 6, 3), ("passes", 6, 0)])
def test_variance_layers_are_exactly_the_sample_variance_of_the_mean(mi, monkeypatch, method, spp, passes):
    """The variance arithmetic on known samples: Mitsuba's render is replaced by one that returns
    the integrator's channels (per-sample means, then with `moments` the means of each layer's
    sum of x_c^2) of samples drawn here. Each layer's variance must be the NumPy variance of its
    pixel mean: moments, mean_c var(x_c, ddof=1) / spp; equal passes, mean_c var(pass means,
    ddof=1) / passes; unequal passes (6 spp in AUTO's 4: 2, 2, 1, 1), sum_i n_i (m_i - m)^2 /
    ((P - 1) spp)."""
    from renderer.integrator import MOMENT_LAYERS
    height, width = 4, 5
    drawn = []   # each call's samples, layer -> n x H x W x C

    def fake_render(scene, sensor, integrator, spp, seed):
        rng = np.random.default_rng(seed)
        samples = {"default": rng.lognormal(0, 1.0, (spp, height, width, 3)),
                   "albedo": rng.uniform(0, 1, (spp, height, width, 3)),
                   "normal": rng.normal(0, 1, (spp, height, width, 3)),
                   "depth": rng.uniform(1, 9, (spp, height, width, 1))}
        samples["diffuse"] = samples["default"] * rng.uniform(0, 1, (spp, height, width, 3))
        samples["specular"] = samples["default"] - samples["diffuse"]
        drawn.append(samples)
        channels = [samples[name].mean(axis=0) for name in ("default", "diffuse", "albedo", "normal", "depth")]
        channels += [np.square(samples[name]).sum(axis=-1, keepdims=True).mean(axis=0) for name in MOMENT_LAYERS]
        channels = channels if method == "moments" else channels[:5]
        return np.concatenate(channels, axis=-1).astype(np.float32)

    monkeypatch.setattr(mi, "render", fake_render)
    layers = render.render_layers(None, {"fov": 40, "to_world": mi.ScalarTransform4f()}, width, height,
                                  spp=spp, passes=passes, seed=3, variance_method=method)
    sizes = render.pass_sizes(spp, passes, method)
    assert [len(d["default"]) for d in drawn] == sizes
    for name in ("default", "diffuse", "specular", "albedo", "normal", "depth"):
        every = np.concatenate([d[name] for d in drawn])                     # spp x H x W x C
        np.testing.assert_allclose(layers[name], every.mean(axis=0), rtol=1e-5, atol=1e-6)
        if method == "moments":
            expected = every.var(axis=0, ddof=1).mean(axis=-1) / spp
        else:
            means = np.stack([d[name].mean(axis=0) for d in drawn])            # P x H x W x C
            n = np.asarray(sizes, np.float64)[:, None, None, None]
            expected = (n * np.square(means - every.mean(axis=0))).sum(axis=0).mean(axis=-1) / ((len(sizes) - 1) * spp)
            if len(set(sizes)) == 1:   # the same, as the textbook's variance of the passes' means
                np.testing.assert_allclose(expected, means.var(axis=0, ddof=1).mean(axis=-1) / len(sizes), rtol=1e-9)
        np.testing.assert_allclose(layers[name + "Variance"][..., 0], expected, rtol=2e-4, atol=1e-7, err_msg=name)
    assert sizes == {"moments": [6], "passes": [2, 2, 2] if passes else [2, 2, 1, 1]}[method]


def test_distinct_seeds_give_independent_noise_and_equal_seeds_repeat(mi):
    scene, camera = mixed_scene(mi)
    a = render.render_layers(scene, camera, 12, 12, spp=4, passes=2, seed=1)
    b = render.render_layers(scene, camera, 12, 12, spp=4, passes=2, seed=1)
    c = render.render_layers(scene, camera, 12, 12, spp=4, passes=2, seed=2)
    np.testing.assert_array_equal(a["default"], b["default"])
    assert not np.allclose(a["default"], c["default"])
    seeds = {render.stream_seed("cornell", 0, "reference")} | {
        render.stream_seed("cornell", 0, "noisy", spp) for spp in (4, 16, 64)}
    assert len(seeds) == 4


def test_mis_weight_is_the_power_heuristic_and_finite_at_extreme_densities(mi):
    from renderer import integrator
    a = [1.0, 2.0, 1.0, 0.0, 0.0, 1e-25, 1e30, 1e30, float("inf"), 1.0, float("inf")]
    b = [1.0, 1.0, 2.0, 1.0, 0.0, 1e-25, 1e30, 1.0, 1.0, float("inf"), float("inf")]
    w = np.array(integrator.mis_weight(mi.Float(a), mi.Float(b)))
    # a^2 / (a^2 + b^2) in float64, 0 where a is 0 or both are infinite
    with np.errstate(all="ignore"):
        a64, b64 = np.array(a), np.array(b)
        expected = np.where(a64 > 0, 1 / (1 + np.square(b64 / a64)), 0)
    expected[-1] = 0
    np.testing.assert_allclose(w, expected, rtol=1e-6, atol=0)


def test_a_path_that_meets_a_non_finite_value_adds_nothing(mi):
    """One emitter of NaN radiance (as a NaN texel or a NaN density would give): its paths are
    dropped and every layer stays finite; the rest of the image is what it is without it."""
    T = mi.ScalarTransform4f
    def scene(bad_radiance):
        objects = {"floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                             "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90).scale(3)},
                   "light": {"type": "rectangle", "to_world": T().translate([0, 0.5, 0]).rotate([1, 0, 0], 90).scale(0.5),
                             "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [5.0] * 3}}},
                   "bad": {"type": "sphere", "center": [1.5, -0.5, 0], "radius": 0.3,
                           "emitter": {"type": "area", "radiance": {"type": "rgb", "value": bad_radiance}}}}
        return mi.load_dict({"type": "scene", **objects})
    camera = {"fov": 60, "to_world": T().look_at(origin=[0, -0.5, 3], target=[0, 0, 0], up=[0, 1, 0])}
    poisoned = render.render_layers(scene([float("nan"), 1.0, 1.0]), camera, 32, 32, 8, 2, seed=3)
    dark = render.render_layers(scene([0.0, 0.0, 0.0]), camera, 32, 32, 8, 2, seed=3)
    for name, value in poisoned.items():
        assert np.isfinite(value).all(), name
    # a path that reaches the NaN emitter is dropped whole, so the image can only be darker than
    # with a black emitter, and it is equal wherever the bad sphere plays no part
    assert (poisoned["default"] <= dark["default"] + 1e-6).all()
    assert np.mean(np.isclose(poisoned["default"], dark["default"], atol=1e-6)) > 0.5


@pytest.mark.parametrize("family", sorted(scenes.FAMILIES))
def test_every_family_renders_finite_layers(mi, family, tmp_path):
    path = str(tmp_path / f"{family}.exr")
    summary = render.render_to_file(path, family, spp=4, passes=2, seed=0, width=12, height=8, variant=3)
    buffer = exr.read_buffers(path)
    assert buffer.shape == (8, 12) and not buffer.nonfinite
    assert buffer.attributes["kpcn.scene"] == f"{family}/3" and buffer.attributes["kpcn.spp"] == 4
    assert summary["samples_per_second"] > 0
    assert buffer.layers["default"].mean() > 0


XML_SCENES = sorted(os.path.join(ROOT, "renderer", "xml_scenes", f)
                    for f in os.listdir(os.path.join(ROOT, "renderer", "xml_scenes")) if f.endswith(".xml"))


@pytest.mark.parametrize("path", XML_SCENES, ids=os.path.basename)
def test_every_hand_written_scene_renders_finite_layers(mi, path, tmp_path):
    out = str(tmp_path / "scene.exr")
    render.render_to_file(out, path, spp=16, passes=2, seed=0, width=16, height=16)   # a dark room needs 16
    buffer = exr.read_buffers(out)
    assert not buffer.nonfinite and buffer.layers["default"].mean() > 0
    assert buffer.layers["specular"].max() > 0 and buffer.layers["diffuse"].max() > 0


def test_family_variants_differ_and_repeat(mi):
    draw = lambda v: repr(scenes.FAMILIES["cornell"](np.random.default_rng(render.stream_seed("scene", "cornell", v)),
                                                     scenes.Assets(None))[0])
    assert draw(1) == draw(1) and draw(1) != draw(2)


XML = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="3"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="20"/><integer name="height" value="10"/></film>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="1.0"/></emitter>
  <shape type="sphere"><bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf></shape>
</scene>
"""


def test_xml_scene_keeps_its_film_size_and_uses_our_integrator(mi, tmp_path):
    xml = tmp_path / "scene.xml"
    xml.write_text(XML)
    out = str(tmp_path / "xml.exr")
    render.render_to_file(out, str(xml), spp=8, passes=2, seed=0, width=None, height=None)
    buffer = exr.read_buffers(out)
    assert buffer.shape == (10, 20)
    centre = buffer.layers["albedo"][5, 10]
    np.testing.assert_allclose(centre, [0.5, 0.5, 0.5], rtol=1e-5)
    assert buffer.layers["depth"][5, 10, 0] == pytest.approx(3.0, abs=0.05)
    assert buffer.layers["depth"][0, 0, 0] == 0 and buffer.layers["normal"][0, 0].tolist() == [0, 0, 0]
    # the environment seen directly is specular, the lit sphere diffuse (unit sky, albedo 0.5)
    assert buffer.layers["specular"][0, 0].mean() == pytest.approx(1.0, rel=1e-4)
    assert 0.2 < buffer.layers["diffuse"][5, 10].mean() < 0.6
    render.render_to_file(out, str(xml), spp=4, passes=2, seed=0, width=8, height=6)
    assert exr.read_buffers(out).shape == (6, 8)


def test_xml_scene_keeps_its_max_depth_and_hide_emitters_and_says_what_it_replaced(mi, tmp_path):
    xml = tmp_path / "scene.xml"
    out = str(tmp_path / "xml.exr")
    # max_depth 1: a camera ray sees emitters and nothing else (as Mitsuba's path integrator)
    xml.write_text(XML.replace('value="3"', 'value="1"'))
    summary = render.render_to_file(out, str(xml), spp=4, passes=2, seed=0, width=None, height=None)
    layers = exr.read_buffers(out).layers
    assert layers["default"][0, 0].mean() == pytest.approx(1.0, rel=1e-4) and layers["default"][5, 10].max() == 0
    assert summary["replaced"] == [f"{xml}: its gaussian pixel filter replaced by a box (format §1: the denoiser "
                                   "needs the noise of neighbouring pixels uncorrelated)"]
    # --maxDepth overrides, and says so
    summary = render.render_to_file(out, str(xml), spp=4, passes=2, seed=0, width=None, height=None, max_depth=3)
    assert exr.read_buffers(out).layers["default"][5, 10].mean() > 0.2
    assert any("max_depth 1 replaced by --maxDepth=3" in line for line in summary["replaced"])
    # hide_emitters: the sky is not seen, but it still lights the sphere; a box filter is kept silently
    xml.write_text(XML.replace('<integer name="max_depth" value="3"/>',
                               '<boolean name="hide_emitters" value="true"/>')
                      .replace('<film type="hdrfilm">', '<film type="hdrfilm"><rfilter type="box"/>'))
    summary = render.render_to_file(out, str(xml), spp=4, passes=2, seed=0, width=None, height=None)
    layers = exr.read_buffers(out).layers
    assert layers["default"][0, 0].max() == 0 and 0.2 < layers["diffuse"][5, 10].mean() < 0.6
    assert summary["replaced"] == []
    # nested in an aov integrator, and through a $default
    xml.write_text(XML.replace('<integrator type="path"><integer name="max_depth" value="3"/></integrator>',
                               '<default name="depth" value="1"/><integrator type="aov"><string name="aovs" '
                               'value="dd.y:depth"/><integrator type="path"><integer name="max_depth" '
                               'value="$depth"/></integrator></integrator>'))
    assert render.xml_settings(str(xml)) == {"max_depth": 1, "hide_emitters": False, "filter": "gaussian"}


def run_cli(*args):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)


@pytest.mark.parametrize("args, rc, message", [
    (["--scene=/no/such/scene.xml"], 1, "/no/such/scene.xml: no such scene file"),
    (["--scene=nosuchfamily"], 1, "unknown scene 'nosuchfamily'"),
    (["--spp=-3"], 1, "--spp must be at least 1"),
    (["--spp=6", "--passes=4"], 1, "--passes must be at least 2 and divide --spp"),
    (["--spp=many"], 2, "spp"),
    (["--nosuchflag=1"], 2, "nosuchflag"),
])
def test_cli_bad_arguments_give_one_clear_line(tmp_path, args, rc, message):
    result = run_cli("-m", "renderer", "render", f"--output={tmp_path}/x.exr", "--width=4", "--height=4", *args)
    assert result.returncode == rc, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert not os.path.exists(tmp_path / "x.exr")


def test_cli_renders_a_buffer_file(tmp_path):
    out = tmp_path / "sub" / "cli.exr"
    result = run_cli("-m", "renderer", "render", "--scene=studio", "--spp=4", "--passes=2", "--seed=9", "--width=10",
                     "--height=6", f"--output={out}")
    assert result.returncode == 0, result.stderr
    buffer = exr.read_buffers(str(out))
    assert buffer.shape == (6, 10)
    assert buffer.attributes["kpcn.seed"] == 9 and buffer.attributes["kpcn.passes"] == 2
    assert buffer.attributes["kpcn.renderer"].startswith("kpcn-split-path")


# --- the dataset command -------------------------------------------------------------------------

from renderer import dataset  # noqa: E402
from initialize import UsageError  # noqa: E402
from kpcnlib import exr  # noqa: E402
from kpcnlib.exposure import EXPOSURE_LIMIT, EXPOSURE_TARGET, expose, exposure_for  # noqa: E402


def small_dataset(output_dir, **overrides):
    args = dict(output_dir=str(output_dir), families=["cornell", "studio"], variants=2, first_variant=0,
                spp_list=[2, 4], passes=2, reference_spp=8, width=8, height=6, progress=False)
    args.update(overrides)
    return dataset.make_dataset(**args)


def test_dataset_layout_and_resume(mi, tmp_path):
    first = small_dataset(tmp_path, num_shards=2, shard=0)
    second = small_dataset(tmp_path, num_shards=2, shard=1)
    assert first["rendered"] + second["rendered"] == 2 * 2 * 3 and first["skipped"] == 0
    inputs = sorted(os.listdir(tmp_path / "input"))
    assert inputs == sorted(f"{f}_{v:04d}_{s}spp.exr" for f in ("cornell", "studio") for v in (0, 1) for s in (2, 4))
    assert sorted(os.listdir(tmp_path / "gt")) == sorted(f"{f}_{v:04d}.exr" for f in ("cornell", "studio") for v in (0, 1))
    reference = exr.read_buffers(str(tmp_path / "gt" / "cornell_0001.exr"))
    noisy = exr.read_buffers(str(tmp_path / "input" / "cornell_0001_2spp.exr"))
    assert reference.attributes["kpcn.spp"] == 8 and noisy.attributes["kpcn.spp"] == 2
    assert reference.attributes["kpcn.seed"] != noisy.attributes["kpcn.seed"]
    assert noisy.attributes["kpcn.passes"] == 2

    # A killed run leaves at most a temporary file; rerunning renders exactly what is missing.
    os.remove(tmp_path / "input" / "studio_0000_4spp.exr")
    (tmp_path / "input" / ".studio_0000_4spp.exr.abc.tmp.exr").write_bytes(b"partial")
    mtime = os.path.getmtime(tmp_path / "gt" / "cornell_0000.exr")
    again = small_dataset(tmp_path)
    assert again == {"rendered": 1, "skipped": 11, "seconds": again["seconds"]}
    assert os.path.getmtime(tmp_path / "gt" / "cornell_0000.exr") == mtime
    assert exr.read_buffers(str(tmp_path / "input" / "studio_0000_4spp.exr")).shape == (6, 8)


def test_an_xml_scene_renders_alike_wherever_it_lies_and_however_it_is_named(mi, tmp_path, monkeypatch):
    """A dataset's seeds come from the XML file's name (dataset.scene_stem), not from its path as
    given: the same scene in two folders, named by an absolute and by a relative path, renders the
    same files (with the path in the seed, a clone elsewhere rendered other noise)."""
    seeds = []
    for folder, relative in (("a", False), ("b/c", True)):
        (tmp_path / folder).mkdir(parents=True)
        (tmp_path / folder / "ball.xml").write_text(XML)
        monkeypatch.chdir(tmp_path / folder)
        family = "ball.xml" if relative else str(tmp_path / folder / "ball.xml")
        small_dataset(tmp_path / folder / "out", families=[family], variants=1, spp_list=[2])
        seeds.append({name: exr.read_buffers(str(tmp_path / folder / "out" / sub / name))
                      for sub, name in (("input", "ball_0000_2spp.exr"), ("gt", "ball_0000.exr"))})
    for name, buffer in seeds[0].items():
        other = seeds[1][name]
        assert buffer.attributes["kpcn.seed"] == other.attributes["kpcn.seed"], name
        for layer, values in buffer.layers.items():
            np.testing.assert_array_equal(values, other.layers[layer], err_msg=f"{name} {layer}")


def test_dataset_refuses_other_settings_and_bad_shards(mi, tmp_path):
    small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2])
    with pytest.raises(render.RenderError, match="other settings"):
        small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2], width=16)
    with pytest.raises(render.RenderError, match="--shard"):
        small_dataset(tmp_path, shard=2, num_shards=2)
    with pytest.raises(render.RenderError, match="unknown scene 'nope'"):
        small_dataset(tmp_path, families=["nope"])


def test_assets_come_from_the_repository_and_are_recorded(mi, tmp_path):
    assert os.path.commonpath([scenes.DEFAULT_ASSETS_DIR, ROOT]) == ROOT     # nothing from outside
    default = scenes.Assets(None)
    assert default.meshes and default.envmaps and default.textures
    assert default.identity.startswith("assets-")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert scenes.Assets(str(empty)).identity == scenes.PROCEDURAL
    copy = tmp_path / "copy"
    shutil.copytree(scenes.DEFAULT_ASSETS_DIR, copy)
    assert scenes.Assets(str(copy)).identity == default.identity           # contents, not the path
    with open(copy / "textures" / "image_001.png", "ab") as f:
        f.write(b"\0")
    assert scenes.Assets(str(copy)).identity != default.identity
    for assets_dir, expected in ((None, default.identity), (str(empty), scenes.PROCEDURAL)):
        out = str(tmp_path / "a.exr")
        render.render_to_file(out, "studio", 2, passes=2, seed=0, width=4, height=4, assets_dir=assets_dir)
        assert exr.read_buffers(out).attributes["kpcn.assets"] == expected


@pytest.mark.parametrize("changes, message", [({"passes": 1}, "--passes must be 0"), ({"width": 0}, "--width and --height"),
                                              ({"height": -2}, "--width and --height")])
def test_a_dataset_refuses_a_bad_setting_before_writing_its_settings(mi, tmp_path, changes, message):
    with pytest.raises(render.RenderError, match=message):
        small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2], **changes)
    assert not os.path.exists(tmp_path / dataset.SETTINGS_FILE)   # a corrected rerun is not "other settings"
    small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2])


def test_render_refuses_a_zero_size_instead_of_rendering_the_default(mi, tmp_path):
    with pytest.raises(render.RenderError, match=r"--width and --height must be at least 1 \(got 0x4\)"):
        render.render_to_file(str(tmp_path / "a.exr"), "cornell", 2, passes=2, seed=0, width=0, height=4)
    assert not os.path.exists(tmp_path / "a.exr")


def test_dataset_refuses_renders_of_other_assets(mi, tmp_path):
    small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(render.RenderError, match="other settings.*'assets'"):
        small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2], assets_dir=str(empty))


def test_dataset_jobs_are_dealt_to_shards_without_overlap():
    jobs = dataset.jobs(["a", "b"], 3, 5, [4, 16])
    assert len(jobs) == len(set(jobs)) == 2 * 3 * 3
    shards = [dataset.shard_jobs(jobs, s, 4) for s in range(4)]
    assert len(sum(shards, [])) == len(jobs) and set(sum(shards, [])) == set(jobs) and all(shards)
    for shard in shards:   # each variant whole on one shard, its reference first
        for family, variant, _ in shard:
            own = [j for j in shard if j[:2] == (family, variant)]
            assert len(own) == 3 and own[0][2] is None
            assert not any(j[:2] == (family, variant) for other in shards if other is not shard for j in other)


def test_reference_spp_per_family(mi, tmp_path):
    assert dataset.parse_reference_spp(["512", "caustics=4096"]) == {"*": 512, "caustics": 4096}
    with pytest.raises(UsageError, match="a count for every family first"):
        dataset.parse_reference_spp(["caustics=4096"])
    with pytest.raises(UsageError, match="N or family=N"):
        dataset.parse_reference_spp(["many"])
    small_dataset(tmp_path, families=["cornell", "studio"], variants=1, spp_list=[2],
                  reference_spp={"*": 8, "studio": 16})
    for family, spp in (("cornell", 8), ("studio", 16)):
        assert exr.read_buffers(str(tmp_path / "gt" / f"{family}_0000.exr")).attributes["kpcn.spp"] == spp
    assert json.load(open(tmp_path / "dataset.json"))["referenceSpp"] == {"*": 8, "studio": 16}
    with pytest.raises(render.RenderError, match="other settings.*'referenceSpp'"):
        small_dataset(tmp_path, families=["cornell"], variants=1, spp_list=[2], reference_spp=8)


def test_exposure_is_a_power_of_two_from_the_reference_and_exact():
    rng = np.random.default_rng(0)
    default = rng.random((20, 30, 3)) * 50
    factor = exposure_for(default)
    assert np.log2(factor) == int(np.log2(factor))
    level = np.percentile((default * factor) @ [0.2126, 0.7152, 0.0722], 90)
    assert EXPOSURE_TARGET / np.sqrt(2) <= level <= EXPOSURE_TARGET * np.sqrt(2)
    assert exposure_for(np.zeros((4, 4, 3))) == 1.0
    assert exposure_for(np.full((4, 4, 3), 1e-30)) == 2.0 ** EXPOSURE_LIMIT
    layers = {"default": default, "diffuse": default * 0.3, "specular": default * 0.7, "albedo": default / 50,
              "diffuseVariance": default[..., :1], "specularVariance": default[..., :1] * 2}
    exposed = expose(layers, factor)
    np.testing.assert_array_equal(exposed["specularVariance"], layers["specularVariance"] * factor ** 2)
    np.testing.assert_array_equal(exposed["albedo"], layers["albedo"])
    for name, array in expose(exposed, 1 / factor).items():
        np.testing.assert_array_equal(array, layers[name])   # exact: a power of two


def test_dataset_exposes_each_variant_by_its_reference(mi, tmp_path):
    auto, plain = tmp_path / "auto", tmp_path / "plain"
    for folder, exposure in ((auto, "auto"), (plain, "none")):   # glossy: a dim family, exposed up
        small_dataset(folder, families=["glossy"], variants=1, spp_list=[2, 4], width=16, height=12, exposure=exposure)
    as_rendered = exr.read_buffers(str(plain / "gt" / "glossy_0000.exr"))
    reference = exr.read_buffers(str(auto / "gt" / "glossy_0000.exr"))
    factor = reference.attributes["kpcn.exposure"]
    assert factor == exposure_for(as_rendered.layers["default"]) > 1
    for name in ("default", "diffuseVariance", "albedo"):   # the same render (seeds), exposed exactly
        expected = expose(as_rendered.layers, factor)[name]
        np.testing.assert_array_equal(reference.layers[name], expected)
    for spp in (2, 4):
        noisy = exr.read_buffers(str(auto / "input" / f"glossy_0000_{spp}spp.exr"))
        assert noisy.attributes["kpcn.exposure"] == factor
    with pytest.raises(render.RenderError, match="other settings.*'exposure'"):
        small_dataset(auto, families=["glossy"], variants=1, spp_list=[2], width=16, height=12, exposure="none")
    # a dataset made before the rule counts as exposure 'none'
    settings = json.load(open(plain / "dataset.json"))
    del settings["exposure"]
    json.dump(settings, open(plain / "dataset.json", "w"))
    small_dataset(plain, families=["glossy"], variants=1, spp_list=[2], width=16, height=12, exposure="none")


def test_half_buffers_are_the_two_halves_of_the_passes_and_nfor_takes_them(mi, tmp_path):
    from baselines.nfor import halves_from_layers, nfor

    out = str(tmp_path / "halves.exr")
    render.render_to_file(out, "cornell", spp=16, passes=4, seed=3, width=20, height=16, half_buffers=True)
    buffer = exr.read_buffers(out, extra=exr.HALF_BUFFER_LAYERS)
    layers = buffer.layers
    assert set(exr.HALF_BUFFER_LAYERS) <= set(layers)
    for name in ("default", "albedo", "normal", "depth"):   # the whole is the mean of its halves
        np.testing.assert_allclose((layers[name + "A"] + layers[name + "B"]) / 2, layers[name], rtol=1e-5, atol=1e-6)
        # each half's variance of its mean is twice the whole's, on average (half the samples)
        ratio = (layers[f"{name}VarianceA"].mean() + layers[f"{name}VarianceB"].mean()) / 2 / max(
            layers[f"{name}Variance"].mean(), 1e-12)
        assert name == "normal" or 0.5 < ratio / 2 < 2.0, (name, ratio)
    assert not set(exr.HALF_BUFFER_LAYERS) & set(exr.read_buffers(out).layers)   # only when asked for
    image = nfor(*halves_from_layers(layers))
    assert image.shape == (16, 20, 3) and np.isfinite(image).all()
    # at 2 spp a half is one pass: its variance from the two halves' difference
    render.render_to_file(out, "cornell", spp=2, passes=2, seed=3, width=8, height=8, half_buffers=True)
    two = exr.read_buffers(out, extra=exr.HALF_BUFFER_LAYERS).layers
    np.testing.assert_allclose(two["defaultVarianceA"][..., 0],
                               np.mean((two["defaultA"] - two["defaultB"]) ** 2, axis=-1) / 2, rtol=1e-5)
    with pytest.raises(render.RenderError, match="an even --passes"):
        render.render_to_file(out, "cornell", spp=6, passes=3, seed=3, width=8, height=8, half_buffers=True)


def test_a_dataset_writes_half_buffers_into_its_noisy_renders_exposed_alike(mi, tmp_path):
    small_dataset(tmp_path, families=["glossy"], variants=1, spp_list=[2, 4], passes=4, width=12, height=10,
                  exposure="auto", half_buffers=True)
    four = exr.read_buffers(str(tmp_path / "input" / "glossy_0000_4spp.exr"), extra=exr.HALF_BUFFER_LAYERS)
    assert four.attributes["kpcn.exposure"] != 1.0   # glossy is dim: exposed, the halves with it
    np.testing.assert_allclose((four.layers["defaultA"] + four.layers["defaultB"]) / 2, four.layers["default"],
                               rtol=1e-5, atol=1e-7)
    two = exr.read_buffers(str(tmp_path / "input" / "glossy_0000_2spp.exr"), extra=exr.HALF_BUFFER_LAYERS)
    reference = exr.read_buffers(str(tmp_path / "gt" / "glossy_0000.exr"), extra=exr.HALF_BUFFER_LAYERS)
    assert "defaultA" not in two.layers and "defaultA" not in reference.layers   # 2 spp < 4 passes; no halves


# --- every sample count from 1 (issue 27 item 2) ---------------------------------------------------

def test_pass_sizes_for_every_spp_with_the_default_passes():
    assert render.pass_sizes(1, render.AUTO) == [1]
    assert render.pass_sizes(2, render.AUTO) == [1, 1] and render.pass_sizes(3, render.AUTO) == [1, 1, 1]
    assert render.pass_sizes(6, render.AUTO) == [2, 2, 1, 1] and render.pass_sizes(16, render.AUTO) == [4] * 4
    assert all(sum(render.pass_sizes(spp, render.AUTO)) == spp for spp in range(1, 70))
    assert render.pass_sizes(16, 2) == [8, 8] and render.pass_sizes(7, 2, "moments") == [7]
    with pytest.raises(render.RenderError, match="--passes must be at least 2 and divide --spp.*leave --passes out"):
        render.pass_sizes(6, 4)   # an explicit --passes still divides spp
    assert [render.variance_estimate(spp, render.AUTO) for spp in (1, 2, 16)] == ["spatial", "passes", "passes"]
    assert render.variance_estimate(1, 4, "moments") == "spatial"
    assert render.variance_estimate(8, 4, "moments") == "moments"


def test_render_at_1_spp_without_flags_writes_spatial_variances(tmp_path):
    from kpcnlib import tiling, variance

    out = tmp_path / "one.exr"
    result = run_cli("-m", "renderer", "render", "--scene=cornell", "--spp=1", "--width=12", "--height=10",
                     f"--output={out}")
    assert result.returncode == 0, result.stderr
    buffer = exr.read_buffers(str(out))
    assert (buffer.attributes["kpcn.spp"], buffer.attributes["kpcn.passes"], buffer.attributes["kpcn.variance"]) == (
        1, 1, "spatial")
    layers = buffer.layers
    for name in ("default", "diffuse", "specular"):   # format §1: the colour's variance from the image itself
        np.testing.assert_array_equal(layers[name + "Variance"], variance.spatial_variance(layers[name]))
    assert layers["defaultVariance"].any()
    for name in ("albedo", "normal", "depth"):
        assert not layers[name + "Variance"].any()
    assert not tiling.passthrough_applies(True, buffer.attributes)
    assert not tiling.passthrough_applies(True, buffer.attributes["kpcn.spp"])   # its spp alone says so too
    # moments at 1 spp: the same estimate, no longer 0 everywhere
    scene, camera, _ = scenes.load("cornell", 0)
    moments = render.render_layers(scene, camera, 12, 10, 1, 4, 5, "moments")
    np.testing.assert_array_equal(moments["defaultVariance"], variance.spatial_variance(moments["default"]))
    header = render.header_attributes(1, 4, 5, "cornell/0", "moments", 1.0, "procedural")
    assert header["kpcn.variance"] == "spatial" and header["kpcn.passes"] == 1
    header = render.header_attributes(16, render.AUTO, 5, "cornell/0", "passes", 1.0, "procedural")
    assert header["kpcn.variance"] == "passes" and header["kpcn.passes"] == 4


def test_unequal_passes_give_the_variance_of_the_mean(mi):
    # 6 spp in the default passes: 2, 2, 1, 1 samples, each mean weighed by its samples
    scene, camera = mixed_scene(mi)
    renders = [render.render_layers(scene, camera, 16, 16, spp=6, passes=render.AUTO, seed=2000 + r)
               for r in range(12)]
    for layer in ("default", "diffuse", "depth"):
        values = np.stack([r[layer] for r in renders])
        empirical = values.var(axis=0, ddof=1).mean(axis=-1)
        estimated = np.mean([r[layer + "Variance"][..., 0] for r in renders], axis=0)
        ratio = empirical.mean() / estimated.mean()
        assert 0.7 < ratio < 1.4, f"{layer}: empirical / estimated variance = {ratio:.3f}"
    # the mean is that of the 6 samples: the passes' means weighed 2, 2, 1, 1
    integrator = mi.load_dict({"type": "kpcn_split_path", "max_depth": -1, "moments": False, "hide_emitters": False})
    sensor = render.make_sensor(mi, camera, 16, 16, 2)
    images = [np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=n,
                                 seed=render.stream_seed(2000, p)), dtype=np.float64)[..., :3]
              for p, n in enumerate([2, 2, 1, 1])]
    mean = (2 * images[0] + 2 * images[1] + images[2] + images[3]) / 6
    np.testing.assert_allclose(renders[0]["default"], mean, rtol=1e-5, atol=1e-7)
    # and its variance sum n_i (m_i - m)^2 / ((P - 1) spp), unbiased (E[...] = (P - 1) sigma^2) where the
    # unweighted spread / P is not (it gives 9/8 of it for 2, 2, 1, 1)
    spread = sum(n * (image - mean) ** 2 for n, image in zip([2, 2, 1, 1], images)) / (3 * 6)
    np.testing.assert_allclose(renders[0]["defaultVariance"][..., 0], spread.mean(axis=-1), rtol=1e-4, atol=1e-9)


def test_a_contact_sheet_shows_each_file_and_refuses_one_without_buffer_layers(tmp_path, capsys):
    from PIL import Image

    from helpers import random_layers
    from renderer import contact_sheet

    for name in ("a", "b"):
        exr.write_buffers(str(tmp_path / f"{name}.exr"), random_layers(12, 16, seed=len(name)))
    out = tmp_path / "sheet.png"
    argv = ["contact-sheet", f"--output={out}", str(tmp_path / "a.exr"), str(tmp_path / "b.exr")]
    assert contact_sheet.COMMAND.run(contact_sheet.main, argv) == 0
    # a column per layer (the 12 of format §1), a row per file: figsize (columns x 1.6 + 0.2,
    # rows x 1.6 x 12 / 16 + 0.6) inches at 100 dpi
    assert Image.open(out).size == (round(100 * (12 * 1.6 + 0.2)), round(100 * (2 * 1.6 * 12 / 16 + 0.6)))
    assert contact_sheet.COMMAND.run(contact_sheet.main, argv[:1] + ["--layers=albedo,default"] + argv[1:]) == 0
    assert Image.open(out).size == (round(100 * (2 * 1.6 + 0.2)), round(100 * (2 * 1.6 * 12 / 16 + 0.6)))
    # what each tile shows: normals as 0.5 n + 0.5, depth over its maximum, a variance as log10
    # spread over its range, colour as the LDR image
    n = np.array([[[-1.0, 0.0, 1.0]]])
    np.testing.assert_allclose(contact_sheet.layer_image("normal", n), [[[0.0, 0.5, 1.0]]])
    np.testing.assert_allclose(contact_sheet.layer_image("depth", np.array([[[2.0], [8.0]]])), [[[0.25] * 3, [1.0] * 3]])
    variance = contact_sheet.layer_image("diffuseVariance", np.array([[[1e-4], [1e-2], [1.0], [0.0]]]))
    np.testing.assert_allclose(variance[0, :, 0], [0.0, 0.5, 1.0, 0.0])   # 0: shown as the lowest
    colour = np.array([[[0.5, 2.0, -1.0]]])
    np.testing.assert_allclose(contact_sheet.layer_image("default", colour), [[[0.5 ** (1 / 2.2), 1.0, 0.0]]], rtol=1e-6)
    from test_convert import write_exr
    write_exr(tmp_path / "cycles.exr", {f"ViewLayer.Combined.{c}": np.ones((12, 16), np.float32) for c in "RGB"})
    assert contact_sheet.COMMAND.run(contact_sheet.main, argv[:2] + [str(tmp_path / "cycles.exr")]) == 1
    assert "cycles.exr: none of the buffer file's layers" in capsys.readouterr().err
