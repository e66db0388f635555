"""The random scene family (renderer/random_scenes.py): deterministic draws, coverage, XML that renders."""

import collections
import os
from xml.etree import ElementTree

import numpy as np
import pytest

from kpcnlib import exr
from renderer import dataset, random_scenes, render, scenes

DRAWS = 200
# what issue 27 asks the draws to hold (not the module's own lists, which a change could shorten)
BSDFS = ("diffuse", "plastic", "roughplastic", "conductor", "roughconductor", "dielectric", "roughdielectric",
         "thindielectric", "principled", "blendbsdf")
LIGHTS = ("envmap_seen", "envmap_hidden", "area_tiny", "area_large", "area_seen", "spot", "sunsky",
          "directional", "constant", "behind_glass")
OBJECTS = ("mesh", "sphere", "cube", "rectangle", "disk", "cylinder", "studs", "grille", "wires", "leaves")


@pytest.fixture(scope="module")
def mi():
    return render.mitsuba()


@pytest.fixture(scope="module")
def assets():
    return scenes.Assets(None)


@pytest.fixture(scope="module")
def drawn(assets):
    """The first DRAWS variants of seed 0, drawn only (no rendering)."""
    return [random_scenes.draw(v, 0, assets) for v in range(DRAWS)]


@pytest.fixture(scope="module")
def small_variant(drawn):
    """A variant with depth of field and few BSDF kinds (a short kernel compile), for the renders."""
    return next(s.variant for s in drawn if s.info["camera"]["dof"] and len(s.info["bsdfs"]) <= 3
                and s.info["shapes"] < 60)


def test_same_variant_and_seed_give_the_same_xml_and_others_differ(assets):
    xml = lambda v, seed=0: random_scenes.draw(v, seed, assets).xml("/assets", "textures")  # noqa: E731
    assert xml(5) == xml(5)
    assert xml(5) != xml(6)
    assert xml(5, seed=1) != xml(5) and xml(5, seed=1) == xml(5, seed=1)
    # the family's entry in FAMILIES draws from the rng it is given, like the other families
    rng = lambda: np.random.default_rng(7)  # noqa: E731
    assert (scenes.FAMILIES["random"](rng(), assets).xml("/a", "t")
            == scenes.FAMILIES["random"](rng(), assets).xml("/a", "t"))


def test_drawn_variants_cover_every_kind_of_object_material_light_and_camera(drawn):
    counts = collections.Counter()
    for scene in drawn:
        info = scene.info
        counts.update(("bsdf", k) for k in info["bsdfs"])
        counts.update(("light", k) for k in info["lights"])
        counts.update(("object", k) for k in info["objects"])
        counts.update(("texture", k) for k in info["textures"])
        counts[("setting", info["setting"])] += 1
        counts[("dof",)] += info["camera"]["dof"]
    missing = ([("bsdf", k) for k in BSDFS] + [("light", k) for k in LIGHTS]
               + [("object", k) for k in OBJECTS] + [("setting", k) for k in ("ground", "backdrop", "room", "void")]
               + [("texture", k) for k in ("asset", "checkerboard", "generated", "roughness", "blend")])
    missing = [key for key in missing if counts[key] < 3]
    assert not missing, missing
    object_counts = [s.info["object_count"] for s in drawn]
    assert min(object_counts) == 1 and max(object_counts) == random_scenes.MAX_OBJECTS
    assert len(set(object_counts)) >= 20                       # spread over the range, not two values
    assert 0.1 * DRAWS <= counts[("dof",)] <= 0.5 * DRAWS
    fovs = [s.info["camera"]["fov"] for s in drawn]
    assert min(fovs) < 25 and max(fovs) > 75
    # a scene has a sensor with a box filter and shapes; transmissive BSDFs are never in `twosided`
    for scene in drawn[:40]:
        root = ElementTree.fromstring(scene.xml("/a", "t"))
        assert root.find("sensor/film/rfilter").get("type") == "box" and root.findall("shape")
        for wrapper in root.iter("bsdf"):
            if wrapper.get("type") == "twosided":
                assert wrapper.find("bsdf").get("type") not in random_scenes.TRANSMISSIVE


def test_the_light_scale_multiplies_every_emitter_and_nothing_else(drawn):
    scene = next(s for s in drawn if {"envmap", "sunsky", "spot"} & set(s.info["lights"]))
    plain = ElementTree.fromstring(scene.xml("/a", "t"))
    scene.light_scale = 2.0
    try:
        scaled = ElementTree.fromstring(scene.xml("/a", "t"))
    finally:
        scene.light_scale = 1.0
    strengths = ("radiance", "intensity", "irradiance", "scale", "sun_scale", "sky_scale")
    emitters = set()
    for element in plain.iter("emitter"):
        emitters |= {id(child) for child in element}
    changed = 0
    for a, b in zip(plain.iter(), scaled.iter()):
        assert a.tag == b.tag and a.get("name") == b.get("name")
        if id(a) in emitters and a.get("name") in strengths:
            ratio = np.array(b.get("value").split(","), float) / np.array(a.get("value").split(","), float)
            np.testing.assert_allclose(ratio, 2.0, rtol=1e-5)
            changed += 1
        else:
            assert a.attrib == b.attrib
    assert changed >= 1


def test_preview_statistics_reject_black_and_few_bright_pixels():
    rng = np.random.default_rng(0)
    lit = rng.uniform(0.2, 1.0, (64, 64, 3))
    assert random_scenes.acceptable(random_scenes.preview_statistics(lit))
    assert not random_scenes.acceptable(random_scenes.preview_statistics(np.zeros((64, 64, 3))))
    spots = np.zeros((64, 64, 3))
    spots[:8] = 50.0                                           # an emitter in 12% of the frame, the rest black
    assert not random_scenes.acceptable(random_scenes.preview_statistics(spots))
    nan = lit.copy()
    nan[3, 3] = np.nan
    assert not random_scenes.acceptable(random_scenes.preview_statistics(nan))
    no_objects = dict(random_scenes.preview_statistics(lit), objects=0.01)   # the camera missed them
    assert not random_scenes.acceptable(no_objects)


def test_object_coverage_counts_objects_not_the_ground_or_emitters(mi):
    xml = """<scene version="3.0.0">
      <sensor type="perspective"><float name="fov" value="60"/>
        <transform name="to_world"><lookat origin="0, 1, 5" target="0, 0, 0" up="0, 1, 0"/></transform></sensor>
      <shape type="rectangle" id="setting0"><transform name="to_world"><rotate x="1" angle="-90"/><scale value="10"/>
        </transform></shape>
      <shape type="sphere"><float name="radius" value="0.5"/></shape>
      <shape type="sphere"><point name="center" x="1.5" y="0" z="0"/><float name="radius" value="0.5"/>
        <emitter type="area"/></shape>
    </scene>"""
    scene = mi.load_string(xml)
    coverage = random_scenes.object_coverage(scene, scene.sensors()[0], n=64)
    # the sphere's disc: radius 0.5 at distance ~5.1, the frame's half width 5.1 tan(30 deg)
    expected = np.pi * (0.5 / (np.sqrt(26) * np.tan(np.radians(30)))) ** 2 / 4
    assert abs(coverage - expected) < 0.3 * expected


def test_a_variant_renders_through_the_render_path(mi, small_variant, tmp_path):
    scene, camera, label = scenes.load("random", small_variant)
    assert label == f"random/{small_variant}"
    layers = render.render_layers(scene, camera, 24, 24, 2, 2, seed=0)
    for name, value in layers.items():
        assert np.isfinite(value).all(), name
    assert layers["default"].mean() > 0 and layers["default"].max() > 0
    # depth of field reaches the sensor: rays from the lens, not the pinhole, give other depths
    assert camera["type"] == "thinlens" and camera["aperture_radius"] > 0 and camera["focus_distance"] > 0
    pinhole = {k: v for k, v in camera.items() if k not in ("type", "aperture_radius", "focus_distance")}
    first_hit = lambda c: render.render_layers(scene, c, 24, 24, 2, 2, seed=0)["depth"]  # noqa: E731
    assert np.array_equal(first_hit(pinhole), first_hit(pinhole))
    assert np.abs(first_hit(pinhole) - layers["depth"]).max() > 1e-4 * layers["depth"].max()


def test_dataset_writes_the_xml_beside_the_buffers_and_it_renders_the_same_image(mi, small_variant, tmp_path):
    out = str(tmp_path / "data")
    summary = dataset.make_dataset(out, ["random"], 1, small_variant, [2], 2, 4, 24, 24, progress=False,
                                   exposure="none")
    assert summary["rendered"] == 2
    xml = dataset.scene_path(out, "random", small_variant)
    assert os.path.isfile(xml)
    text = open(xml).read()
    assert f"variant {small_variant}, seed 0" in text and "$assets/" in text
    noisy = exr.read_buffers(dataset.job_path(out, "random", small_variant, 2))
    assert noisy.attributes["kpcn.scene"] == f"random/{small_variant}"
    again = str(tmp_path / "again.exr")
    render.render_to_file(again, xml, spp=2, passes=2, seed=noisy.attributes["kpcn.seed"], width=24, height=24)
    rendered = exr.read_buffers(again)
    for name in ("default", "diffuse", "albedo", "normal", "depth"):
        np.testing.assert_array_equal(rendered.layers[name], noisy.layers[name], err_msg=name)
    assert noisy.layers["default"].max() > 0
    # the same (variant, seed) elsewhere gives the same file, textures included; a resumed run keeps it
    other = random_scenes.scene_file(small_variant, 0, scenes.Assets(None),
                                     os.path.join(str(tmp_path), "other", "scenes", os.path.basename(xml)))
    assert open(other).read() == text
    assert sorted(os.listdir(os.path.join(os.path.dirname(other), "textures"))) == \
        sorted(os.listdir(os.path.join(os.path.dirname(xml), "textures")))
    mtime = os.path.getmtime(xml)
    assert dataset.make_dataset(out, ["random"], 1, small_variant, [2], 2, 4, 24, 24, progress=False,
                                exposure="none")["rendered"] == 0
    assert os.path.getmtime(xml) == mtime


def test_a_dataset_folder_moved_to_another_depth_still_loads_its_kept_xml(mi, small_variant, tmp_path):
    # the XML names the assets relative to its folder; a dataset moved deeper (or copied) keeps its
    # files, and scene_file re-points their $assets default instead of leaving Mitsuba an I/O error
    # the assets beside the data (a link to the repository's), as assets/ and data/ in a checkout:
    # paths that share only the root are written absolute
    assets_dir = str(tmp_path / "assets")
    os.symlink(scenes.Assets(None).directory, assets_dir)
    written = random_scenes.scene_file(small_variant, 0, scenes.Assets(assets_dir),
                                       str(tmp_path / "data" / "scenes" / "random.xml"))
    text = open(written).read()
    assert "$assets/" in text
    os.makedirs(tmp_path / "deeper" / "still")
    os.rename(tmp_path / "data", tmp_path / "deeper" / "still" / "data")
    moved = str(tmp_path / "deeper" / "still" / "data" / "scenes" / "random.xml")
    scene, _, label = scenes.load("random", small_variant, assets_dir=assets_dir, scene_path=moved)
    assert label == f"random/{small_variant}" and scene.shapes()
    repointed = open(moved).read()
    assert repointed != text
    assert ElementTree.fromstring(repointed.split("?>", 1)[1]).find("default[@name='assets']").get("value") == \
        os.path.relpath(assets_dir, os.path.dirname(moved))
    # nothing but that default changed: the same scene as written in place
    assert repointed.replace("../../../", "../", 1) == text


def test_another_scene_seed_is_another_dataset(mi, tmp_path):
    out = str(tmp_path / "data")
    os.makedirs(out)
    dataset.check_settings(out, {"width": 8, "height": 8, "referenceSpp": 4, "passes": 2, "renderer": "r",
                                 "assets": "a", "exposure": "none", "sceneSeed": 0, "families": ["random"], "spp": [2]})
    with pytest.raises(render.RenderError, match="sceneSeed"):
        dataset.check_settings(out, {"width": 8, "height": 8, "referenceSpp": 4, "passes": 2, "renderer": "r",
                                     "assets": "a", "exposure": "none", "sceneSeed": 1, "families": ["random"],
                                     "spp": [2]})


def gap_rooms(assets, count, share=1.0, first=0):
    """The first `count` variants from `first` that `share` makes rooms lit through a gap."""
    found = []
    for variant in range(first, first + 400):
        scene = random_scenes.draw(variant, 0, assets, gap_rooms=share)
        if "gap" in scene.info:
            found.append(scene)
        if len(found) == count:
            return found
    pytest.fail(f"fewer than {count} rooms lit through a gap in 400 variants")


def test_rooms_lit_through_a_gap_change_only_the_rooms_they_pick(assets):
    """A share of 0 draws every variant as without the option; a share of 0.5 changes only the
    variants it makes gap rooms (its own stream), and those are rooms with one opening lit by the
    sky alone: no lamp, spot, point light or emitter behind glass inside."""
    picked = 0
    for variant in range(80):
        plain = random_scenes.draw(variant, 0, assets)
        assert random_scenes.draw(variant, 0, assets, gap_rooms=0.0).xml("/a", "t") == plain.xml("/a", "t")
        half = random_scenes.draw(variant, 0, assets, gap_rooms=0.5)
        if "gap" not in half.info:
            assert half.xml("/a", "t") == plain.xml("/a", "t"), variant
            continue
        picked += 1
        assert plain.info["setting"] == half.info["setting"] == "room"
        assert "through_gap" in half.info["lights"]
        assert not {"area", "spot", "point", "behind_glass"} & set(half.info["lights"]), half.info["lights"]
        root = ElementTree.fromstring(half.xml("/a", "t"))
        assert not [e for e in root.iter("emitter") if e.get("type") in ("area", "spot", "point")]
    assert picked >= 2
    kinds = {scene.info["gap"]["kind"] for scene in gap_rooms(assets, 12)}
    assert kinds == set(random_scenes.GAP_KINDS), kinds


def test_rooms_lit_through_a_gap_draw_without_environment_maps(tmp_path):
    """Assets without environment maps (an empty --assetsDir): a gap room's sky is then another."""
    bare = scenes.Assets(str(tmp_path))
    assert not bare.envmaps
    for scene in gap_rooms(bare, 8):
        assert "envmap" not in scene.info["lights"] and "through_gap" in scene.info["lights"]


def test_the_wall_around_an_opening_covers_the_wall_less_the_opening():
    low, high = np.array([-2.0, 0.0, -1.0]), np.array([3.0, 2.5, 4.0])
    opening_low, opening_high = np.array([-2.0, 0.0, 0.5]), np.array([-2.0, 2.0, 0.62])   # a door in x = -2
    pieces = random_scenes._around_opening(low, high, opening_low, opening_high, axis=0)
    area = sum((b[1] - a[1]) * (b[2] - a[2]) for a, b in pieces)
    assert area == pytest.approx(2.5 * 5.0 - 2.0 * 0.12)
    rng = np.random.default_rng(0)
    for point in rng.uniform([0, -1.0], [2.5, 4.0], (2000, 2)):   # (y, z) on the wall
        inside = [bool(np.all([a[1], a[2]] <= point) and np.all(point <= [b[1], b[2]])) for a, b in pieces]
        in_opening = 0.0 <= point[0] <= 2.0 and 0.5 <= point[1] <= 0.62
        assert sum(inside) == (0 if in_opening else 1), point   # each wall point in exactly one piece


def test_a_room_lit_through_a_gap_is_closed_but_for_its_opening(mi, assets, tmp_path):
    """Rays from the camera leave the room only through the opening, and rays aimed at the
    opening's middle meet no wall."""
    escaped_in_all = 0
    for scene in gap_rooms(assets, 3, first=100):
        path = random_scenes.write(scene, str(tmp_path / f"room_{scene.variant}.xml"), assets.directory)
        loaded = mi.load_file(path)
        origin = np.array(loaded.sensors()[0].world_transform().translation()).ravel()
        gap = scene.info["gap"]
        low, high = np.array(gap["low"]), np.array(gap["high"])
        axis = int(np.argmin(high - low))      # the opening is flat along its wall's axis
        directions = np.random.default_rng(1).normal(size=(20000, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        aimed = (low + high) / 2 - origin
        directions = np.vstack([directions, aimed / np.linalg.norm(aimed)])

        def cast(d):
            rays = mi.Ray3f(mi.Point3f(*[np.full(len(d), c, np.float32) for c in origin]),
                            mi.Vector3f(*[d[:, i].astype(np.float32) for i in range(3)]))
            hit = loaded.ray_intersect(rays)
            walls = mi.Bool(False)
            for shape in loaded.shapes():
                if shape.id().startswith("setting"):
                    walls |= hit.shape == mi.ShapePtr(shape)
            return np.array(hit.is_valid(), dtype=bool), np.array(walls, dtype=bool)

        valid, wall = cast(directions)
        escaped = directions[~valid]
        escaped_in_all += len(escaped)
        t = (low[axis] - origin[axis]) / escaped[:, axis]
        crossing = origin + t[:, None] * escaped
        others = [i for i in range(3) if i != axis]
        assert np.all(t > 0)
        assert np.all((crossing[:, others] >= low[others] - 1e-3) & (crossing[:, others] <= high[others] + 1e-3))
        assert not wall[-1], "a wall where the opening should be"
    assert escaped_in_all > 0


def test_a_dataset_records_its_share_of_gap_rooms(tmp_path):
    out = str(tmp_path / "data")
    os.makedirs(out)
    settings = {"width": 8, "height": 8, "referenceSpp": 4, "passes": 2, "renderer": "r", "assets": "a",
                "exposure": "none", "sceneSeed": 0, "families": ["random"], "spp": [2]}
    dataset.check_settings(out, settings)                       # made before the option: no gapRooms
    dataset.check_settings(out, settings | {"gapRooms": 0.0})   # what it was made with
    with pytest.raises(render.RenderError, match="gapRooms"):
        dataset.check_settings(out, settings | {"gapRooms": 0.25})
