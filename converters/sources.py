"""One render of another renderer as the six layers of a buffer file (docs/format.md §1, §9).

Each reader returns {"default", "diffuse", "specular", "albedo", "normal": H x W x 3,
"depth": H x W x 1} float32 for one render; convert.combine_renders makes the buffer file of K of
them. What each renderer writes, and how it becomes these layers:

- Blender Cycles (2.8 and later), a multilayer OpenEXR of the render result: channels
  `<view layer>.<pass>.<channel>`. diffuse = (DiffDir + DiffInd) x DiffCol, per render;
  specular = Combined - diffuse, so glossy, transmission, subsurface, volume, emission and the
  environment all count as specular; albedo: `Denoising Albedo` clipped to [0, 1] when present,
  else DiffCol; normal: `Denoising Normal` (camera space, as it is), else Normal (world space);
  depth: `Denoising Depth`, else Depth (Z). Blender 2.8 to 4.4 write the short pass names
  (DiffDir, ...) in one part; Blender 5 writes the full names ("Diffuse Direct", ...), one part
  per pass: both are read.
  Why clipped: Cycles' Denoising Albedo is not a reflectance. Past a mirror-like surface it adds
  what the path reaches, light sources and the background included (the sky's albedo is the
  background colour; up to 96 measured in a light's highlight on a gold sphere), and eq. 4 then
  multiplies the network's smoothed diffuse by it: halos around every highlight. Measured with
  the shipped model on four real Cycles frames (Blender 5.0.1, 4 renders x 4 spp, 64x64 to
  256x256; README "Denoise your own render"): clipped to [0, 1] beats both the raw albedo (by
  1.2x to 2,000x) and DiffCol (by 1.05x to 1.2x) on every one, and equals dividing by the largest
  channel. Denoising Normal is taken in Cycles' camera space: the network sees only its gradients,
  and world space measured the same within 2% at 256x256 (from 10% better to 8% worse, no
  sign kept, on 64x64 and 128x128 frames).
- Mitsuba 3's `aov` integrator with a nested integrator for the beauty: the film's R, G, B and
  the AOVs by the names of its `aovs` string (`albedo:albedo`, `nn:sh_normal`, `dd.y:depth`;
  depth as `<name>.T`, or `<name>` in older versions). The aov integrator has no diffuse/specular
  split: the whole beauty goes to one component (split_missing), by default the specular one.
  Measured with the shipped model on the 13 test frames at 16 spp (geometric mean relMSE): the
  true split 0.0016, all specular 0.0035, all diffuse 0.31, the noisy input 0.016. All-diffuse
  divides emitters, the background and mirrors (albedo ~0) by the albedo offset, which the diffuse
  network never saw; the log transform of the specular route takes any radiance.
- Any renderer, through a channel map (JSON): for each layer the channels that hold it, or a list
  of channel lists that are added (a diffuse of two passes); see channel_map_layers.
- One render as Open Image Denoise takes it (read_plain): a beauty with its albedo and normal,
  and a depth if there is one, each `FILE` or `FILE:LAYER` (one multilayer EXR, or one file each).
  No split: the beauty goes to split_missing (specular by default, as for the aov integrator);
  the albedo is clipped to [0, 1] (a Cycles Denoising Albedo may be given); without a depth the
  depth layer is 0 (every ray a miss: no depth gradients).

A ray that leaves the scene has depth 0 in the format: depths of 1e9 or more (Cycles writes 1e10)
and non-finite ones become 0.
"""

from __future__ import annotations

import json
import os
import warnings

import numpy as np

from initialize import UsageError
from kpcnlib.errors import BufferFileError, NonFiniteInputWarning
from kpcnlib.exr import read_exr_channels

LAYERS = ("default", "diffuse", "specular", "albedo", "normal", "depth")
DEPTH_MISS = 1e9   # a depth at least this large is a miss (Cycles: 1e10 for the background)
SPLIT_MISSING = ("diffuse", "specular")

# The one-render form (read_plain): what a render holds where no other source fits.
PLAIN_HINT = ("a single render with albedo and normal (what Open Image Denoise takes): python -m converters.convert "
              "--beauty=B.exr --albedo=A.exr --normal=N.exr [--depth=D.exr] --output=OUT.exr "
              "(README 'Denoise your own render')")
PLAIN_CHANNELS = {"beauty": ("RGB",), "albedo": ("RGB",), "normal": ("XYZ", "RGB"), "depth": ("Z", "Y", "R", "T", "V")}

# Cycles pass -> its names (Blender 2.8-3.x, then Blender 4.x) and channels.
CYCLES_PASSES = {
    "Combined": (("Combined",), "RGB"),
    "DiffDir": (("DiffDir", "Diffuse Direct"), "RGB"),
    "DiffInd": (("DiffInd", "Diffuse Indirect"), "RGB"),
    "DiffCol": (("DiffCol", "Diffuse Color"), "RGB"),
    "Normal": (("Normal",), "XYZ"),
    "Depth": (("Depth", "Z"), "Z"),
    "Denoising Albedo": (("Denoising Albedo",), "RGB"),
    "Denoising Normal": (("Denoising Normal",), "XYZ"),
    "Denoising Depth": (("Denoising Depth",), "Z"),
}
# What a missing pass needs in Blender (View Layer Properties > Passes).
CYCLES_ENABLE = {
    "Combined": "Data > Combined",
    "DiffDir": "Light > Diffuse: Direct", "DiffInd": "Light > Diffuse: Indirect",
    "DiffCol": "Light > Diffuse: Color", "Normal": "Data > Normal (or Data > Denoising Data)",
    "Depth": "Data > Z (or Data > Denoising Data in Blender 2.8-2.93)",
}


def _finite(path: str, name: str, array: np.ndarray) -> np.ndarray:
    array = np.asarray(array, np.float32)
    bad = ~np.isfinite(array)
    if bad.any():
        warnings.warn(f"{path}: {name} has {int(bad.sum())} non-finite values; they were set to 0",
                      NonFiniteInputWarning, stacklevel=3)
        array = np.where(bad, np.float32(0), array)
    return array


def _stack(path: str, channels: dict, names: tuple[str, ...]) -> np.ndarray:
    return np.stack([_finite(path, n, channels[n]) for n in names], axis=-1)


def _depth(path: str, channels: dict, name: str) -> np.ndarray:
    depth = np.asarray(channels[name], np.float32)[..., None]
    # a miss is 0 in the format; Cycles writes 1e10 and some renderers Inf
    return np.where(np.isfinite(depth) & (depth < DEPTH_MISS), np.maximum(depth, 0), np.float32(0))


def single_component(layers: dict, split_missing: str) -> dict:
    """The whole beauty as one component (a render with no diffuse/specular split)."""
    if split_missing not in SPLIT_MISSING:
        raise ValueError(f"split_missing must be one of {SPLIT_MISSING}, not {split_missing!r}")
    other = "specular" if split_missing == "diffuse" else "diffuse"
    return layers | {split_missing: layers["default"].copy(), other: np.zeros_like(layers["default"])}


# --- Blender Cycles ---------------------------------------------------------------------------

def cycles_view_layers(channels: dict) -> list[str]:
    """View layers with a Combined pass ('' for channels without a view layer prefix)."""
    return sorted({name[: -len(".Combined.R")] for name in channels if name.endswith(".Combined.R")}
                  | ({""} if "Combined.R" in channels else set()))


def cycles_albedo(albedo: np.ndarray) -> np.ndarray:
    """The albedo a denoiser sees of a Cycles render: Denoising Albedo (or DiffCol) clipped to
    [0, 1]. Denoising Albedo holds the radiance of lights and background reached through specular
    bounces (up to 96 measured); see the module docstring for why and what was measured."""
    return np.clip(albedo, 0, 1)


def read_cycles(path: str, view_layer: str | None = None) -> dict[str, np.ndarray]:
    """One Cycles render (a multilayer OpenEXR) as the six layers; see the module docstring."""
    _, channels = read_exr_channels(path)
    layers_found = cycles_view_layers(channels)
    if view_layer is None:
        if not layers_found:
            raise BufferFileError(f"{path}: no Cycles Combined pass (<ViewLayer>.Combined.R); save the render "
                                  "as OpenEXR MultiLayer with the passes of the README's 'Denoise your own render', "
                                  f"or for {PLAIN_HINT}")
        if len(layers_found) > 1:
            raise BufferFileError(f"{path}: several view layers ({', '.join(layers_found)}): choose one with "
                                  "--viewLayer")
        view_layer = layers_found[0]
    elif view_layer not in layers_found:
        raise BufferFileError(f"{path}: no view layer '{view_layer}' with a Combined pass "
                              f"(found: {', '.join(layers_found) or 'none'})")
    prefix = f"{view_layer}." if view_layer else ""

    def find(pass_name: str) -> tuple[str, ...] | None:
        names, suffixes = CYCLES_PASSES[pass_name]
        for name in names:
            full = tuple(f"{prefix}{name}.{c}" for c in suffixes)
            if all(f in channels for f in full):
                return full
        return None

    found = {name: find(name) for name in CYCLES_PASSES}
    needed = ["Combined", "DiffDir", "DiffInd", "DiffCol"]
    needed += [] if found["Denoising Normal"] else ["Normal"]
    needed += [] if found["Denoising Depth"] else ["Depth"]
    missing = [name for name in needed if not found[name]]
    if missing:
        raise BufferFileError(f"{path}: view layer '{view_layer}' lacks the pass(es) {', '.join(missing)}; enable "
                              + "; ".join(f"{m}: Passes > {CYCLES_ENABLE[m]}" for m in missing))
    get = {name: _stack(path, channels, full) for name, full in found.items() if full and CYCLES_PASSES[name][1] != "Z"}
    diffuse = (get["DiffDir"] + get["DiffInd"]) * get["DiffCol"]
    return {"default": get["Combined"], "diffuse": diffuse, "specular": get["Combined"] - diffuse,
            "albedo": cycles_albedo(get.get("Denoising Albedo", get["DiffCol"])),
            "normal": get.get("Denoising Normal", get.get("Normal")),
            "depth": _depth(path, channels, (found["Denoising Depth"] or found["Depth"])[0])}


# --- Mitsuba 3's aov integrator ------------------------------------------------------------------


def parse_aovs(spec: str) -> dict[str, str]:
    """The aov integrator's `aovs` string ('albedo:albedo,nn:sh_normal,dd.y:depth') as
    {layer: AOV name} for albedo, normal and depth."""
    layers = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, _, kind = item.partition(":")
        layer = {"albedo": "albedo", "sh_normal": "normal", "geo_normal": "normal", "depth": "depth"}.get(kind)
        if not name or not kind:
            raise UsageError(f"--aovs: '{item}' is not <name>:<type> (e.g. albedo:albedo,nn:sh_normal,dd.y:depth)")
        if layer and layer not in layers:
            layers[layer] = name
    return layers


def detect_aovs(channels: dict) -> dict[str, str]:
    """{layer: AOV name} guessed from the channel names: depth `<name>.T`; a normal `<name>.X/Y/Z`;
    the albedo an `<name>.R/G/B` without alpha (a nested integrator's image has `.A`)."""
    prefixes = {name.rsplit(".", 1)[0] for name in channels if "." in name}
    has = lambda p, s: all(f"{p}.{c}" in channels for c in s)  # noqa: E731
    found = {"depth": [p for p in prefixes if f"{p}.T" in channels],
             "normal": [p for p in prefixes if has(p, "XYZ")],
             "albedo": [p for p in prefixes if has(p, "RGB") and f"{p}.A" not in channels]}
    return {layer: names[0] for layer, names in found.items() if len(names) == 1}


def read_mitsuba_aov(path: str, aovs: str = "", split_missing: str = "specular") -> dict[str, np.ndarray]:
    """One render of Mitsuba 3's aov integrator as the six layers (the beauty to split_missing)."""
    _, channels = read_exr_channels(path)
    names = parse_aovs(aovs) if aovs else detect_aovs(channels)
    depth_channel = None
    if "depth" in names:
        depth_channel = next((c for c in (f"{names['depth']}.T", names["depth"]) if c in channels), None)
    lookup = {"albedo": tuple(f"{names['albedo']}.{c}" for c in "RGB") if "albedo" in names else None,
              "normal": tuple(f"{names['normal']}.{c}" for c in "XYZ") if "normal" in names else None}
    missing = [layer for layer, full in lookup.items() if not full or not all(c in channels for c in full)]
    missing += [] if depth_channel else ["depth"]
    if not all(c in channels for c in "RGB"):
        missing.insert(0, "the beauty (R, G, B)")
    if missing:
        raise BufferFileError(f"{path}: no {', '.join(missing)} in the aov render; render with the aov integrator "
                              "and aovs=\"albedo:albedo,nn:sh_normal,dd.y:depth\" around the beauty integrator "
                              f"(or name yours with --aovs); for {PLAIN_HINT}")
    layers = {"default": _stack(path, channels, ("R", "G", "B")), "albedo": _stack(path, channels, lookup["albedo"]),
              "normal": _stack(path, channels, lookup["normal"]), "depth": _depth(path, channels, depth_channel)}
    return single_component(layers, split_missing)


# --- any renderer, through a channel map ---------------------------------------------------------

def load_channel_map(path: str) -> dict:
    """A channel map file: {layer: [channels] or [[channels], [channels], ...] (added)}, layers of
    LAYERS. Raises BufferFileError naming the file when it is not one."""
    try:
        with open(path) as f:
            mapping = json.load(f)
    except (OSError, ValueError) as e:
        raise BufferFileError(f"{path}: not a readable channel map ({e})") from e
    unknown = set(mapping) - set(LAYERS) if isinstance(mapping, dict) else {"(not an object)"}
    if unknown:
        raise BufferFileError(f"{path}: unknown layers {sorted(unknown)} (a channel map names {', '.join(LAYERS)})")
    for layer, value in mapping.items():
        size = 1 if layer == "depth" else 3
        if not isinstance(value, list) or not value:   # an object, a string, a number: before indexing it
            raise BufferFileError(f"{path}: '{layer}' must be {size} channel name(s) or a list of such lists "
                                  f"(got {json.dumps(value)[:60]})")
        groups = value if isinstance(value[0], list) else [value]
        if not all(isinstance(g, list) and len(g) == size and all(isinstance(c, str) for c in g) for g in groups):
            raise BufferFileError(f"{path}: '{layer}' must be {size} channel name(s) or a list of such lists")
    return mapping


def channel_map_layers(path: str, mapping: dict, split_missing: str = "specular",
                       map_path: str = "the channel map") -> dict[str, np.ndarray]:
    """One render read through a channel map. `default` may be left out when diffuse and specular
    are given (their sum), one of diffuse/specular when default is given (default minus the other);
    without both, the beauty goes to split_missing. albedo, normal and depth are required."""
    _, channels = read_exr_channels(path)
    missing = sorted({c for value in mapping.values() for group in (value if isinstance(value[0], list) else [value])
                      for c in group if c not in channels})
    if missing:
        raise BufferFileError(f"{path}: no channel(s) {', '.join(missing)} named by {map_path}")
    read = {}
    for layer, value in mapping.items():
        groups = value if isinstance(value[0], list) else [value]
        total = sum(_stack(path, channels, tuple(g)) for g in groups)
        read[layer] = _depth(path, {"depth": total[..., 0]}, "depth") if layer == "depth" else total
    absent = [layer for layer in ("albedo", "normal", "depth") if layer not in read]
    if "default" not in read and not {"diffuse", "specular"} <= set(read):
        absent.insert(0, "default (or both diffuse and specular)")
    if absent:
        raise BufferFileError(f"{map_path}: names no channels for {', '.join(absent)}")
    if "default" not in read:
        read["default"] = read["diffuse"] + read["specular"]
    if "diffuse" in read and "specular" not in read:
        read["specular"] = read["default"] - read["diffuse"]
    elif "specular" in read and "diffuse" not in read:
        read["diffuse"] = read["default"] - read["specular"]
    elif "diffuse" not in read:
        read = single_component(read, split_missing)
    return read


# --- one render as Open Image Denoise takes it: beauty, albedo, normal (and depth) ---------------

def parse_image(spec: str, beauty_file: str | None = None) -> tuple[str, str]:
    """`FILE` or `FILE:LAYER` -> (file, layer; '' for the file's plain channels). `:LAYER` alone
    names a layer of the beauty's file. A spec that is an existing file is a file (a ':' in its
    name is kept)."""
    if os.path.isfile(spec) or ":" not in spec:
        return spec, ""
    path, _, layer = spec.rpartition(":")
    if not path:
        if beauty_file is None:
            raise BufferFileError(f"'{spec}': name the file before ':{layer}'")
        path = beauty_file
    return path, layer


def plain_channels(path: str, channels: dict, kind: str, layer: str) -> tuple[str, ...]:
    """The channels of `layer` ('' for a file's plain channels) that hold `kind` (PLAIN_CHANNELS:
    R/G/B for beauty and albedo, X/Y/Z or R/G/B for the normal, one of Z/Y/R/T/V or the layer's own
    name for depth); BufferFileError naming the file and what it has otherwise."""
    prefix = f"{layer}." if layer else ""
    candidates = [tuple(f"{prefix}{c}" for c in suffixes) for suffixes in PLAIN_CHANNELS[kind]]
    if kind == "depth":
        candidates = [(f"{prefix}{c}",) for c in PLAIN_CHANNELS["depth"]] + ([(layer,)] if layer else [])
    for names in candidates:
        if all(n in channels for n in names):
            return names
    layers = sorted({name.rsplit(".", 1)[0] for name in channels if "." in name})
    wanted = " or ".join("/".join(c) for c in candidates)
    raise BufferFileError(f"{path}: no {kind} ({wanted}); its layers: {', '.join(layers) or 'none'}"
                          + (f" (name one as {path}:LAYER)" if layers else ""))


def read_plain(beauty: str, albedo: str, normal: str, depth: str | None = None,
               split_missing: str = "specular") -> dict[str, np.ndarray]:
    """One render given as a beauty with its albedo and normal (and depth), each `FILE` or
    `FILE:LAYER` (parse_image), as the six layers: no split (the beauty to split_missing), the
    albedo clipped to [0, 1], depth 0 where it is not given. Files of different sizes are refused."""
    specs = {"beauty": parse_image(beauty)}
    specs |= {kind: parse_image(spec, specs["beauty"][0]) for kind, spec in
              (("albedo", albedo), ("normal", normal), ("depth", depth)) if spec}
    files, read = {}, {}
    for kind, (path, layer) in specs.items():
        if path not in files:
            files[path] = read_exr_channels(path)[1]
        channels = files[path]
        names = plain_channels(path, channels, kind, layer)
        read[kind] = (_depth(path, channels, names[0]) if kind == "depth" else _stack(path, channels, names), path)
    first = specs["beauty"][0]
    shape = read["beauty"][0].shape[:2]
    for kind, (array, path) in read.items():
        if array.shape[:2] != shape:
            raise BufferFileError(f"{path}: {array.shape[1]}x{array.shape[0]} ({kind}), but {first} is "
                                  f"{shape[1]}x{shape[0]} (the images must be one frame)")
    layers = {"default": read["beauty"][0], "albedo": np.clip(read["albedo"][0], 0, 1), "normal": read["normal"][0],
              "depth": read["depth"][0] if "depth" in read else np.zeros(shape + (1,), np.float32)}
    return single_component(layers, split_missing)
