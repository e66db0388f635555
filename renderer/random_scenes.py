"""Random scenes: the `random` scene family, every variant drawn anew from (variant, seed), as Mitsuba 3 XML.

The other families (scenes.py) vary a fixed layout; this one draws the layout itself, so that the
training data covers what users render rather than nine hand-made set-ups:

- **objects**: 1-30 (`MAX_OBJECTS`) of `OBJECT_KINDS`: the assets' meshes, Mitsuba's primitives
  (sphere, cube, rectangle, disk, cylinder) and clusters of small parts (studs on a plate, grilles
  of thin bars, wires as chains of thin cylinders, leaves as small rectangles and disks), resting
  on a ground, floating, in a room or in front of a backdrop (`SETTINGS`);
- **materials** over every BSDF the split integrator (integrator.py) handles, `BSDF_KINDS`:
  diffuse, plastic, roughplastic, conductor and roughconductor (Mitsuba's presets), dielectric,
  roughdielectric, thindielectric, principled and blendbsdf, with albedo, roughness and blend
  textures from the assets, Mitsuba's `checkerboard` and bitmaps this module draws (stripes,
  noise, dots, grids, bricks, cells, rings), at random scales;
- **lights** (`LIGHT_KINDS`): the assets' environment maps at random rotation and strength, seen
  or hidden by the scene itself (behind a backdrop, inside a room, or above a camera that looks
  down at the ground: the XML's integrator is a plain `path`, without max_depth or hide_emitters,
  so that what renders it shows what the dataset rendered), Mitsuba's `sunsky`, a `directional`
  sun with a constant
  sky, a constant fill, area lights (rectangles, disks, spheres) from tiny (< 2 cm) to large
  (> 1 m, the scene is a few metres across) and sometimes in view, spot and point lights, and an
  emitter seen through a glass object;
- **rooms lit through a gap** (`gap_rooms`, a share of the room settings; 0, none, in the datasets
  made so far): a closed room with one opening, a door ajar (3-30 cm wide), a window or a skylight
  (`GAP_KINDS`), lit only by the sky outside it, the sun aimed through it most of the time, so the
  room is lit by what comes in and bounces (the held-out scene narrow_opening's case); whether a
  room is one is drawn from a stream of its own, so the other variants draw exactly as without it;
- **camera**: field of view 18-85 degrees, distance and look-at framed on the objects (or, one time
  in six, on one of them), and one time in four depth of field (`thinlens`).

A variant is drawn from `numpy.random.default_rng(stream_seed("random-scene", seed, variant))`:
the same (variant, seed) always gives the same XML text. `draw` is the drawing alone (NumPy, no
rendering); `generate` also checks each draw with a cheap preview (PREVIEW_SIZE at PREVIEW_SPP,
and camera rays cast at the objects): a draw whose preview is mostly black, dominated by a few
bright pixels, or shows objects in less than MIN_OBJECT_COVERAGE of the frame is drawn again from
the same stream (up to MAX_ATTEMPTS times), and the accepted draw's emitters are scaled by a power
of 2^(1/4) so that its 90th percentile of luminance lands near a target drawn per variant. The
scene is XML from the start: `write` puts it in a file whose asset paths are relative to it
(`$assets`, `$textures` defaults), with the bitmaps it draws in `textures/` beside it, so the file
renders the same scene anywhere (`python -m renderer render --scene=FILE.xml`); scenes.load and the
dataset command render the random family from these files.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import tempfile
from xml.sax.saxutils import quoteattr

import numpy as np

from kpcnlib.files import atomic_output, write_text_atomic
from renderer.backend import RenderError, mitsuba, stream_seed

__all__ = ["RandomScene", "family", "draw", "generate", "write", "scene_file", "preview_statistics",
           "acceptable", "object_coverage", "pattern", "FAMILY", "MAX_OBJECTS", "OBJECT_KINDS", "BSDF_KINDS",
           "LIGHT_KINDS", "SETTINGS", "GAP_KINDS", "CONDUCTOR_PRESETS", "MAX_ATTEMPTS", "MIN_OBJECT_COVERAGE",
           "PREVIEW_SIZE", "PREVIEW_SPP", "PREVIEW_SPP_THROUGH_GAP", "FILM_SIZE"]

FAMILY = "random"
MAX_OBJECTS = 30
OBJECT_KINDS = ("mesh", "sphere", "cube", "rectangle", "disk", "cylinder",
                "studs", "grille", "wires", "leaves")
_OBJECT_WEIGHTS = (0.22, 0.11, 0.11, 0.06, 0.05, 0.09, 0.09, 0.08, 0.09, 0.10)
CLUSTERS = ("studs", "grille", "wires", "leaves")
BSDF_KINDS = ("diffuse", "plastic", "roughplastic", "conductor", "roughconductor", "dielectric",
              "roughdielectric", "thindielectric", "principled", "blendbsdf")
_BSDF_WEIGHTS = (0.17, 0.08, 0.12, 0.07, 0.12, 0.08, 0.06, 0.05, 0.15, 0.10)
TRANSMISSIVE = ("dielectric", "roughdielectric", "thindielectric")
# what info["lights"] can hold: the kind of every emitter, and what it is like
LIGHT_KINDS = ("envmap", "envmap_seen", "envmap_hidden", "sunsky", "directional", "constant",
               "area", "area_tiny", "area_large", "area_seen", "spot", "point", "behind_glass", "through_gap")
SETTINGS = ("ground", "backdrop", "room", "void")
_SETTING_WEIGHTS = (0.45, 0.15, 0.22, 0.18)
# the one opening of a room lit through a gap: a door ajar and a window in a side wall, a skylight
GAP_KINDS = ("door", "window", "skylight")
_GAP_WEIGHTS = (0.4, 0.4, 0.2)
# Mitsuba's conductor presets (its spectral data), "none" being a perfect mirror
CONDUCTOR_PRESETS = ("Ag", "Al", "Au", "Cu", "Cr", "Ni_palik", "W", "TiN", "Hg", "Mo", "Rh",
                     "V_palik", "Be", "CuO", "a-C", "Li", "Ir", "Ta", "none")
ALBEDO_PATTERNS = ("stripes", "checker", "noise", "dots", "grid", "bricks", "cells", "rings")
# meshes whose up axis is not +y (the other assets' meshes stand on y)
MESH_UP = {"teapot": "z"}

MAX_ATTEMPTS = 6
MIN_OBJECT_COVERAGE = 0.04      # of the frame, in the preview
FILM_SIZE = (256, 256)          # the film of the written XML (the dataset renders its own size)
# The preview renders at the film's (and the dataset's default) size, so that renders of that size
# reuse its compiled kernel (drjit compiles per scene structure and resolution, 1-10 s for these
# scenes, not per spp or seed); its statistics are taken on 2x2 block means.
PREVIEW_SIZE = FILM_SIZE
PREVIEW_SPP = 2
# a room lit through a gap is lit by bounces: at 2 spp most of its pixels are still black
PREVIEW_SPP_THROUGH_GAP = 32
TEXTURE_SIZE = 256
MAX_PARTS = 1500                # shapes of all clusters of a scene together
_EXPOSURE_STEP = 0.25           # light scale in powers of 2^(1/4): stable against float noise


# ================================================================================================
# XML elements
# ================================================================================================

def _num(x) -> str:
    return format(float(x), ".6g")


def _vec(v) -> str:
    return ", ".join(_num(x) for x in v)


class _E:
    """One XML element; `strength` marks a value that scales with the scene's light scale."""

    __slots__ = ("tag", "attrs", "children", "strength")

    def __init__(self, tag, attrs=None, children=(), strength=False):
        self.tag, self.attrs, self.children, self.strength = tag, dict(attrs or {}), list(children), strength

    def text(self, indent: int, light_scale: float) -> str:
        attrs = dict(self.attrs)
        if isinstance(attrs.get("value"), np.ndarray):     # a matrix, formatted only when written
            attrs["value"] = " ".join(_num(x) for x in attrs["value"].ravel())
        if self.strength:
            values = [float(v) * light_scale for v in attrs["value"].split(",")]
            attrs["value"] = _vec(values)
        head = " " * indent + "<" + self.tag + "".join(f" {k}={quoteattr(str(v))}" for k, v in attrs.items())
        if not self.children:
            return head + "/>\n"
        return (head + ">\n" + "".join(c.text(indent + 4, light_scale) for c in self.children)
                + " " * indent + f"</{self.tag}>\n")


def _float(name, value, strength=False):
    return _E("float", {"name": name, "value": _num(value)}, strength=strength)


def _rgb(name, value, strength=False):
    return _E("rgb", {"name": name, "value": _vec(value)}, strength=strength)


def _string(name, value):
    return _E("string", {"name": name, "value": value})


def _boolean(name, value):
    return _E("boolean", {"name": name, "value": "true" if value else "false"})


def _matrix(m, name="to_world"):
    return _E("transform", {"name": name}, [_E("matrix", {"value": np.array(m, dtype=float)})])


def _ref(identifier):
    return _E("ref", {"id": identifier})


# ================================================================================================
# Geometry helpers (4x4 matrices, y up)
# ================================================================================================

def _translate(t):
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _scale(s):
    if np.ndim(s) == 0:
        return np.diag([float(s), float(s), float(s), 1.0])
    return np.diag([float(s[0]), float(s[1]), float(s[2]), 1.0])


def _rotation(axis, angle_degrees):
    x, y, z = (float(v) for v in axis)
    length = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / length, y / length, z / length
    a = math.radians(angle_degrees)
    c, s, t = math.cos(a), math.sin(a), 1 - math.cos(a)
    m = np.eye(4)
    m[:3, :3] = [[t * x * x + c, t * x * y - s * z, t * x * z + s * y],
                 [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
                 [t * x * z - s * y, t * y * z + s * x, t * z * z + c]]
    return m


def _align_z(direction):
    """A rotation taking +z to `direction`."""
    x, y, z = (float(v) for v in direction)
    length = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / length, y / length, z / length
    axis = (-y, x, 0.0)                        # z cross d
    if x * x + y * y < 1e-18:
        return np.eye(4) if z > 0 else _rotation([1, 0, 0], 180)
    return _rotation(axis, math.degrees(math.acos(max(-1.0, min(1.0, z)))))


def _random_rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    return m


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _log_uniform(rng, low, high):
    return float(np.exp(rng.uniform(math.log(low), math.log(high))))


@functools.lru_cache(maxsize=32)
def _mesh_info(path: str):
    """(bounding-box min, max, has texture coordinates) of a PLY mesh, read with NumPy."""
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline()
            if not line:
                raise RenderError(f"{path}: not a PLY file (no end_header)")
            header.append(line.decode("ascii", "replace").strip())
            if header[-1] == "end_header":
                break
        binary = "binary_little_endian" in header[1]
        count, props, in_vertex = 0, [], False
        for entry in header:
            words = entry.split()
            if words and words[0] == "element":
                in_vertex = words[1] == "vertex"
                count = int(words[2]) if in_vertex else count
            elif words and words[0] == "property" and in_vertex:
                props.append(words[-1])
        if binary:
            vertices = np.frombuffer(f.read(4 * len(props) * count), dtype="<f4").reshape(count, len(props))
        else:
            vertices = np.array([f.readline().split()[:len(props)] for _ in range(count)], dtype=float)
    xyz = vertices[:, :3].astype(float)
    return xyz.min(0), xyz.max(0), bool({"u", "s", "texture_u"} & set(props))


@functools.lru_cache(maxsize=16)
def _envmap_irradiance(path: str) -> float:
    """Irradiance on an upward surface from a lat-long map at scale 1 (pi times its mean radiance
    over the upper half, luminance), to calibrate the map's `scale`."""
    image = np.array(mitsuba().Bitmap(path), dtype=np.float64)[..., :3]
    height, width = image.shape[:2]
    theta = (np.arange(height // 2) + 0.5) / height * np.pi          # row 0 is the zenith (+y)
    luminance = image[: height // 2] @ np.array([0.2126, 0.7152, 0.0722])
    solid_angle = (2 * np.pi / width) * (np.pi / height) * np.sin(theta)
    return float(np.sum(luminance * (np.cos(theta) * solid_angle)[:, None]))


# ================================================================================================
# The drawn scene
# ================================================================================================

@dataclasses.dataclass
class RandomScene:
    """One drawn variant.

    body: the scene's XML elements (text via `xml`); textures: file name -> the recipe of each
    bitmap the draw made (`pattern`'s arguments; written into the textures folder beside the
    XML, the name being unique to the recipe); info: what was drawn
    (object count and kinds, BSDF kinds, light kinds, setting, camera), also in the XML's first
    comment; light_scale: the factor every emitter's strength is multiplied by.
    """
    variant: int
    seed: int
    body: list
    textures: dict
    info: dict
    light_scale: float = 1.0

    def xml(self, assets: str, textures: str) -> str:
        """The scene as Mitsuba 3 XML; `assets` and `textures` are the defaults of $assets and
        $textures (relative paths resolve against the XML file's folder)."""
        info = dict(self.info, light_scale=self.light_scale)
        comment = json.dumps(info, sort_keys=True).replace("--", "- -")
        text = ['<?xml version="1.0" encoding="utf-8"?>\n',
                f"<!-- kpcn random scene (renderer/random_scenes.py): variant {self.variant}, seed {self.seed} -->\n",
                f"<!-- {comment} -->\n",
                '<scene version="3.0.0">\n',
                f'    <default name="assets" value={quoteattr(assets)}/>\n',
                f'    <default name="textures" value={quoteattr(textures)}/>\n',
                '    <integrator type="path"/>\n']
        text += [element.text(4, self.light_scale) for element in self.body]
        text.append("</scene>\n")
        return "".join(text)


class _Draw:
    """The state of one draw: the rng stream, the assets, and the elements made so far."""

    def __init__(self, rng, assets):
        self.rng = rng
        self.meshes = list(getattr(assets, "meshes", []) or [])
        self.meshes = [m for m in self.meshes if m.lower().endswith(".ply")]
        self.envmaps = [e for e in (getattr(assets, "envmaps", []) or []) if e.lower().endswith((".exr", ".hdr"))]
        self.images = list(getattr(assets, "textures", []) or [])
        self.assets_dir = getattr(assets, "directory", None)
        self.bsdfs: list[_E] = []
        self.palette: list[tuple[str, str, bool]] = []     # (id, kind, textured) of material()'s BSDFs
        self.shapes: list[_E] = []
        self.emitters: list[_E] = []
        self.textures: dict[str, np.ndarray] = {}
        self.bsdf_kinds: set[str] = set()
        self.texture_kinds: set[str] = set()
        self.lights: set[str] = set()
        self.parts = 0

    # --- assets --------------------------------------------------------------------------------
    def asset_path(self, path: str) -> str:
        rel = os.path.relpath(path, self.assets_dir).replace(os.sep, "/")
        return "$assets/" + rel

    # --- textures ------------------------------------------------------------------------------
    def _generated(self, grey=False, low=0.0, high=1.0):
        """A bitmap this module draws (file name, kind): a two- or three-colour pattern, or for
        `grey` a one-channel map with values in [low, high] (roughness, blend weights). Only its
        recipe is drawn here (kind and a seed of its own); `pattern` makes the pixels when the
        file is written, so drawing stays cheap."""
        kind = str(self.rng.choice(ALBEDO_PATTERNS))
        sub_seed = int(self.rng.integers(2 ** 62))
        name = f"{kind}_{sub_seed:016x}.png"
        self.textures[name] = (kind, sub_seed, bool(grey), float(low), float(high))
        return name, kind

    def _to_uv(self, scale_range):
        rng = self.rng
        s = _log_uniform(rng, *scale_range)
        aspect = float(np.exp(rng.normal(0, 0.2)))
        return _E("transform", {"name": "to_uv"}, [
            _E("scale", {"x": _num(s * aspect), "y": _num(s / aspect)}),
            _E("translate", {"x": _num(rng.uniform(0, 1)), "y": _num(rng.uniform(0, 1))})])

    def albedo_texture(self, name: str) -> _E:
        """A colour texture: an asset image, Mitsuba's checkerboard or a drawn bitmap."""
        rng = self.rng
        roll = rng.uniform()
        if self.images and roll < 0.35:
            self.texture_kinds.add("asset")
            return _E("texture", {"type": "bitmap", "name": name}, [
                _string("filename", self.asset_path(str(rng.choice(self.images)))),
                _string("filter_type", str(rng.choice(["bilinear", "nearest"]))), self._to_uv((0.5, 8))])
        if roll < 0.6:
            self.texture_kinds.add("checkerboard")
            return _E("texture", {"type": "checkerboard", "name": name}, [
                _rgb("color0", _albedo(rng)), _rgb("color1", _albedo(rng)), self._to_uv((1, 40))])
        filename, kind = self._generated()
        self.texture_kinds.add("generated")
        return _E("texture", {"type": "bitmap", "name": name}, [
            _string("filename", "$textures/" + filename),
            _string("filter_type", str(rng.choice(["bilinear", "nearest"]))), self._to_uv((0.5, 6))])

    def grey_texture(self, name: str, low: float, high: float) -> _E:
        """A one-channel texture with values in [low, high]: checkerboard, a drawn map, or an asset image."""
        rng = self.rng
        roll = rng.uniform()
        if roll < 0.35:
            self.texture_kinds.add("checkerboard")
            a, b = rng.uniform(low, high, 2)
            return _E("texture", {"type": "checkerboard", "name": name}, [
                _float("color0", a), _float("color1", b), self._to_uv((1, 30))])
        if self.images and roll < 0.5 and high >= 0.9:
            self.texture_kinds.add("asset")
            return _E("texture", {"type": "bitmap", "name": name}, [
                _string("filename", self.asset_path(str(rng.choice(self.images)))), _boolean("raw", True),
                self._to_uv((0.5, 6))])
        filename, _ = self._generated(grey=True, low=low, high=high)
        self.texture_kinds.add("generated")
        return _E("texture", {"type": "bitmap", "name": name}, [
            _string("filename", "$textures/" + filename), _boolean("raw", True), self._to_uv((0.5, 6))])

    # --- materials -----------------------------------------------------------------------------
    def _bsdf(self, kind: str, textured: bool, depth: int = 0) -> tuple[_E, bool]:
        """A BSDF element of `kind` (and whether it transmits light)."""
        rng = self.rng
        self.bsdf_kinds.add(kind)
        colour = lambda name, p: (self.albedo_texture(name) if textured and rng.uniform() < p  # noqa: E731
                                  else _rgb(name, _albedo(rng)))
        if kind == "diffuse":
            return _E("bsdf", {"type": "diffuse"}, [colour("reflectance", 0.45)]), False
        if kind == "plastic":
            return _E("bsdf", {"type": "plastic"}, [colour("diffuse_reflectance", 0.35),
                                                    _float("int_ior", rng.uniform(1.3, 1.8)),
                                                    _boolean("nonlinear", rng.uniform() < 0.3)]), False
        if kind == "roughplastic":
            return _E("bsdf", {"type": "roughplastic"}, [
                _string("distribution", str(rng.choice(["ggx", "beckmann"]))),
                _float("alpha", _log_uniform(rng, 0.02, 0.6)), colour("diffuse_reflectance", 0.35),
                _float("int_ior", rng.uniform(1.3, 1.8))]), False
        if kind in ("conductor", "roughconductor"):
            children = [_string("material", str(rng.choice(CONDUCTOR_PRESETS)))]
            if rng.uniform() < 0.2:
                children.append(colour("specular_reflectance", 0.5) if rng.uniform() < 0.5
                                else _rgb("specular_reflectance", rng.uniform(0.4, 1.0, 3)))
            if kind == "roughconductor":
                children.append(_string("distribution", str(rng.choice(["ggx", "beckmann"]))))
                if rng.uniform() < 0.15:
                    children += [_float("alpha_u", _log_uniform(rng, 0.01, 0.5)),
                                 _float("alpha_v", _log_uniform(rng, 0.01, 0.5))]
                elif textured and rng.uniform() < 0.3:
                    low = _log_uniform(rng, 0.01, 0.2)
                    children.append(self.grey_texture("alpha", low, min(1.0, low + rng.uniform(0.1, 0.6))))
                    self.texture_kinds.add("roughness")
                else:
                    children.append(_float("alpha", _log_uniform(rng, 0.01, 0.7)))
            return _E("bsdf", {"type": kind}, children), False
        if kind == "dielectric":
            children = [_float("int_ior", rng.uniform(1.3, 1.9))]
            if rng.uniform() < 0.3:
                children.append(_rgb("specular_transmittance", rng.uniform(0.4, 1.0, 3)))
            return _E("bsdf", {"type": "dielectric"}, children), True
        if kind == "roughdielectric":
            children = [_float("int_ior", rng.uniform(1.3, 1.8)),
                        _string("distribution", str(rng.choice(["ggx", "beckmann"])))]
            if textured and rng.uniform() < 0.25:
                children.append(self.grey_texture("alpha", 0.02, rng.uniform(0.2, 0.6)))
                self.texture_kinds.add("roughness")
            else:
                children.append(_float("alpha", _log_uniform(rng, 0.01, 0.5)))
            return _E("bsdf", {"type": "roughdielectric"}, children), True
        if kind == "thindielectric":
            return _E("bsdf", {"type": "thindielectric"}, [_float("int_ior", rng.uniform(1.3, 1.8))]), True
        if kind == "principled":
            children = [colour("base_color", 0.45)]
            if textured and rng.uniform() < 0.3:
                children.append(self.grey_texture("roughness", 0.0, rng.uniform(0.3, 1.0)))
                self.texture_kinds.add("roughness")
            else:
                children.append(_float("roughness", rng.uniform(0.0, 1.0) ** 1.5))
            children.append(_float("metallic", float(rng.choice([0.0, 1.0, rng.uniform()], p=[0.5, 0.3, 0.2]))))
            transmits = rng.uniform() < 0.15
            if transmits:     # `eta` and `specular` are one setting in two forms: one of them
                children += [_float("spec_trans", rng.uniform(0.5, 1.0)), _float("eta", rng.uniform(1.3, 1.7))]
            else:
                children.append(_float("specular", rng.uniform(0.0, 1.0)))
            if rng.uniform() < 0.2:
                children.append(_float("anisotropic", rng.uniform(0, 0.9)))
            if rng.uniform() < 0.2:
                children += [_float("sheen", rng.uniform(0, 1)), _float("sheen_tint", rng.uniform(0, 1))]
            if rng.uniform() < 0.25:
                children += [_float("clearcoat", rng.uniform(0.2, 1)), _float("clearcoat_gloss", rng.uniform(0.3, 1))]
            return _E("bsdf", {"type": "principled"}, children), transmits
        if kind == "blendbsdf":
            parts = [str(rng.choice([k for k in BSDF_KINDS if k != "blendbsdf"])) for _ in range(2)]
            a, ta = self._bsdf(parts[0], textured and rng.uniform() < 0.5, depth + 1)
            b, tb = self._bsdf(parts[1], textured and rng.uniform() < 0.5, depth + 1)
            if rng.uniform() < 0.6:
                weight = self.grey_texture("weight", 0.0, 1.0)
                self.texture_kinds.add("blend")
            else:
                weight = _float("weight", rng.uniform(0.1, 0.9))
            return _E("bsdf", {"type": "blendbsdf"}, [weight, a, b]), ta or tb
        raise AssertionError(kind)

    def material(self, kinds=None, weights=None, textured=True, sheet=False) -> str:
        """A BSDF of the scene, by id: one of its earlier ones (the more it has, the likelier, up
        to one time in two: scenes share materials, and each distinct BSDF costs kernel compile
        time) or a new one; one-sided opaque BSDFs come wrapped in `twosided`. `sheet`: the
        shape is a single surface (no inside), so smooth and rough dielectrics, which need one,
        become thin dielectrics."""
        rng = self.rng
        kinds = kinds or BSDF_KINDS
        if self.palette and rng.uniform() < min(0.5, len(self.palette) / 10):
            fits = [identifier for identifier, kind, was_textured in self.palette
                    if kind in kinds and (textured or not was_textured)
                    and not (sheet and kind in ("dielectric", "roughdielectric"))]
            if fits:
                return str(rng.choice(fits))
        weights = np.asarray(weights if weights is not None else
                             [_BSDF_WEIGHTS[BSDF_KINDS.index(k)] for k in kinds], float)
        kind = str(rng.choice(kinds, p=weights / weights.sum()))
        if sheet and kind in ("dielectric", "roughdielectric"):
            kind = "thindielectric"
        element, transmits = self._bsdf(kind, textured)
        identifier = f"bsdf{len(self.bsdfs)}"
        if not transmits:
            element = _E("bsdf", {"type": "twosided"}, [element])
        element.attrs["id"] = identifier
        self.bsdfs.append(element)
        self.palette.append((identifier, kind, textured))
        return identifier

    # --- shapes --------------------------------------------------------------------------------
    def shape(self, kind: str, matrix, bsdf: str | None, emitter: _E | None = None, extra=(), setting=False):
        """A shape; `setting`: a ground, backdrop or room wall (its id starts with "setting", which
        the preview's object coverage leaves out)."""
        children = [_matrix(matrix)] + list(extra)
        if bsdf is not None:
            children.append(_ref(bsdf))
        if emitter is not None:
            children.append(emitter)
        attrs = {"type": kind}
        if setting:
            attrs["id"] = f"setting{sum(1 for e in self.shapes if 'id' in e.attrs)}"
        self.shapes.append(_E("shape", attrs, children))


def pattern(kind: str, sub_seed: int, grey: bool, low: float, high: float) -> np.ndarray:
    """The pixels of a drawn bitmap (TEXTURE_SIZE square, uint8; H x W for `grey`, else H x W x 3)
    from its recipe: one of ALBEDO_PATTERNS, drawn from its own seed."""
    rng, n = np.random.default_rng(sub_seed), TEXTURE_SIZE
    y, x = (np.mgrid[0:n, 0:n] + 0.5) / n
    freq = _log_uniform(rng, 2, 40)
    angle = rng.uniform(0, np.pi)
    u, v = x * math.cos(angle) + y * math.sin(angle), -x * math.sin(angle) + y * math.cos(angle)
    if kind == "stripes":
        mask = (np.mod(u * freq, 1.0) < rng.uniform(0.2, 0.8)).astype(float)
    elif kind == "checker":
        k = int(rng.integers(2, 33))
        mask = ((np.floor(x * k) + np.floor(y * k)) % 2).astype(float)
    elif kind == "noise":     # fractal value noise, tileable
        mask = np.zeros((n, n))
        amplitude, total = 1.0, 0.0
        for octave in range(int(rng.integers(1, 6))):
            cells = 2 ** (octave + int(rng.integers(1, 4)))
            grid = rng.uniform(0, 1, (cells, cells))
            gy, gx = y * cells, x * cells
            i0, j0 = np.floor(gy).astype(int) % cells, np.floor(gx).astype(int) % cells
            fy, fx = gy - np.floor(gy), gx - np.floor(gx)
            fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
            value = (grid[i0, j0] * (1 - fx) * (1 - fy) + grid[i0, (j0 + 1) % cells] * fx * (1 - fy)
                     + grid[(i0 + 1) % cells, j0] * (1 - fx) * fy + grid[(i0 + 1) % cells, (j0 + 1) % cells] * fx * fy)
            mask += amplitude * value
            total += amplitude
            amplitude *= rng.uniform(0.3, 0.7)
        mask /= total
        if rng.uniform() < 0.4:
            mask = (mask > rng.uniform(0.35, 0.65)).astype(float)
    elif kind == "dots":
        k = int(rng.integers(3, 24))
        fy, fx = np.mod(y * k, 1.0) - 0.5, np.mod(x * k, 1.0) - 0.5
        mask = (fx * fx + fy * fy < rng.uniform(0.03, 0.2)).astype(float)
    elif kind == "grid":
        k, width = int(rng.integers(2, 24)), rng.uniform(0.03, 0.3)
        mask = ((np.mod(x * k, 1.0) < width) | (np.mod(y * k, 1.0) < width)).astype(float)
    elif kind == "bricks":
        rows = int(rng.integers(3, 20))
        cols = max(1, int(rows * rng.uniform(0.3, 1.0)))
        row = np.floor(y * rows)
        bx = np.mod(x * cols + 0.5 * (row % 2), 1.0)
        by = np.mod(y * rows, 1.0)
        mortar = rng.uniform(0.04, 0.15)
        mask = ((bx < mortar) | (by < mortar * cols / rows * 2)).astype(float)
    elif kind == "cells":     # Voronoi cells with a value each, tileable
        count = int(rng.integers(6, 80))
        points = rng.uniform(0, 1, (count, 2))
        values = rng.uniform(0, 1, count)
        best = np.full((n, n), np.inf)
        mask = np.zeros((n, n))
        for (py, px), value in zip(points, values):
            dy = np.abs(y - py)
            dx = np.abs(x - px)
            d = np.minimum(dy, 1 - dy) ** 2 + np.minimum(dx, 1 - dx) ** 2
            closer = d < best
            best = np.where(closer, d, best)
            mask = np.where(closer, value, mask)
    else:                     # rings
        cy, cx = rng.uniform(0, 1, 2)
        mask = (np.mod(np.hypot(x - cx, y - cy) * freq, 1.0) < rng.uniform(0.3, 0.7)).astype(float)
    if grey:
        image = (low + (high - low) * mask)[..., None]
    else:
        a, b = _albedo(rng), _albedo(rng)
        image = a * mask[..., None] + b * (1 - mask[..., None])
        if rng.uniform() < 0.3:   # a third colour on part of the pattern
            image = np.where((np.mod(v * freq * 0.5, 1.0) < 0.3)[..., None], _albedo(rng), image)
    data = np.clip(np.round(image * 255), 0, 255).astype(np.uint8)
    return data[..., 0] if grey else data


def _albedo(rng) -> np.ndarray:
    """A reflectance colour: random hue, saturation and value, now and then near black or white."""
    roll = rng.uniform()
    if roll < 0.08:
        return np.full(3, rng.uniform(0.01, 0.05))
    if roll < 0.16:
        return np.full(3, rng.uniform(0.8, 0.95))
    h, s, v = rng.uniform(), rng.uniform() ** 1.3, rng.uniform(0.08, 0.95)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


# ================================================================================================
# Objects: each builder makes its parts in a local frame (standing on y = 0, centred on the y
# axis, about `size` in radius) and returns its bounding radius and the centre height.
# ================================================================================================

def _object(d: _Draw, kind: str, size: float, place) -> tuple[float, float]:
    rng = d.rng
    if kind == "mesh":
        path = str(rng.choice(d.meshes))
        low, high, has_uv = _mesh_info(path)
        name = os.path.splitext(os.path.basename(path))[0]
        up = MESH_UP.get(name, "y")
        orient = _rotation([1, 0, 0], -90) if up == "z" else np.eye(4)
        corners = np.array([[x, y, z, 1] for x in (low[0], high[0]) for y in (low[1], high[1])
                            for z in (low[2], high[2])]) @ orient.T
        c_low, c_high = corners[:, :3].min(0), corners[:, :3].max(0)
        extent = float(np.max(c_high - c_low))
        s = 2 * size / extent
        centre = (c_low + c_high) / 2
        local = _scale(s) @ _translate([-centre[0], -c_low[1], -centre[2]]) @ orient
        bsdf = d.material(textured=has_uv)
        d.shape("ply", place @ local, bsdf, extra=[_string("filename", d.asset_path(path)),
                                                   _boolean("face_normals", rng.uniform() < 0.15)])
        half = (c_high - c_low) * s / 2
        return float(np.linalg.norm(half)), float(half[1])
    if kind == "sphere":
        d.shape("sphere", place @ _translate([0, size, 0]) @ _scale(size), d.material())
        return size, size
    if kind == "cube":
        half = size * rng.uniform(0.35, 1.0, 3)
        d.shape("cube", place @ _translate([0, half[1], 0]) @ _scale(half), d.material())
        return float(np.linalg.norm(half)), float(half[1])
    if kind == "cylinder":
        radius, height = size * rng.uniform(0.15, 0.8), size * rng.uniform(0.6, 2.0)
        bsdf = d.material()
        if rng.uniform() < 0.7:   # standing (the unit cylinder runs along z)
            frame, top = _rotation([1, 0, 0], -90), height
        else:                     # lying on its side
            frame, top = _translate([-height / 2, radius, 0]) @ _rotation([0, 1, 0], 90), 2 * radius
        d.shape("cylinder", place @ frame @ _scale([radius, radius, height]), bsdf)
        if rng.uniform() < 0.8:   # caps
            d.shape("disk", place @ frame @ _translate([0, 0, height]) @ _scale(radius), bsdf)
            d.shape("disk", place @ frame @ _rotation([1, 0, 0], 180) @ _scale(radius), bsdf)
        return float(math.hypot(radius, height / 2)), top / 2
    if kind in ("rectangle", "disk"):
        bsdf = d.material(sheet=True)
        a, b = size, size * rng.uniform(0.3, 1.0)
        stance = rng.uniform()
        if stance < 0.4:          # standing panel
            frame = _translate([0, b, 0])
        elif stance < 0.7:        # tilted, leaning
            tilt = rng.uniform(20, 70)
            frame = _translate([0, b * math.sin(math.radians(tilt)), 0]) @ _rotation([1, 0, 0], -(90 - tilt))
        else:                     # lying flat, a little above the ground
            frame = _translate([0, size * rng.uniform(0.01, 0.6), 0]) @ _rotation([1, 0, 0], -90)
        scale = [a, b, 1] if kind == "rectangle" else [a, a, 1]
        d.shape(kind, place @ frame @ _scale(scale), bsdf)
        return float(math.hypot(a, b)), b
    return _cluster(d, kind, size, place)


def _budget(d: _Draw, wanted: int) -> int:
    """How many parts a cluster may have (all clusters of a scene share MAX_PARTS)."""
    allowed = max(4, min(wanted, (MAX_PARTS - d.parts)))
    d.parts += allowed
    return allowed


def _cylinder_between(d: _Draw, place, p0, p1, radius, bsdf):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    d.shape("cylinder", place @ _translate(p0) @ _align_z(p1 - p0) @ _scale([radius, radius, length]), bsdf)


def _cluster(d: _Draw, kind: str, size: float, place) -> tuple[float, float]:
    rng = d.rng
    if kind == "studs":   # a plate with a grid of studs (a toy brick, a keyboard, rivets)
        nx, nz = int(rng.integers(2, 11)), int(rng.integers(1, 11))
        total = _budget(d, 2 * nx * nz + 1)
        while 2 * nx * nz + 1 > total and nx * nz > 1:
            nx, nz = max(1, nx - 1), max(1, nz - 1)
        pitch = 2 * size / max(nx, nz)
        plate = [nx * pitch / 2, pitch * rng.uniform(0.2, 0.8), nz * pitch / 2]
        plate_bsdf = d.material(("diffuse", "roughplastic", "plastic", "principled", "roughconductor"))
        stud_bsdf = plate_bsdf if rng.uniform() < 0.6 else d.material()
        d.shape("cube", place @ _translate([0, plate[1], 0]) @ _scale(plate), plate_bsdf)
        radius = pitch * rng.uniform(0.2, 0.42)
        height = radius * rng.uniform(0.4, 1.6)
        shape = str(rng.choice(["cylinder", "sphere"], p=[0.75, 0.25]))
        for i in range(nx):
            for k in range(nz):
                x, z = (i - (nx - 1) / 2) * pitch, (k - (nz - 1) / 2) * pitch
                if shape == "sphere":
                    d.shape("sphere", place @ _translate([x, 2 * plate[1], z]) @ _scale(radius), stud_bsdf)
                    continue
                base = _translate([x, 2 * plate[1], z]) @ _rotation([1, 0, 0], -90)
                d.shape("cylinder", place @ base @ _scale([radius, radius, height]), stud_bsdf)
                d.shape("disk", place @ base @ _translate([0, 0, height]) @ _scale(radius), stud_bsdf)
        top = 2 * plate[1] + height
        return float(np.linalg.norm([plate[0], top / 2, plate[2]])), top / 2
    if kind == "grille":  # parallel thin bars in a frame, sometimes crossed (a fence, a vent, a grid)
        width, height = size, size * rng.uniform(0.4, 1.2)
        bars = _budget(d, int(rng.integers(6, 41)))
        crossed = rng.uniform() < 0.35
        spacing = 2 * width / bars
        radius = spacing * rng.uniform(0.08, 0.35)
        bsdf = d.material(("diffuse", "roughconductor", "conductor", "roughplastic", "principled", "plastic"))
        lift = height * rng.uniform(0, 0.5) if rng.uniform() < 0.5 else 0.0
        for i in range(bars):
            x = -width + (i + 0.5) * spacing
            _cylinder_between(d, place, [x, lift, 0], [x, lift + 2 * height, 0], radius, bsdf)
        if crossed:
            rows = _budget(d, max(2, int(bars * height / width)))
            for j in range(rows):
                y = lift + (j + 0.5) * 2 * height / rows
                _cylinder_between(d, place, [-width, y, 2.2 * radius], [width, y, 2.2 * radius], radius, bsdf)
        if rng.uniform() < 0.6:   # a frame
            frame_bsdf = d.material(("diffuse", "roughplastic", "roughconductor", "principled"))
            t = max(radius * 2, width * 0.03)
            for centre, half in (([0, lift + t, 0], [width + t, t, 3 * t]), ([0, lift + 2 * height - t, 0], [width + t, t, 3 * t]),
                                 ([-width - t, lift + height, 0], [t, height, 3 * t]), ([width + t, lift + height, 0], [t, height, 3 * t])):
                d.shape("cube", place @ _translate(centre) @ _scale(half), frame_bsdf)
        return float(math.hypot(width, height)), lift + height
    if kind == "wires":   # thin cylinders, straight or sagging between two posts (cables, strings, lines)
        count = int(rng.integers(2, 13))
        segments = int(rng.integers(1, 9))
        count = max(1, min(count, _budget(d, count * (2 * segments)) // (2 * segments)))
        radius = size * _log_uniform(rng, 0.004, 0.03)
        bsdf = d.material(("diffuse", "roughconductor", "conductor", "roughplastic", "principled", "plastic"))
        posts = rng.uniform() < 0.5
        height = size * rng.uniform(0.4, 1.5)
        sag = rng.uniform(0, 0.35)
        for w in range(count):
            if posts:
                y = height * (0.3 + 0.7 * (w + 1) / count)
                a = np.array([-size, y, rng.normal(0, 0.05) * size])
                b = np.array([size, y + rng.normal(0, 0.05) * size, rng.normal(0, 0.05) * size])
            else:
                a = np.array([rng.uniform(-size, size), rng.uniform(0.05, 2) * size * 0.6, rng.uniform(-size, size)])
                b = np.array([rng.uniform(-size, size), rng.uniform(0.05, 2) * size * 0.6, rng.uniform(-size, size)])
            span = float(np.linalg.norm(b - a))
            points = [a + (b - a) * t - np.array([0, 4 * sag * span * t * (1 - t), 0])
                      for t in np.linspace(0, 1, segments + 1)]
            for i in range(segments):
                _cylinder_between(d, place, points[i], points[i + 1], radius, bsdf)
                if i:
                    d.shape("sphere", place @ _translate(points[i]) @ _scale(radius), bsdf)
        if posts:
            post_bsdf = d.material(("diffuse", "roughplastic", "roughconductor", "principled"))
            for x in (-size, size):
                _cylinder_between(d, place, [x, 0, 0], [x, height * 1.1, 0], max(3 * radius, size * 0.02), post_bsdf)
        return float(math.hypot(size, height)), height / 2
    if kind == "leaves":  # small rectangles and disks around a stem (a plant, a bush, litter)
        count = _budget(d, int(rng.integers(15, 121)))
        length = size * _log_uniform(rng, 0.04, 0.15)
        green = rng.uniform() < 0.6
        if green:
            colour = np.array([rng.uniform(0.03, 0.25), rng.uniform(0.15, 0.6), rng.uniform(0.0, 0.15)])
            bsdf_id = f"bsdf{len(d.bsdfs)}"
            leaf = _E("bsdf", {"type": "twosided"}, [_E("bsdf", {"type": "diffuse"}, [_rgb("reflectance", colour)])])
            if rng.uniform() < 0.3:   # translucent: some light through the leaf
                leaf = _E("bsdf", {"type": "blendbsdf"}, [_float("weight", rng.uniform(0.1, 0.4)),
                                                           leaf, _E("bsdf", {"type": "thindielectric"})])
                d.bsdf_kinds |= {"blendbsdf", "thindielectric"}
            leaf.attrs["id"] = bsdf_id
            d.bsdfs.append(leaf)
            d.bsdf_kinds.add("diffuse")
        else:
            bsdf_id = d.material(sheet=True)
        crown = np.array([size, size * rng.uniform(0.5, 0.9), size])
        centre = np.array([0, crown[1] + size * rng.uniform(0, 0.8), 0])
        if rng.uniform() < 0.6:
            stem = d.material(("diffuse", "roughplastic"), textured=False)
            _cylinder_between(d, place, [0, 0, 0], centre, size * rng.uniform(0.02, 0.06), stem)
        shape = str(rng.choice(["rectangle", "disk", "mixed"]))
        for _ in range(count):
            direction = rng.normal(size=3)
            position = centre + crown * _unit(direction) * rng.uniform(0, 1) ** (1 / 3)
            orient = _random_rotation(rng)
            kind_here = shape if shape != "mixed" else str(rng.choice(["rectangle", "disk"]))
            scale = [length, length * rng.uniform(0.25, 0.7), 1] if kind_here == "rectangle" else [length] * 3
            d.shape(kind_here, place @ _translate(position) @ orient @ _scale(scale), bsdf_id)
        top = centre[1] + crown[1]
        return float(math.hypot(size, top / 2)), top / 2
    raise AssertionError(kind)


def _object_count(rng) -> int:
    """1..MAX_OBJECTS: half uniform, half log-uniform (more scenes of a few objects)."""
    if rng.uniform() < 0.5:
        return int(rng.integers(1, MAX_OBJECTS + 1))
    return int(min(MAX_OBJECTS, math.floor(math.exp(rng.uniform(0, math.log(MAX_OBJECTS + 1))))))


# ================================================================================================
# Drawing one scene
# ================================================================================================

def _draw_once(rng, assets, variant: int, seed: int, attempt: int, gap_rooms: float = 0.0) -> RandomScene:
    d = _Draw(rng, assets)
    setting = str(rng.choice(SETTINGS, p=_SETTING_WEIGHTS))
    # from a stream of its own, so that a share of 0 (or a variant not chosen) draws as before
    through_gap = setting == "room" and gap_rooms > 0 and np.random.default_rng(
        stream_seed("random-gap", int(seed), int(variant), int(attempt))).uniform() < gap_rooms
    n = _object_count(rng)
    kinds = [k for k in OBJECT_KINDS if k != "mesh" or d.meshes]
    weights = np.array([_OBJECT_WEIGHTS[OBJECT_KINDS.index(k)] for k in kinds])
    drawn = [str(rng.choice(kinds, p=weights / weights.sum())) for _ in range(n)]
    # sizes: the bounding radius of each object; clusters are a little larger
    sizes = [_log_uniform(rng, 0.25, 1.1) if k in CLUSTERS else _log_uniform(rng, 0.12, 0.8) for k in drawn]
    if n > 12:   # many objects: smaller, so they fit a stage the camera can frame
        sizes = [s * math.sqrt(12 / n) for s in sizes]
    stage = 0.3 + 0.9 * math.sqrt(sum(s * s for s in sizes))
    floating = setting == "void"
    objects = []          # (kind, centre, bounding radius)
    for kind, size in zip(drawn, sizes):
        best, best_gap = None, -np.inf
        for _ in range(12):
            r = stage * math.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            xz = np.array([r * math.cos(phi), r * math.sin(phi)])
            y0 = rng.uniform(-0.5, 1.5) * stage if floating else (
                 rng.uniform(0.2, 1.5) * stage * 0.5 if rng.uniform() < 0.12 else 0.0)
            gap = min([np.hypot(*(xz - c[[0, 2]])) - 0.8 * (size + rad) for _, c, rad in objects] or [np.inf])
            if gap > best_gap:
                best, best_gap = (xz, y0), gap
            if gap > 0:
                break
        (x, z), y0 = best
        place = _translate([x, y0, z]) @ _rotation([0, 1, 0], rng.uniform(0, 360))
        if floating or (y0 > 0 and rng.uniform() < 0.5):
            place = place @ _translate([0, size, 0]) @ _random_rotation(rng) @ _translate([0, -size, 0])
        radius, centre_height = _object(d, kind, size, place)
        objects.append((kind, np.array([x, y0 + centre_height, z]), radius))

    centres = np.array([c for _, c, _ in objects])
    radii = np.array([r for _, _, r in objects])
    centre = centres.mean(0)
    bound = float(np.max(np.linalg.norm(centres - centre, axis=1) + radii))

    # --- camera ---------------------------------------------------------------------------------
    fov = rng.uniform(18, 85)
    half = math.radians(fov) / 2
    closeup = n > 1 and rng.uniform() < 1 / 6
    if closeup:   # one object and what is around it; never so close that one surface fills the frame
        i = int(rng.integers(n))
        target, frame_radius = objects[i][1], objects[i][2] * rng.uniform(1.3, 2.5)
        distance = frame_radius / math.sin(half) * _log_uniform(rng, 0.8, 1.2)
    else:         # the whole group, cropped a little up to framed with room around it
        target, frame_radius = centre + rng.normal(0, 0.15, 3) * bound, bound
        # a few objects are not cropped much: one object alone would fill the frame
        zoom = (0.5, 1.15) if n >= 4 else (0.8, 1.5) if n > 1 else (1.0, 2.2)
        distance = frame_radius / math.sin(half) * _log_uniform(rng, *zoom)
    elevation = {"ground": rng.uniform(3, 65), "backdrop": rng.uniform(3, 45), "room": rng.uniform(5, 45),
                 "void": rng.uniform(-35, 70)}[setting]
    azimuth = rng.uniform(0, 360)
    e, a = math.radians(elevation), math.radians(azimuth)
    direction = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
    origin = target + distance * direction
    if setting != "void" and origin[1] < 0.05:
        origin[1] = rng.uniform(0.05, 0.3)
    for _ in range(8):    # never inside an object
        inside = [np.linalg.norm(origin - c) < 1.05 * r for _, c, r in objects]
        if not any(inside):
            break
        origin = target + (origin - target) * 1.3
    view = _unit(target - origin)
    distance = float(np.linalg.norm(target - origin))
    sensor_children = [_float("fov", fov), _string("fov_axis", "x"),
                       _E("transform", {"name": "to_world"}, [_E("lookat", {"origin": _vec(origin), "target": _vec(target),
                                                                             "up": "0, 1, 0"})])]
    dof = rng.uniform() < 0.25
    camera = {"fov": round(fov, 3), "distance": round(distance, 3), "closeup": bool(closeup), "dof": bool(dof)}
    if dof:
        focus_point = objects[int(rng.integers(n))][1] if rng.uniform() < 0.7 else target
        focus = max(0.05, float(np.dot(focus_point - origin, view)))
        aperture = focus * math.tan(half) * _log_uniform(rng, 0.01, 0.12)
        sensor_children += [_float("focus_distance", focus), _float("aperture_radius", aperture)]
        camera.update(focus_distance=round(focus, 3), aperture_radius=round(aperture, 5))
    sensor_children += [
        _E("sampler", {"type": "independent"}, [_E("integer", {"name": "sample_count", "value": "16"})]),
        _E("film", {"type": "hdrfilm"}, [_E("integer", {"name": "width", "value": str(FILM_SIZE[0])}),
                                         _E("integer", {"name": "height", "value": str(FILM_SIZE[1])}),
                                         _E("rfilter", {"type": "box"}), _string("pixel_format", "rgb")])]
    sensor = _E("sensor", {"type": "thinlens" if dof else "perspective"}, sensor_children)

    # --- the setting: ground, backdrop, room or nothing -----------------------------------------
    horizontal = _unit([view[0], 0, view[2]]) if abs(view[1]) < 0.999 else np.array([0, 0, -1.0])
    env_seen = True
    ground_kinds = ("diffuse", "roughplastic", "plastic", "principled", "roughconductor", "conductor", "blendbsdf")
    ground_weights = (0.45, 0.15, 0.05, 0.15, 0.08, 0.04, 0.08)
    if setting in ("ground", "backdrop"):
        size = max(50.0, 3 * distance)
        d.shape("rectangle", _rotation([1, 0, 0], -90) @ _scale(size), d.material(ground_kinds, ground_weights),
                setting=True)
        top_angle = math.asin(np.clip(view[1], -1, 1)) + half      # the frame's top edge (square film)
        env_seen = top_angle > math.atan2(-origin[1], size)
    if setting == "backdrop":
        behind = bound * rng.uniform(1.1, 3.0)
        wall_distance = float(np.dot(centre - origin, horizontal)) + behind
        wall_centre_xz = origin + horizontal * wall_distance
        reach = wall_distance / max(math.cos(half), 0.1)
        width = reach * math.tan(half) * 1.6 + bound
        top = origin[1] + reach * math.tan(max(math.asin(np.clip(view[1], -1, 1)) + half, 0.0)) * 1.3 + bound
        wall = (_translate([wall_centre_xz[0], top / 2, wall_centre_xz[2]])
                @ _align_z(-horizontal) @ _scale([width, top / 2, 1]))
        d.shape("rectangle", wall, d.material(ground_kinds, ground_weights), setting=True)
        env_seen = False
    room = None
    gap = None
    if setting == "room":
        # a box around the objects and the camera; the wall behind the camera is open half the time
        low = np.minimum(centres.min(0) - radii.max(), origin) - rng.uniform(0.3, 2.0, 3)
        high = np.maximum(centres.max(0) + radii.max(), origin) + rng.uniform(0.3, 2.0, 3)
        low[1], high[1] = 0.0, max(high[1], origin[1] + rng.uniform(0.3, 1.5), rng.uniform(2.0, 3.5))
        room = (low, high)
        mid, ext = (low + high) / 2, (high - low) / 2
        open_wall = None
        if rng.uniform() < 0.5:   # the wall the camera has its back to
            back = -view
            open_wall = int(np.argmax(np.abs(back * [1, 0, 1])))
            open_sign = float(np.sign(back[open_wall]))
        if through_gap:   # every wall closed, one with an opening
            open_wall = None
            gap = _gap_opening(rng, low, high)
        wall_bsdf = d.material(ground_kinds, ground_weights)
        floor_bsdf = d.material(ground_kinds, ground_weights) if rng.uniform() < 0.7 else wall_bsdf
        walls = [(1, -1, floor_bsdf), (1, 1, wall_bsdf), (0, -1, wall_bsdf), (0, 1, wall_bsdf),
                 (2, -1, wall_bsdf), (2, 1, wall_bsdf)]
        for axis, sign, bsdf in walls:
            if axis == open_wall and sign == open_sign:
                continue
            normal = np.zeros(3)
            normal[axis] = -sign            # facing into the room
            plane = mid[axis] + sign * ext[axis]
            pieces = [(low, high)]
            if gap is not None and (axis, sign) == (gap["axis"], gap["sign"]):
                pieces = _around_opening(low, high, gap["low"], gap["high"], axis)
            orient = _align_z(normal)
            local_x, local_y = orient[:3, 0], orient[:3, 1]
            others = [i for i in range(3) if i != axis]
            for piece_low, piece_high in pieces:
                position, half_size = (piece_low + piece_high) / 2, (piece_high - piece_low) / 2
                position[axis] = plane
                # the rectangle's local x/y half sizes: the piece's extents along the two other axes
                sx = float(sum(abs(local_x[i]) * half_size[i] for i in others))
                sy = float(sum(abs(local_y[i]) * half_size[i] for i in others))
                d.shape("rectangle", _translate(position) @ orient @ _scale([sx, sy, 1]), bsdf, setting=True)
        env_seen = False
        room_open = open_wall is not None or gap is not None

    # --- lights ---------------------------------------------------------------------------------
    sky_open = setting != "room" or room_open
    sky = "none"
    if gap is not None:   # the only light: the sky outside the opening
        sky = str(rng.choice(["envmap", "sunsky", "directional", "constant"], p=[0.35, 0.3, 0.25, 0.1]))
        d.lights.add("through_gap")
    elif sky_open:
        sky = str(rng.choice(["envmap", "sunsky", "directional", "constant", "none"],
                             p=[0.42, 0.2, 0.1, 0.1, 0.18] if setting != "void" else [0.5, 0.2, 0.05, 0.15, 0.1]))
    if sky == "envmap" and not d.envmaps:   # assets without environment maps
        sky = "sunsky"
    strength = lambda: _log_uniform(rng, 0.4, 2.5)   # noqa: E731  (irradiance at the objects)
    if sky == "envmap":
        path = str(rng.choice(d.envmaps))
        rotation = _rotation([0, 1, 0], rng.uniform(0, 360))
        if rng.uniform() < 0.15:
            rotation = rotation @ _rotation([1, 0, 0], rng.uniform(-20, 20))
        scale = strength() / max(_envmap_irradiance(path), 1e-6)
        d.emitters.append(_E("emitter", {"type": "envmap"}, [
            _string("filename", d.asset_path(path)), _float("scale", scale, strength=True), _matrix(rotation)]))
        d.lights |= {"envmap", "envmap_seen" if env_seen else "envmap_hidden"}
    elif sky == "sunsky":
        sun_elevation = math.radians(rng.uniform(4, 80))
        sun_azimuth = rng.uniform(0, 2 * np.pi)
        if gap is not None and rng.uniform() < 0.7:
            sun_elevation, sun_azimuth = _sun_through(rng, gap)
        sun = [math.cos(sun_elevation) * math.sin(sun_azimuth), math.sin(sun_elevation),
               math.cos(sun_elevation) * math.cos(sun_azimuth)]
        s = strength() / 2.0          # sunsky gives an irradiance of about 2 at scale 1
        d.emitters.append(_E("emitter", {"type": "sunsky"}, [
            _E("vector", {"name": "sun_direction", "value": _vec(sun)}),
            _float("turbidity", rng.uniform(2, 8)), _float("albedo", rng.uniform(0.1, 0.5)),
            _float("sun_scale", s * _log_uniform(rng, 0.3, 1.5), strength=True),
            _float("sky_scale", s * _log_uniform(rng, 0.5, 2.0), strength=True)]))
        d.lights.add("sunsky")
    elif sky == "directional":   # a sun and a constant sky
        sun_elevation = math.radians(rng.uniform(8, 80))
        sun_azimuth = rng.uniform(0, 2 * np.pi)
        if gap is not None and rng.uniform() < 0.7:
            sun_elevation, sun_azimuth = _sun_through(rng, gap)
        towards = [-math.cos(sun_elevation) * math.sin(sun_azimuth), -math.sin(sun_elevation),
                   -math.cos(sun_elevation) * math.cos(sun_azimuth)]
        tint = np.array([1.0, rng.uniform(0.8, 1.0), rng.uniform(0.6, 1.0)])
        d.emitters.append(_E("emitter", {"type": "directional"}, [
            _E("vector", {"name": "direction", "value": _vec(towards)}),
            _rgb("irradiance", tint * strength(), strength=True)]))
        sky_colour = np.array([rng.uniform(0.4, 0.8), rng.uniform(0.6, 0.9), 1.0]) * strength() * rng.uniform(0.05, 0.4) / np.pi
        d.emitters.append(_E("emitter", {"type": "constant"}, [_rgb("radiance", sky_colour, strength=True)]))
        d.lights |= {"directional", "constant"}
    elif sky == "constant":
        d.emitters.append(_E("emitter", {"type": "constant"}, [
            _rgb("radiance", _albedo(rng) * 0.5 + 0.5 * strength() / np.pi, strength=True)]))
        d.lights.add("constant")

    local = int(rng.choice([0, 1, 2, 3, 4], p=[0.3, 0.35, 0.2, 0.1, 0.05]))
    if sky == "none" or setting == "room":
        local = max(local, 1)
    if gap is not None:
        local = 0
    centre_light = centre.copy()
    for i in range(local):
        kind = str(rng.choice(["area", "spot", "point"], p=[0.65, 0.22, 0.13]))
        power = strength() * (1.0 if i == 0 else _log_uniform(rng, 0.1, 1.0))
        seen = kind == "area" and rng.uniform() < 0.3
        if seen:    # in the frame, behind or among the objects
            u, v = rng.uniform(-0.8, 0.8, 2) * math.tan(half)
            right = _unit(np.cross(view, [0, 1, 0])) if abs(view[1]) < 0.999 else np.array([1.0, 0, 0])
            up = np.cross(right, view)
            ray = _unit(view + u * right + v * up)
            position = origin + ray * distance * rng.uniform(0.7, 2.0)
        else:       # around and above the objects
            le = math.radians(rng.uniform(15, 85))
            la = rng.uniform(0, 2 * np.pi)
            reach = bound * _log_uniform(rng, 1.2, 4.0) + 0.3
            position = centre_light + reach * np.array([math.cos(le) * math.sin(la), math.sin(le), math.cos(le) * math.cos(la)])
        if room is not None:
            position = np.clip(position, room[0] + 0.05, room[1] - 0.05)
        elif setting != "void":
            position[1] = max(position[1], 0.05)
        lit = objects[int(rng.integers(n))][1] if rng.uniform() < 0.4 else centre_light
        reach = max(float(np.linalg.norm(position - lit)), 0.1)
        colour = _light_colour(rng)
        if kind == "area":
            shape = str(rng.choice(["rectangle", "disk", "sphere"]))
            radius = _log_uniform(rng, 0.004, 3.0) if not seen else _log_uniform(rng, 0.004, 0.5)
            if room is not None:
                radius = min(radius, float(np.min(room[1] - room[0])) / 3)
            # not through the objects or the camera, and not between the camera and what it looks at
            clearance = min([float(np.linalg.norm(position - c)) - r for _, c, r in objects]
                            + [float(np.linalg.norm(position - origin))])
            radius = min(radius, max(clearance * (0.7 if shape == "sphere" else 1.5), 0.002))
            if not seen:
                t = np.clip(np.dot(position - origin, view), 0, distance)
                radius = min(radius, max(0.5 * float(np.linalg.norm(origin + t * view - position)), 0.002))
            facing = _unit((origin + lit) / 2 - position) if seen else _unit(lit - position)
            if shape == "sphere":
                area = np.pi * radius ** 2
                matrix = _translate(position) @ _scale(radius)
            else:
                aspect = rng.uniform(0.3, 1.0) if shape == "rectangle" else 1.0
                area = 4 * radius * radius * aspect if shape == "rectangle" else np.pi * radius ** 2
                matrix = _translate(position) @ _align_z(facing) @ _scale([radius, radius * aspect, 1])
            radiance = colour * power * reach ** 2 / area
            d.shape(shape, matrix, None, emitter=_E("emitter", {"type": "area"}, [_rgb("radiance", radiance, strength=True)]))
            d.lights.add("area")
            if radius < 0.02:
                d.lights.add("area_tiny")
            if radius > 1.0:
                d.lights.add("area_large")
            if seen:
                d.lights.add("area_seen")
        elif kind == "spot":
            cutoff = rng.uniform(8, 60)
            d.emitters.append(_E("emitter", {"type": "spot"}, [
                _E("transform", {"name": "to_world"}, [_E("lookat", {"origin": _vec(position), "target": _vec(lit), "up": _vec(_up_for(lit - position))})]),
                _float("cutoff_angle", cutoff), _float("beam_width", cutoff * rng.uniform(0.4, 0.95)),
                _rgb("intensity", colour * power * reach ** 2, strength=True)]))
            d.lights.add("spot")
        else:
            d.emitters.append(_E("emitter", {"type": "point"}, [
                _E("point", {"name": "position", "value": _vec(position)}),
                _rgb("intensity", colour * power * reach ** 2, strength=True)]))
            d.lights.add("point")

    if gap is None and len(objects) < MAX_OBJECTS and rng.uniform() < 0.15:
        _emitter_behind_glass(d, origin, view, half, distance, strength())
        objects.append(("glass", None, 0.0))

    # the XML: sensor, materials, shapes, emitters
    info = {"setting": setting, "object_count": len(objects),
            "objects": sorted({k for k, _, _ in objects}), "bsdfs": sorted(d.bsdf_kinds),
            "textures": sorted(d.texture_kinds), "lights": sorted(d.lights), "camera": camera,
            "shapes": len(d.shapes), "attempt": attempt}
    if gap is not None:   # only then: every other variant's XML text stays what it was
        info["gap"] = {"kind": gap["kind"], "low": [round(float(x), 4) for x in gap["low"]],
                       "high": [round(float(x), 4) for x in gap["high"]]}
    body = [sensor] + d.bsdfs + d.shapes + d.emitters
    return RandomScene(variant, seed, body, d.textures, info)


def _gap_opening(rng, low, high) -> dict:
    """The opening of a room lit through a gap (GAP_KINDS): {"kind", "axis", "sign" (the wall: the
    room's face at low or high along axis), "low", "high" (the opening's corners, 3-vectors whose
    axis coordinate is the wall's)}. Doors stand on the floor, windows and skylights keep 10 cm
    from their wall's edges."""
    kind = str(rng.choice(GAP_KINDS, p=_GAP_WEIGHTS))
    if kind == "skylight":
        axis, sign, across = 1, 1, (0, 2)
    else:
        axis = int(rng.choice([0, 2]))
        sign, across = int(rng.choice([-1, 1])), (2 if axis == 0 else 0, 1)
    size = high - low
    extent = np.zeros(3)
    if kind == "door":      # ajar: a tall slit
        extent[across[0]] = _log_uniform(rng, 0.03, 0.3)
        extent[1] = min(rng.uniform(1.8, 2.2), size[1] - 0.1)
    elif kind == "window":
        extent[across[0]] = rng.uniform(0.2, 1.2)
        extent[1] = rng.uniform(0.2, 1.0)
    else:
        extent[0], extent[2] = _log_uniform(rng, 0.1, 0.8), _log_uniform(rng, 0.1, 0.8)
    corner = low.copy()
    for i in across:
        extent[i] = min(extent[i], size[i] - 0.2)
        corner[i] = rng.uniform(low[i] + 0.1, high[i] - 0.1 - extent[i])
    if kind == "door":
        corner[1] = low[1]
    elif kind == "window":
        corner[1] = rng.uniform(low[1] + min(0.4, size[1] - 0.1 - extent[1]), high[1] - 0.1 - extent[1])
    corner[axis] = low[axis] if sign < 0 else high[axis]
    opening_high = corner + extent
    opening_high[axis] = corner[axis]
    return {"kind": kind, "axis": axis, "sign": sign, "low": corner, "high": opening_high}


def _around_opening(low, high, opening_low, opening_high, axis) -> list[tuple[np.ndarray, np.ndarray]]:
    """A wall (the room's face along `axis`, spanning low..high on the two other axes) less an
    opening: up to four boxes (low, high corners) around it, the strips left and right of it over
    the whole wall, below and above it between them."""
    i, j = [k for k in range(3) if k != axis]
    pieces = []
    for a, b in ((low[i], opening_low[i]), (opening_high[i], high[i])):   # left and right
        piece_low, piece_high = low.copy(), high.copy()
        piece_low[i], piece_high[i] = a, b
        pieces.append((piece_low, piece_high))
    for a, b in ((low[j], opening_low[j]), (opening_high[j], high[j])):   # below and above
        piece_low, piece_high = low.copy(), high.copy()
        piece_low[i], piece_high[i] = opening_low[i], opening_high[i]
        piece_low[j], piece_high[j] = a, b
        pieces.append((piece_low, piece_high))
    return [(a, b) for a, b in pieces if min(b[i] - a[i], b[j] - a[j]) > 1e-6]


def _sun_through(rng, gap) -> tuple[float, float]:
    """A sun (elevation, azimuth in radians; towards the sun [cos e sin a, sin e, cos e cos a]) that
    shines in through the opening: outside the wall, within 50 degrees of its normal in azimuth."""
    if gap["axis"] == 1:   # a skylight: a high sun
        return math.radians(rng.uniform(45, 88)), rng.uniform(0, 2 * np.pi)
    outward = np.zeros(3)
    outward[gap["axis"]] = gap["sign"]
    azimuth = math.atan2(outward[0], outward[2]) + math.radians(rng.uniform(-50, 50))
    return math.radians(rng.uniform(8, 60)), azimuth


def _up_for(direction):
    return [0, 0, 1] if abs(_unit(direction)[1]) > 0.99 else [0, 1, 0]


def _light_colour(rng) -> np.ndarray:
    """White most of the time, else a warm or cool tint or a saturated colour (luminance ~1)."""
    roll = rng.uniform()
    if roll < 0.55:
        colour = np.ones(3)
    elif roll < 0.85:
        t = rng.uniform(-1, 1)   # warm (t > 0) to cool
        colour = np.array([1 + 0.3 * t, 1.0, 1 - 0.4 * t])
    else:
        colour = np.maximum(_albedo(rng), 0.05)
    return colour / float(colour @ np.array([0.2126, 0.7152, 0.0722]))


def _emitter_behind_glass(d: _Draw, origin, view, half, distance, power):
    """A small emitter in view with a glass object (or pane) between it and the camera."""
    rng = d.rng
    u, v = rng.uniform(-0.5, 0.5, 2) * math.tan(half)
    right = _unit(np.cross(view, [0, 1, 0])) if abs(view[1]) < 0.999 else np.array([1.0, 0, 0])
    up = np.cross(right, view)
    ray = _unit(view + u * right + v * up)
    glass_at = origin + ray * distance * rng.uniform(0.35, 0.8)
    glass_size = distance * math.tan(half) * rng.uniform(0.06, 0.25)
    light_at = glass_at + ray * glass_size * rng.uniform(1.5, 6)
    kind = str(rng.choice(["sphere", "cube", "pane", "mesh"] if d.meshes else ["sphere", "cube", "pane"]))
    glass = str(rng.choice(["dielectric", "roughdielectric", "thindielectric"], p=[0.55, 0.25, 0.2]))
    if kind == "pane":
        bsdf = d.material(("thindielectric",), (1.0,), sheet=True)
        d.shape("rectangle", _translate(glass_at) @ _align_z(-ray) @ _scale([glass_size, glass_size, 1]), bsdf)
    else:
        bsdf = d.material((glass if glass != "thindielectric" else "dielectric",), (1.0,))
        if kind == "sphere":
            d.shape("sphere", _translate(glass_at) @ _scale(glass_size), bsdf)
        elif kind == "cube":
            d.shape("cube", _translate(glass_at) @ _random_rotation(rng) @ _scale(glass_size * 0.7), bsdf)
        else:
            path = str(rng.choice(d.meshes))
            low, high, _ = _mesh_info(path)
            s = 2 * glass_size / float(np.max(high - low))
            d.shape("ply", _translate(glass_at) @ _random_rotation(rng) @ _scale(s) @ _translate(-(low + high) / 2),
                    bsdf, extra=[_string("filename", d.asset_path(path))])
    radius = glass_size * _log_uniform(rng, 0.05, 0.5)
    colour = _light_colour(rng)
    radiance = colour * power * _log_uniform(rng, 2, 50) / (np.pi * radius ** 2) * (distance * 0.3) ** 2
    shape = str(rng.choice(["sphere", "disk"]))
    matrix = (_translate(light_at) @ _scale(radius) if shape == "sphere"
              else _translate(light_at) @ _align_z(-ray) @ _scale(radius))
    d.shape(shape, matrix, None, emitter=_E("emitter", {"type": "area"}, [_rgb("radiance", radiance, strength=True)]))
    d.lights |= {"behind_glass", "area"}


# ================================================================================================
# Drawing, checking, writing
# ================================================================================================

def _rng(variant: int, seed: int):
    return np.random.default_rng(stream_seed("random-scene", int(seed), int(variant)))


def family(rng, assets) -> RandomScene:
    """The family's entry in scenes.FAMILIES: one draw from `rng` (variant and seed unknown: -1).
    scenes.load renders the family from XML files (scene_file), not through this function."""
    return _draw_once(rng, assets, -1, -1, 0)


def draw(variant: int, seed: int = 0, assets=None, gap_rooms: float = 0.0) -> RandomScene:
    """The first draw of a variant, without rendering (NumPy only; Mitsuba reads an envmap's
    mean once). `assets`: a scenes.Assets (meshes, envmaps, textures, directory); None: none.
    `gap_rooms`: the share of room settings lit through a gap (module docstring)."""
    return _draw_once(_rng(variant, seed), assets, int(variant), int(seed), 0, gap_rooms)


def preview_statistics(image: np.ndarray) -> dict:
    """What the check looks at in a preview (H x W x 3 radiance): its 90th percentile of
    luminance, the share of pixels brighter than 2% of it (lit), and whether all are finite."""
    finite = bool(np.isfinite(image).all())
    luminance = np.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0) @ np.array([0.2126, 0.7152, 0.0722])
    p90 = float(np.percentile(luminance, 90))
    lit = float(np.mean(luminance > 0.02 * p90)) if p90 > 0 else 0.0
    return {"p90": p90, "lit": lit, "finite": finite}


def acceptable(stats: dict) -> bool:
    """Whether a preview passes: finite, its 90th percentile above 0, at least 35% of its pixels
    lit, and (where measured) objects in at least MIN_OBJECT_COVERAGE of the frame."""
    return (stats["finite"] and stats["p90"] > 0 and stats["lit"] >= 0.35
            and stats.get("objects", 1.0) >= MIN_OBJECT_COVERAGE)


def object_coverage(scene, sensor, n: int = 48) -> float:
    """The share of an n x n grid of camera rays (through the lens centre) whose first hit is one
    of the objects: not the ground, a backdrop or room wall (ids "setting..."), nor an emitter."""
    mi = mitsuba()
    import drjit as dr   # here, not at the top: drjit may load only after backend.mitsuba() set LLVM 19

    index = dr.arange(mi.UInt32, n * n)
    position = mi.Point2f((mi.Float(index % n) + 0.5) / n, (mi.Float(index // n) + 0.5) / n)
    rays, _ = sensor.sample_ray(0.0, 0.5, position, mi.Point2f(0.5, 0.5))
    hit = scene.ray_intersect(rays)
    other = ~hit.is_valid()
    for shape in scene.shapes():
        if shape.id().startswith("setting") or shape.is_emitter():
            other |= hit.shape == mi.ShapePtr(shape)
    return float(np.mean(np.array(~other, dtype=bool)))


def _preview(scene: RandomScene, texture_dir: str, assets_dir: str | None) -> dict:
    """Render the scene's preview (PREVIEW_SIZE at PREVIEW_SPP, PREVIEW_SPP_THROUGH_GAP for a room lit
    through a gap; the split integrator) and its statistics."""
    spp = PREVIEW_SPP_THROUGH_GAP if scene.info.get("gap") else PREVIEW_SPP
    mi = mitsuba()
    _write_textures(scene, texture_dir)
    text = scene.xml(assets=os.path.abspath(assets_dir or "."), textures=os.path.abspath(texture_dir))
    try:
        loaded = mi.load_string(text)
    except Exception as e:
        raise RenderError(f"random scene variant {scene.variant} (seed {scene.seed}): Mitsuba refused it "
                          f"({str(e).strip().splitlines()[-1]})") from e
    width, height = PREVIEW_SIZE
    params = mi.traverse(loaded.sensors()[0])
    # the sensor and integrator of render.render_layers (render.make_sensor), so the kernel is its
    sensor = {"type": "thinlens" if "aperture_radius" in params else "perspective",
              "fov": float(np.array(params["x_fov"]).ravel()[0]), "fov_axis": "x",
              "to_world": mi.ScalarTransform4f(np.array(params["to_world"].matrix, dtype=np.float64).reshape(4, 4)),
              "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
                       "pixel_format": "rgb", "component_format": "float32"},
              "sampler": {"type": "independent", "sample_count": spp},
              "near_clip": float(params["near_clip"]), "far_clip": float(params["far_clip"])}
    if "aperture_radius" in params:
        sensor["aperture_radius"] = float(np.array(params["aperture_radius"]).ravel()[0])
        sensor["focus_distance"] = float(np.array(params["focus_distance"]).ravel()[0])
    integrator = mi.load_dict({"type": "kpcn_split_path", "max_depth": -1, "moments": False})
    image = np.array(mi.render(loaded, sensor=mi.load_dict(sensor), integrator=integrator,
                               spp=spp, seed=stream_seed("random-preview", scene.seed, scene.variant)),
                     dtype=np.float64)
    blocks = image[: height // 2 * 2, : width // 2 * 2].reshape(height // 2, 2, width // 2, 2, -1).mean(axis=(1, 3))
    stats = preview_statistics(blocks[..., :3])
    stats["background"] = float(np.mean(image[..., -1] <= 0))    # depth 0: the camera ray left the scene
    stats["objects"] = object_coverage(loaded, loaded.sensors()[0])
    return stats


def generate(variant: int, seed: int = 0, assets=None, texture_dir: str | None = None,
             check: bool = True, gap_rooms: float = 0.0) -> RandomScene:
    """A variant checked by preview: draws from the variant's stream until a preview passes
    (`preview_statistics`: finite, the 90th percentile above 0, at least 35% of the pixels above
    2% of it), at most MAX_ATTEMPTS times (else the draw that lit most pixels), then scales its
    emitters so the 90th percentile is near a target between 0.3 and 1.2 (in steps of 2^(1/4)).
    texture_dir: where the previews' bitmaps go (default: a temporary folder). check=False: draw()."""
    if not check:
        return draw(variant, seed, assets, gap_rooms)
    rng = _rng(variant, seed)        # attempt 0 is draw(variant, seed)
    target = 0.6 * 2 ** np.random.default_rng(stream_seed("random-exposure", int(seed), int(variant))).uniform(-1, 1)
    owned = texture_dir is None
    texture_dir = texture_dir or tempfile.mkdtemp(prefix="kpcn-random-textures-")
    best = None
    try:
        for attempt in range(MAX_ATTEMPTS):
            scene = _draw_once(rng, assets, int(variant), int(seed), attempt, gap_rooms)
            stats = _preview(scene, texture_dir, getattr(assets, "directory", None))
            if best is None or stats["lit"] > best[1]["lit"]:
                best = (scene, stats)
            if acceptable(stats):
                break
        scene, stats = best
        if stats["p90"] > 0 and np.isfinite(stats["p90"]):
            steps = round(math.log2(target / stats["p90"]) / _EXPOSURE_STEP)
            scene.light_scale = float(2.0 ** (steps * _EXPOSURE_STEP))
        scene.info["preview"] = {"lit": round(stats["lit"], 3), "background": round(stats["background"], 3),
                                 "objects": round(stats["objects"], 3), "accepted": acceptable(stats)}
        return scene
    finally:
        if owned:
            for name in os.listdir(texture_dir):
                os.remove(os.path.join(texture_dir, name))
            os.rmdir(texture_dir)


def _write_textures(scene: RandomScene, texture_dir: str) -> None:
    """The scene's drawn bitmaps as PNG files (named by their content: existing ones are kept)."""
    mi = mitsuba()
    os.makedirs(texture_dir, exist_ok=True)
    for name, recipe in scene.textures.items():
        path = os.path.join(texture_dir, name)
        if os.path.exists(path):
            continue
        with atomic_output(path, ".png") as tmp:      # Mitsuba picks the format by the extension
            mi.Bitmap(np.ascontiguousarray(pattern(*recipe))).write(tmp)


def _relative(path: str, start: str) -> str:
    """`path` relative to the folder `start` when both share more than the root, else absolute."""
    path, start = os.path.abspath(path), os.path.abspath(start)
    if os.path.commonpath([path, start]) in (os.path.sep, ""):
        return path
    return os.path.relpath(path, start).replace(os.sep, "/")


def _assets_default(path: str, assets_dir: str | None) -> str:
    """The value of $assets for an XML file at `path`: the assets folder relative to the file's folder
    (absolute when they share only the root; the file's own folder when there are no assets)."""
    folder = os.path.dirname(os.path.abspath(path))
    return _relative(assets_dir or folder, folder)


def write(scene: RandomScene, path: str, assets_dir: str | None) -> str:
    """Write the scene as the XML file `path`, its bitmaps into `textures/` beside it; asset paths
    are relative to the file's folder (_assets_default). Returns path."""
    _write_textures(scene, os.path.join(os.path.dirname(os.path.abspath(path)), "textures"))
    write_text_atomic(path, scene.xml(assets=_assets_default(path, assets_dir), textures="textures"))
    return path


_ASSETS_DEFAULT = re.compile(r'<default name="assets" value=("[^"]*"|\'[^\']*\')/>')


def repoint_assets(path: str, assets_dir: str | None) -> None:
    """Rewrite the $assets default of a written XML file (write) when it no longer reaches `assets_dir`:
    a dataset folder moved or copied to another depth keeps its files, whose relative asset paths
    then miss (Mitsuba: "I/O error while attempting to open file"). Nothing else in the file changes."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    wanted = f'<default name="assets" value={quoteattr(_assets_default(path, assets_dir))}/>'
    found = _ASSETS_DEFAULT.search(text)
    if found is None:
        raise RenderError(f"{path}: no $assets default (not a file renderer/random_scenes.py wrote)")
    if found.group(0) != wanted:
        write_text_atomic(path, text[:found.start()] + wanted + text[found.end():])


def scene_file(variant: int, seed: int, assets, path: str, reuse: bool = True, gap_rooms: float = 0.0) -> str:
    """The XML file of a variant at `path`: kept when it exists and `reuse` (a dataset renders
    what it wrote), else generated (checked by preview) and written. Returns path."""
    if reuse and os.path.isfile(path):
        repoint_assets(path, getattr(assets, "directory", None))
        return path
    scene = generate(variant, seed, assets, gap_rooms=gap_rooms)       # previews in a temporary folder: no bitmaps of rejected draws
    return write(scene, path, getattr(assets, "directory", None))
