"""Scenes for the renderer: Mitsuba 3 XML files, and built-in procedural families.

Each family is a function `family(rng, assets) -> (scene dict, camera dict)` that draws one
randomized variant from a seeded NumPy generator, the way the paper varied its training scenes
(materials and roughness, textures, lights and their size and power, environment maps and their
rotation, camera). Together the families cover:

| family     | what it exercises                                                              |
|------------|--------------------------------------------------------------------------------|
| `cornell`  | closed room, large area light, diffuse walls, mixed objects (interreflection)  |
| `studio`   | objects on a ground plane under a rotated environment map (+ optional key light)|
| `caustics` | glass and mirror objects lit by a small bright light: caustics and fireflies   |
| `textured` | textured walls, floor and objects, several large area lights                   |
| `clutter`  | dozens of small objects at many depths under sun and sky (depth complexity)    |
| `gallery`  | rough conductors and plastics over a range of roughness, mirror panels          |
| `finedetail` | high-frequency albedo maps and a grid of small repeated beads                 |
| `skyview`  | a directly seen environment (a third or more of the frame) and glowing spheres  |
| `glossy`   | glossy and diffuse objects side by side under a small bright light              |
| `glassware`| smooth and rough glass under a sky with a sun: caustics and fireflies           |
| `random`   | no fixed layout: objects, materials, lights and camera all drawn (random_scenes.py)|

`random` is drawn as Mitsuba XML, not as a dict: `load` writes a variant's XML file (with the
bitmaps it draws beside it) and renders the scene from that file, so the file renders the same
scene again (`python -m renderer render --scene=FILE.xml`).

The families use the repository's assets/ folder (meshes, environment maps, textures; see its
README) by default, or the folder given as `assets_dir`; a folder without them gives procedural
stand-ins (spheres, cubes, generated skies and textures). `Assets.identity` names what was used,
so buffer files and datasets record it.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile

import numpy as np

from renderer.backend import RenderError, mitsuba, stream_seed
from renderer import random_scenes

DEFAULT_ASSETS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets")
PROCEDURAL = "procedural"
CONDUCTORS = ("Au", "Ag", "Al", "Cu", "Cr")


class Assets:
    """Meshes, environment maps and textures found in an assets folder (possibly none)."""

    def __init__(self, directory: str | None):
        directory = directory if directory is not None else DEFAULT_ASSETS_DIR
        if not os.path.isdir(directory):
            directory = None
        self.directory = directory

        def files(sub, extensions, exclude=()):
            if directory is None or not os.path.isdir(os.path.join(directory, sub)):
                return []
            return sorted(os.path.join(directory, sub, f) for f in os.listdir(os.path.join(directory, sub))
                          if f.lower().endswith(extensions) and f not in exclude)

        self.meshes = files("meshes", (".ply", ".obj"))
        self.envmaps = files("textures", (".exr", ".hdr"))
        self.textures = files("textures", (".png", ".jpg", ".jpeg"))

    @property
    def identity(self) -> str:
        """`assets-<12 hex>`: SHA-256 over the names and bytes of the files the families use, so two
        folders with the same files have one identity; `procedural` when there are none."""
        used = self.meshes + self.envmaps + self.textures
        if not used:
            return PROCEDURAL
        return "assets-" + _digest(tuple((os.path.relpath(f, self.directory), os.path.getsize(f),
                                          os.path.getmtime(f)) for f in used), tuple(used))[:12]


@functools.lru_cache(maxsize=8)
def _digest(key: tuple, files: tuple[str, ...]) -> str:
    """SHA-256 of the files' relative names and contents (cached per name, size and time)."""
    sha = hashlib.sha256()
    for (name, _, _), path in zip(key, files):
        sha.update(name.encode() + b"\0")
        with open(path, "rb") as f:
            sha.update(hashlib.sha256(f.read()).digest())
    return sha.hexdigest()


# ================================================================================================
# Random building blocks
# ================================================================================================

def _colour(rng, low=0.05, high=0.9):
    return [float(c) for c in rng.uniform(low, high, 3)]


def _procedural_texture(rng, size=128) -> np.ndarray:
    """An RGB texture: checkerboard, stripes or smooth noise, in two or three random colours."""
    y, x = np.mgrid[0:size, 0:size] / size
    kind = rng.integers(3)
    if kind == 0:
        n = rng.integers(2, 12)
        mask = ((np.floor(x * n) + np.floor(y * n)) % 2)[..., None]
    elif kind == 1:
        angle, n = rng.uniform(0, np.pi), rng.integers(3, 20)
        mask = (np.sin((x * np.cos(angle) + y * np.sin(angle)) * n * np.pi) > 0)[..., None]
    else:
        coarse = rng.uniform(0, 1, (8, 8))
        mask = np.kron(coarse, np.ones((size // 8, size // 8)))[..., None]
    a, b = np.array(_colour(rng)), np.array(_colour(rng))
    return (a * mask + b * (1 - mask)).astype(np.float32)


def _texture(rng, assets: Assets):
    mi = mitsuba()
    if assets.textures and rng.uniform() < 0.5:
        return {"type": "bitmap", "filename": str(rng.choice(assets.textures)),
                "to_uv": mi.ScalarTransform4f().scale([float(rng.uniform(1, 4))] * 3)}
    return {"type": "bitmap", "bitmap": mi.Bitmap(_procedural_texture(rng)), "filter_type": "bilinear"}


def _material(rng, assets: Assets, kinds=None):
    """A random BSDF: diffuse, textured, roughplastic, plastic, roughconductor, mirror or glass."""
    kinds = kinds or ("diffuse", "textured", "roughplastic", "plastic", "roughconductor",
                      "mirror", "glass")
    kind = str(rng.choice(kinds))
    if kind == "diffuse":
        bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": _colour(rng)}}
    elif kind == "textured":
        bsdf = {"type": "diffuse", "reflectance": _texture(rng, assets)}
    elif kind == "roughplastic":
        bsdf = {"type": "roughplastic", "distribution": "ggx", "alpha": float(rng.uniform(0.05, 0.5)),
                "diffuse_reflectance": {"type": "rgb", "value": _colour(rng)}}
    elif kind == "plastic":
        bsdf = {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": _colour(rng)}}
    elif kind == "roughconductor":
        bsdf = {"type": "roughconductor", "material": str(rng.choice(CONDUCTORS)),
                "distribution": "ggx", "alpha": float(rng.uniform(0.03, 0.5))}
    elif kind == "mirror":
        bsdf = {"type": "conductor", "material": "none"}
    elif kind == "glass":
        bsdf = {"type": "dielectric", "int_ior": float(rng.uniform(1.3, 1.8))}
    else:
        raise AssertionError(kind)   # kinds are the names above
    return {"type": "twosided", "bsdf": bsdf} if kind in ("diffuse", "textured") else bsdf


def _object(rng, assets: Assets, position, size, bsdf):
    """A sphere, cube or (when assets are there) a mesh of about `size` centred at `position`."""
    mi = mitsuba()
    T = mi.ScalarTransform4f
    kinds = ["sphere", "cube", "cylinder"] + (["mesh"] * 3 if assets.meshes else [])
    kind = str(rng.choice(kinds))
    rotation = float(rng.uniform(0, 360))
    if kind == "sphere":
        return {"type": "sphere", "center": list(position), "radius": size, "bsdf": bsdf}
    place = T().translate(list(position)).rotate([0, 1, 0], rotation)
    if kind == "cube":
        return {"type": "cube", "to_world": place.scale(size * 0.8), "bsdf": bsdf}
    if kind == "cylinder":
        return {"type": "cylinder", "to_world": place.rotate([1, 0, 0], -90).translate([0, 0, -size])
                .scale([size * 0.7, size * 0.7, 2 * size]), "bsdf": bsdf}
    mesh = str(rng.choice(assets.meshes))
    return {"type": "ply" if mesh.endswith(".ply") else "obj", "filename": mesh,
            "to_world": place.scale(size), "bsdf": bsdf}


def _procedural_sky(rng, width=256, sun_radius=0.05, sun_radiance=(500, 5000)) -> np.ndarray:
    """A lat-long HDR sky: horizon-to-zenith gradient, dark ground and a bright sun disc
    (sun_radius in radians, its radiance drawn from the sun_radiance range)."""
    height = width // 2
    theta = (np.arange(height) + 0.5) / height * np.pi            # 0 at the zenith
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    elevation = np.pi / 2 - theta[:, None] + 0 * phi[None, :]
    zenith, horizon = np.array(_colour(rng, 0.1, 0.6)), np.array(_colour(rng, 0.5, 1.0))
    t = np.clip(elevation / (np.pi / 2), 0, 1)[..., None]
    sky = horizon * (1 - t) + zenith * t
    sky = np.where(elevation[..., None] > 0, sky, 0.2 * np.array(_colour(rng, 0.2, 0.6)))
    sun_theta, sun_phi = rng.uniform(0.2, 1.2), rng.uniform(0, 2 * np.pi)
    direction = lambda th, ph: np.stack(np.broadcast_arrays(np.sin(th) * np.cos(ph),
                                                            np.sin(th) * np.sin(ph), np.cos(th)), -1)
    cos = np.sum(direction(theta[:, None], phi[None, :]) * direction(sun_theta, sun_phi), -1)
    sky = sky + (cos > np.cos(sun_radius))[..., None] * rng.uniform(*sun_radiance)
    return (sky * rng.uniform(0.5, 2.0)).astype(np.float32)


def _environment(rng, assets: Assets, scale=(0.5, 2.0)):
    mi = mitsuba()
    rotation = mi.ScalarTransform4f().rotate([0, 1, 0], float(rng.uniform(0, 360)))
    if assets.envmaps and rng.uniform() < 0.6:
        return {"type": "envmap", "filename": str(rng.choice(assets.envmaps)), "to_world": rotation,
                "scale": float(rng.uniform(*scale))}
    return {"type": "envmap", "bitmap": mi.Bitmap(_procedural_sky(rng)), "to_world": rotation}


def _area_light(centre, normal_target, size, power, colour=None):
    mi = mitsuba()
    T = mi.ScalarTransform4f
    radiance = np.array(colour or [1.0, 1.0, 1.0]) * power
    return {"type": "rectangle",
            "to_world": T().look_at(origin=list(centre), target=list(normal_target), up=[0, 0, 1]
                                    if abs(centre[0] - normal_target[0]) + abs(centre[2] - normal_target[2]) < 1e-6
                                    else [0, 1, 0]).scale([size[0], size[1], 1]),
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [float(v) for v in radiance]}},
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}}


def _camera(rng, origin, target, fov):
    mi = mitsuba()
    jitter = rng.normal(0, 0.05, 3) * np.linalg.norm(np.subtract(origin, target))
    return {"fov": float(fov), "to_world": mi.ScalarTransform4f().look_at(
        origin=[float(v) for v in np.add(origin, jitter)], target=[float(v) for v in target], up=[0, 1, 0])}


def _floor(bsdf, size=20.0, height=0.0):
    T = mitsuba().ScalarTransform4f
    return {"type": "rectangle", "to_world": T().translate([0, height, 0]).rotate([1, 0, 0], -90).scale(size),
            "bsdf": bsdf}


# ================================================================================================
# The families
# ================================================================================================

def cornell(rng, assets):
    T = mitsuba().ScalarTransform4f
    walls = {"floor": ([0, -1, 0], [-90, 0]), "ceiling": ([0, 1, 0], [90, 0]),
             "back": ([0, 0, -1], [0, 0]), "left": ([-1, 0, 0], [0, 90]), "right": ([1, 0, 0], [0, -90])}
    scene = {}
    for name, (position, (rx, ry)) in walls.items():
        bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": _colour(rng, 0.1, 0.85)}}
        scene[name] = {"type": "rectangle", "bsdf": bsdf,
                       "to_world": T().translate(position).rotate([0, 1, 0], ry).rotate([1, 0, 0], rx)}
    size = rng.uniform(0.15, 0.7, 2)
    scene["light"] = _area_light([float(rng.uniform(-0.3, 0.3)), 0.99, float(rng.uniform(-0.3, 0.3))],
                                 [0, 0, 0], size, rng.uniform(1.5, 6) / np.prod(size),
                                 _colour(rng, 0.7, 1.0))
    for i in range(rng.integers(1, 4)):
        s = float(rng.uniform(0.15, 0.4))
        position = [float(rng.uniform(-0.6, 0.6)), -1 + s, float(rng.uniform(-0.6, 0.5))]
        scene[f"object{i}"] = _object(rng, assets, position, s, _material(rng, assets))
    return scene, _camera(rng, [0, 0, 3.9], [0, 0, 0], rng.uniform(35, 45))


def studio(rng, assets):
    scene = {"environment": _environment(rng, assets),
             "floor": _floor(_material(rng, assets, ("diffuse", "textured", "roughplastic")))}
    for i in range(rng.integers(1, 5)):
        s = float(rng.uniform(0.3, 0.8))
        position = [float(rng.uniform(-2, 2)), s, float(rng.uniform(-2, 1))]
        scene[f"object{i}"] = _object(rng, assets, position, s, _material(rng, assets))
    if rng.uniform() < 0.5:
        size = rng.uniform(0.5, 2.0, 2)
        scene["key"] = _area_light([float(rng.uniform(-4, 4)), float(rng.uniform(3, 6)), 3], [0, 0, 0],
                                   size, rng.uniform(2, 20) / np.prod(size))
    distance = rng.uniform(5, 8)
    return scene, _camera(rng, [0, rng.uniform(1.0, 3.0), distance], [0, 0.5, 0], rng.uniform(35, 55))


def caustics(rng, assets):
    scene = {"floor": _floor(_material(rng, assets, ("diffuse", "textured"))),
             "back": {"type": "rectangle", "bsdf": _material(rng, assets, ("diffuse",)),
                      "to_world": mitsuba().ScalarTransform4f().translate([0, 0, -3]).scale(10)}}
    for i in range(rng.integers(2, 5)):
        s = float(rng.uniform(0.3, 0.7))
        position = [float(rng.uniform(-1.8, 1.8)), s, float(rng.uniform(-1.5, 1))]
        scene[f"object{i}"] = _object(rng, assets, position, s,
                                      _material(rng, assets, ("glass", "glass", "mirror", "roughconductor")))
    light_position = [float(rng.uniform(-3, 3)), float(rng.uniform(2.5, 5)), float(rng.uniform(-1, 3))]
    if rng.uniform() < 0.5:
        radius = float(rng.uniform(0.02, 0.1))
        scene["light"] = {"type": "sphere", "center": light_position, "radius": radius,
                          "emitter": {"type": "area", "radiance": {"type": "rgb", "value":
                                      [float(rng.uniform(20, 200) / radius ** 2 * 0.01)] * 3}}}
    else:
        scene["light"] = {"type": "spot", "cutoff_angle": float(rng.uniform(20, 45)),
                          "to_world": mitsuba().ScalarTransform4f().look_at(
                              origin=light_position, target=[0, 0, 0], up=[0, 1, 0]),
                          "intensity": {"type": "rgb", "value": [float(rng.uniform(5, 40))] * 3}}
    scene["fill"] = {"type": "constant", "radiance": {"type": "rgb", "value": [float(rng.uniform(0.01, 0.1))] * 3}}
    return scene, _camera(rng, [0, rng.uniform(1.5, 3.0), 6], [0, 0.4, 0], rng.uniform(35, 50))


def textured(rng, assets):
    T = mitsuba().ScalarTransform4f
    textured_bsdf = lambda: {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": _texture(rng, assets)}}
    scene = {"floor": _floor(textured_bsdf()),
             "back": {"type": "rectangle", "bsdf": textured_bsdf(), "to_world": T().translate([0, 0, -3]).scale(10)},
             "side": {"type": "rectangle", "bsdf": textured_bsdf(),
                      "to_world": T().translate([-4, 0, 0]).rotate([0, 1, 0], 90).scale(10)}}
    for i in range(rng.integers(2, 6)):
        s = float(rng.uniform(0.3, 0.7))
        position = [float(rng.uniform(-2, 2)), s, float(rng.uniform(-2, 1))]
        scene[f"object{i}"] = _object(rng, assets, position, s,
                                      _material(rng, assets, ("textured", "textured", "diffuse", "roughplastic")))
    for i in range(rng.integers(1, 3)):
        size = rng.uniform(1, 3, 2)
        scene[f"light{i}"] = _area_light([float(rng.uniform(-3, 3)), float(rng.uniform(3, 5)), float(rng.uniform(0, 4))],
                                         [0, 0, 0], size, rng.uniform(3, 10) / np.prod(size), _colour(rng, 0.6, 1.0))
    return scene, _camera(rng, [rng.uniform(-1, 1), rng.uniform(1.5, 3), 6], [0, 0.5, 0], rng.uniform(40, 55))


def clutter(rng, assets):
    mi = mitsuba()
    scene = {"floor": _floor(_material(rng, assets, ("diffuse", "textured")), size=40),
             "sky": {"type": "constant", "radiance": {"type": "rgb", "value": _colour(rng, 0.2, 0.8)}},
             "sun": {"type": "directional", "direction": [float(rng.uniform(-1, 1)), -1.0, float(rng.uniform(-1, 1))],
                     "irradiance": {"type": "rgb", "value": [float(rng.uniform(0.5, 3))] * 3}}}
    for i in range(rng.integers(20, 50)):
        s = float(rng.uniform(0.1, 0.5))
        position = [float(rng.uniform(-6, 6)), s, float(rng.uniform(-25, 3))]
        scene[f"object{i}"] = _object(rng, assets, position, s,
                                      _material(rng, assets, ("diffuse", "textured", "roughplastic", "roughconductor")))
    del mi
    return scene, _camera(rng, [0, rng.uniform(0.6, 2.0), 6], [0, 0.3, -5], rng.uniform(40, 60))


def gallery(rng, assets):
    T = mitsuba().ScalarTransform4f
    scene = {"floor": _floor({"type": "roughplastic", "alpha": float(rng.uniform(0.05, 0.3)),
                              "diffuse_reflectance": {"type": "rgb", "value": _colour(rng)}}),
             "back": {"type": "rectangle", "bsdf": {"type": "conductor", "material": "none"},
                      "to_world": T().translate([0, 2, -3]).scale([6, 2, 1])}}
    for i in range(rng.integers(3, 7)):
        s = float(rng.uniform(0.3, 0.6))
        position = [float(rng.uniform(-2.5, 2.5)), s, float(rng.uniform(-2, 1.5))]
        bsdf = ({"type": "roughconductor", "material": str(rng.choice(CONDUCTORS)),
                 "alpha": float(rng.uniform(0.02, 0.6))} if rng.uniform() < 0.5 else
                {"type": "roughplastic", "alpha": float(rng.uniform(0.02, 0.6)),
                 "diffuse_reflectance": {"type": "rgb", "value": _colour(rng)}})
        scene[f"object{i}"] = _object(rng, assets, position, s, bsdf)
    size = rng.uniform(1, 4, 2)
    scene["light"] = _area_light([0, float(rng.uniform(4, 6)), float(rng.uniform(0, 3))], [0, 0, 0],
                                 size, rng.uniform(3, 12) / np.prod(size))
    scene["environment"] = _environment(rng, assets, scale=(0.1, 0.5))
    return scene, _camera(rng, [rng.uniform(-2, 2), rng.uniform(1, 2.5), 6.5], [0, 0.5, 0], rng.uniform(40, 55))


def _fine_texture(rng, assets: Assets, repeat: float = 1.0):
    """A high-frequency albedo map: a fine procedural pattern (20-80 periods across, tiled `repeat`
    times) or a bitmap tiled 6-16 x `repeat` times, so detail reaches a pixel or two at 256x256."""
    mi = mitsuba()
    if assets.textures and rng.uniform() < 0.4:
        return {"type": "bitmap", "filename": str(rng.choice(assets.textures)),
                "to_uv": mi.ScalarTransform4f().scale([float(rng.uniform(6, 16) * repeat)] * 3)}
    size = 512
    y, x = np.mgrid[0:size, 0:size] / size
    n = rng.integers(20, 80)
    kind = rng.integers(3)
    if kind == 0:
        mask = (np.floor(x * n) + np.floor(y * n)) % 2
    elif kind == 1:
        angle = rng.uniform(0, np.pi)
        mask = (np.sin((x * np.cos(angle) + y * np.sin(angle)) * n * np.pi) > 0).astype(float)
    else:   # fine noise: a random value per cell of an n x n grid
        mask = rng.uniform(0, 1, (n, n))[np.minimum((y * n).astype(int), n - 1), np.minimum((x * n).astype(int), n - 1)]
    a, b = np.array(_colour(rng)), np.array(_colour(rng))
    image = (a * mask[..., None] + b * (1 - mask[..., None])).astype(np.float32)
    return {"type": "bitmap", "bitmap": mi.Bitmap(image), "filter_type": "nearest",
            "to_uv": mi.ScalarTransform4f().scale([float(repeat), float(repeat), 1.0])}


def finedetail(rng, assets):
    T = mitsuba().ScalarTransform4f
    fine = lambda repeat: {"type": "twosided", "bsdf": {"type": "diffuse",  # noqa: E731
                                                        "reflectance": _fine_texture(rng, assets, repeat)}}
    # the floor is 40 units across and the back wall 16: tiled so the pattern stays fine in view
    scene = {"floor": _floor(fine(float(rng.uniform(8, 16)))),
             "back": {"type": "rectangle", "bsdf": fine(float(rng.uniform(3, 6))),
                      "to_world": T().translate([0, 0, -2.5]).scale(8)}}
    # small repeated geometry: a grid of beads sharing one material, as a mesh of repeats would
    rows, cols = int(rng.integers(3, 7)), int(rng.integers(4, 10))
    bead = float(rng.uniform(0.05, 0.12))
    bsdf = _material(rng, assets, ("diffuse", "roughplastic", "roughconductor"))
    shape = str(rng.choice(["sphere", "cube"]))
    for r in range(rows):
        for c in range(cols):
            position = [(c - (cols - 1) / 2) * 3 * bead, bead, (r - (rows - 1) / 2) * 3 * bead + 0.5]
            scene[f"bead{r}_{c}"] = ({"type": "sphere", "center": position, "radius": bead, "bsdf": bsdf}
                                     if shape == "sphere" else
                                     {"type": "cube", "to_world": T().translate(position).scale(bead * 0.8), "bsdf": bsdf})
    for i in range(rng.integers(1, 3)):
        s = float(rng.uniform(0.3, 0.5))
        position = [float(rng.choice([-1, 1]) * rng.uniform(1.2, 2)), s, float(rng.uniform(-1.5, 0))]
        scene[f"object{i}"] = _object(rng, assets, position, s, {"type": "twosided", "bsdf": {
            "type": "diffuse", "reflectance": _fine_texture(rng, assets)}})
    size = rng.uniform(1, 3, 2)
    scene["light"] = _area_light([float(rng.uniform(-3, 3)), float(rng.uniform(3, 5)), float(rng.uniform(1, 4))],
                                 [0, 0, 0], size, rng.uniform(3, 10) / np.prod(size), _colour(rng, 0.7, 1.0))
    scene["fill"] = {"type": "constant", "radiance": {"type": "rgb", "value": [float(rng.uniform(0.05, 0.3))] * 3}}
    return scene, _camera(rng, [rng.uniform(-0.5, 0.5), rng.uniform(1.2, 2.2), 4.5], [0, 0.2, 0], rng.uniform(35, 50))


def skyview(rng, assets):
    scene = {"environment": _environment(rng, assets, scale=(0.5, 2.0)),
             "floor": _floor(_material(rng, assets, ("diffuse", "textured", "roughplastic")), size=40)}
    for i in range(rng.integers(1, 5)):
        s = float(rng.uniform(0.3, 0.8))
        position = [float(rng.uniform(-2.5, 2.5)), s, float(rng.uniform(-3, 1))]
        scene[f"object{i}"] = _object(rng, assets, position, s, _material(rng, assets))
    # emitters in view: glowing spheres above the ground
    for i in range(rng.integers(1, 4)):
        radius = float(rng.uniform(0.08, 0.3))
        scene[f"lamp{i}"] = {"type": "sphere", "radius": radius,
                             "center": [float(rng.uniform(-3, 3)), float(rng.uniform(0.5, 2.5)), float(rng.uniform(-4, 0))],
                             "emitter": {"type": "area", "radiance": {"type": "rgb", "value":
                                         [float(v) for v in np.array(_colour(rng, 0.6, 1.0)) * rng.uniform(2, 20)]}}}
    # a low camera tilted up: the environment fills a third or more of the frame
    return scene, _camera(rng, [rng.uniform(-1, 1), rng.uniform(0.4, 1.2), 7], [0, rng.uniform(1.2, 2.2), 0],
                          rng.uniform(45, 65))


def glossy(rng, assets):
    scene = {"floor": _floor(_material(rng, assets, ("diffuse", "roughplastic", "textured"))),
             "back": {"type": "rectangle", "bsdf": _material(rng, assets, ("diffuse", "roughplastic")),
                      "to_world": mitsuba().ScalarTransform4f().translate([0, 0, -3]).scale(10)}}
    for i in range(rng.integers(3, 8)):
        s = float(rng.uniform(0.25, 0.6))
        position = [float(rng.uniform(-2.2, 2.2)), s, float(rng.uniform(-2, 1))]
        if i % 2 == 0:   # glossy: low-roughness conductors and plastics, sharp highlights of the small light
            bsdf = ({"type": "roughconductor", "material": str(rng.choice(CONDUCTORS)), "distribution": "ggx",
                     "alpha": float(rng.uniform(0.02, 0.2))} if rng.uniform() < 0.5 else
                    {"type": "roughplastic", "distribution": "ggx", "alpha": float(rng.uniform(0.02, 0.15)),
                     "diffuse_reflectance": {"type": "rgb", "value": _colour(rng)}})
        else:
            bsdf = _material(rng, assets, ("diffuse", "textured"))
        scene[f"object{i}"] = _object(rng, assets, position, s, bsdf)
    light_position = [float(rng.uniform(-3, 3)), float(rng.uniform(2.5, 5)), float(rng.uniform(-0.5, 3))]
    radius = float(rng.uniform(0.03, 0.1))
    scene["light"] = {"type": "sphere", "center": light_position, "radius": radius,
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value":
                                  [float(rng.uniform(250, 2000) / radius ** 2 * 0.01)] * 3}}}
    scene["fill"] = {"type": "constant", "radiance": {"type": "rgb", "value": [float(rng.uniform(0.01, 0.06))] * 3}}
    return scene, _camera(rng, [rng.uniform(-1, 1), rng.uniform(1.5, 3.0), 6], [0, 0.4, 0], rng.uniform(35, 50))


def glassware(rng, assets):
    mi = mitsuba()
    scene = {"floor": _floor(_material(rng, assets, ("diffuse", "textured"))),
             # a sky with a large soft sun: light through glass makes caustics, and a reference can
             # converge (reports.convergence: the 0.05-rad sun of the other skies needed > 16k spp)
             "environment": {"type": "envmap", "bitmap": mi.Bitmap(_procedural_sky(rng, sun_radius=0.2,
                                                                                   sun_radiance=(20, 100))),
                             "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], float(rng.uniform(0, 360)))}}
    for i in range(rng.integers(2, 6)):
        s = float(rng.uniform(0.25, 0.6))
        position = [float(rng.uniform(-2, 2)), s, float(rng.uniform(-1.5, 1))]
        bsdf = ({"type": "dielectric", "int_ior": float(rng.uniform(1.3, 1.8))} if rng.uniform() < 0.6 else
                {"type": "roughdielectric", "distribution": "ggx", "alpha": float(rng.uniform(0.03, 0.3)),
                 "int_ior": float(rng.uniform(1.3, 1.8))})
        scene[f"glass{i}"] = _object(rng, assets, position, s, bsdf)
    for i in range(rng.integers(0, 3)):
        s = float(rng.uniform(0.2, 0.5))
        position = [float(rng.uniform(-2.5, 2.5)), s, float(rng.uniform(-2.5, -1))]
        scene[f"object{i}"] = _object(rng, assets, position, s, _material(rng, assets, ("diffuse", "textured")))
    return scene, _camera(rng, [rng.uniform(-1, 1), rng.uniform(1.2, 2.5), 5.5], [0, 0.4, 0], rng.uniform(35, 50))


FAMILIES = {f.__name__: f for f in (cornell, studio, caustics, textured, clutter, gallery,
                                    finedetail, skyview, glossy, glassware)}
# drawn from (rng, assets) like the others, but as XML (a random_scenes.RandomScene): load() renders
# it from a file
FAMILIES[random_scenes.FAMILY] = random_scenes.family


# ================================================================================================
# Loading
# ================================================================================================

def _camera_from_sensor(sensor, path: str) -> dict:
    """The camera dict of render.make_sensor from a perspective or thin-lens sensor (the thin
    lens adds "type": "thinlens", "aperture_radius" and "focus_distance")."""
    mi = mitsuba()
    description = str(sensor)
    if not description.startswith(("PerspectiveCamera", "ThinLensCamera")):
        raise RenderError(f"{path}: only perspective and thin-lens sensors are supported, the scene has "
                          f"{description.split('[')[0]}")
    params = mi.traverse(sensor)
    matrix = np.array(params["to_world"].matrix, dtype=np.float64).reshape(4, 4)
    camera = {"fov": float(np.array(params["x_fov"]).ravel()[0]), "fov_axis": "x",
              "to_world": mi.ScalarTransform4f(matrix),
              "near_clip": float(params["near_clip"]), "far_clip": float(params["far_clip"]),
              "size": tuple(int(v) for v in sensor.film().size())}
    if description.startswith("ThinLensCamera"):
        camera.update(type="thinlens", aperture_radius=float(np.array(params["aperture_radius"]).ravel()[0]),
                      focus_distance=float(np.array(params["focus_distance"]).ravel()[0]))
    return camera


def _load_xml(path: str):
    """A Mitsuba 3 XML file as (scene, camera); RenderError when Mitsuba cannot load it."""
    mi = mitsuba()
    if not os.path.isfile(path):
        raise RenderError(f"{path}: no such scene file")
    from renderer import integrator   # after mitsuba(): its classes need the variant
    try:
        scene = integrator.load_xml_scene(path)   # mi.load_file, with `principled` made splittable
    except Exception as e:
        raise RenderError(f"{path}: Mitsuba cannot load this scene ({str(e).strip().splitlines()[-1]})") from e
    if not scene.sensors():
        raise RenderError(f"{path}: the scene has no sensor")
    return scene, _camera_from_sensor(scene.sensors()[0], path)


def random_scene_label(variant: int, seed: int = 0) -> str:
    """`random/<variant>`, with `/seed<seed>` for a scene seed other than 0."""
    return f"{random_scenes.FAMILY}/{variant}" + (f"/seed{seed}" if seed else "")


def assets_identity(name: str, assets_dir: str | None = None) -> str:
    """What the scene `name` takes its assets from: Assets.identity for a family, `xml` for an XML
    file (its own files)."""
    return Assets(assets_dir).identity if name in FAMILIES else "xml"


def load(name: str, variant: int = 0, assets_dir: str | None = None, scene_path: str | None = None,
         seed: int = 0, gap_rooms: float = 0.0):
    """The scene `name` (a family of FAMILIES, or a Mitsuba 3 XML file) as (scene, camera, label).

    camera: {"fov", "to_world", ...; "size": (width, height) of an XML scene's film}. For a family
    the variant's random draws come from stream_seed(name, variant). The `random` family is drawn
    from (variant, seed) and rendered from its XML file: `scene_path` (kept when it exists, as a
    dataset renders what it wrote), else a temporary file removed once loaded; `gap_rooms`: its share
    of rooms lit through a gap (random_scenes). Raises RenderError
    with the reason for an unknown name or a file Mitsuba cannot load.
    """
    mi = mitsuba()
    if name == random_scenes.FAMILY:
        assets = Assets(assets_dir)
        if scene_path is not None:
            path = random_scenes.scene_file(variant, seed, assets, scene_path, gap_rooms=gap_rooms)
            scene, camera = _load_xml(path)
        else:
            with tempfile.TemporaryDirectory(prefix="kpcn-random-") as folder:
                path = random_scenes.scene_file(variant, seed, assets, os.path.join(folder, "scene.xml"),
                                                gap_rooms=gap_rooms)
                scene, camera = _load_xml(path)   # Mitsuba has read every file it names
        return scene, camera, random_scene_label(variant, seed)
    if name in FAMILIES:
        rng = np.random.default_rng(stream_seed("scene", name, variant))
        scene_dict, camera = FAMILIES[name](rng, Assets(assets_dir))
        from renderer import integrator   # after mitsuba(): its classes need the variant
        scene_dict = integrator.with_split_principled({"type": "scene", **scene_dict})
        try:
            scene = mi.load_dict(scene_dict)
        except Exception as e:
            raise RenderError(f"scene family '{name}' variant {variant}: Mitsuba refused it ({e})") from e
        return scene, camera, f"{name}/{variant}"
    if name.lower().endswith(".xml") or os.path.sep in name:
        scene, camera = _load_xml(name)
        return scene, camera, os.path.basename(name)
    raise RenderError(f"unknown scene '{name}': give a Mitsuba 3 XML file or one of {', '.join(FAMILIES)}")
