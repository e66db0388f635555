r"""Render one buffer file (format §1) with Mitsuba 3.

    python -m renderer render --scene=cornell --spp=16 --passes=4 --seed=1 --width=256 --height=256 \
        --output=out/cornell.exr
    python -m renderer render --scene=path/to/scene.xml --spp=64 --output=out/scene.exr

`SplitPathIntegrator` is a unidirectional path tracer with next-event estimation and multiple
importance sampling (the estimator of Mitsuba's built-in `path`) that also writes, per sample, the
diffuse/specular split, albedo, shading normal and depth. The pixel variance of every layer comes
from `passes` independent renders with distinct seeds (or, with --varianceMethod=moments, from
per-sample second moments); at 1 spp, where no spread exists, from the image itself
(kpcnlib.variance, header kpcn.variance = spatial). Any --spp works with the default --passes.
The pixel filter is always a box (format §1).

`SplitPathIntegrator` is in integrator.py, the scene families in scenes.py, and the dataset command
(noisy/reference pairs of randomized scene variants) in dataset.py.
"""

from __future__ import annotations

import sys
import time
from xml.etree import ElementTree

import numpy as np

from initialize import Command
from kpcnlib import exr
from kpcnlib.variance import SPATIAL, single_render_variances
from renderer import scenes
from renderer.backend import VARIANT, RenderError, mitsuba, stream_seed

# 2: `principled` (its eval ignores the lobe mask) is all specular; before, all diffuse (integrator.py).
# 3: `principled` is split: its Disney diffuse lobe is diffuse, the rest specular (SplitPrincipledBSDF).
RENDERER_NAME = "kpcn-split-path 3 (Mitsuba {version}, {variant})"
VARIANCE_METHODS = ("passes", "moments")
AUTO = 0            # --passes=0, the default: AUTO_PASSES passes where spp allows (pass_sizes)
AUTO_PASSES = 4
DEFAULT_SIZE = (256, 256)
__all__ = ["RenderError", "mitsuba", "stream_seed", "render_layers", "render_to_file", "header_attributes"]

# ================================================================================================
# Rendering a scene into the layers of a buffer file
# ================================================================================================

def make_sensor(mi, camera: dict, width: int, height: int, spp: int):
    """A perspective (or thin-lens) sensor with a box-filtered float32 film and an independent sampler.

    camera: {"fov": degrees (horizontal), "to_world": mi.ScalarTransform4f,
             optional "near_clip", "far_clip"; "type": "thinlens" with "aperture_radius" and
             "focus_distance" for depth of field}.
    """
    sensor = {
        "type": camera.get("type", "perspective"),
        "fov": float(camera["fov"]),
        "fov_axis": camera.get("fov_axis", "x"),
        "to_world": camera["to_world"],
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                 "rfilter": {"type": "box"}, "pixel_format": "rgb", "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }
    for key in ("near_clip", "far_clip", "aperture_radius", "focus_distance"):
        if key in camera:
            sensor[key] = float(camera[key])
    return mi.load_dict(sensor)


def _split_channels(image: np.ndarray, moments: bool) -> dict[str, np.ndarray]:
    """The mi.render output (H x W x C) as named per-sample-mean layers."""
    # integrator.py defines a Mitsuba class, which needs the variant: import it once mitsuba() ran.
    from renderer.integrator import MOMENT_LAYERS, SAMPLE_LAYERS

    out = {"default": image[..., 0:3]}
    offset = 3
    for layer, channels in SAMPLE_LAYERS:
        out[layer] = image[..., offset:offset + channels]
        offset += channels
    out["specular"] = out["default"] - out["diffuse"]
    if moments:
        for layer in MOMENT_LAYERS:
            out["m2." + layer] = image[..., offset:offset + 1]
            offset += 1
    if offset != image.shape[-1]:
        raise RuntimeError(f"the film returned {image.shape[-1]} channels, expected {offset}")
    return out


def render_layers(scene, camera: dict, width: int, height: int, spp: int, passes: int, seed: int,
                  variance_method: str = "passes", max_depth: int = -1,
                  hide_emitters: bool = False, half_buffers: bool = False) -> dict[str, np.ndarray]:
    """Render every format §1 layer; returns name -> float32 H x W x 3 or H x W x 1.

    passes: with variance_method "passes", the spp are split over `passes` renders with distinct
        seeds (stream_seed(seed, p)); the variance of the pixel mean of each layer is the spread
        of the pass means, var / passes (passes - 1 degrees of freedom). 0 (AUTO): AUTO_PASSES
        passes, or spp of them below AUTO_PASSES spp, of as equal sizes as spp allows (pass_sizes;
        unequal passes weigh each mean by its samples: var = sum n_i (m_i - m)^2 / ((P - 1) spp)).
        With "moments", one render with per-sample second moments: var = (E[x^2] - E[x]^2) /
        (spp - 1) (spp - 1 degrees of freedom).
        At 1 spp (AUTO passes, or "moments") no spread exists: one render, and the variance of
        each colour layer estimated from the image itself (kpcnlib.variance.spatial_variance;
        albedo, normal and depth 0); header_attributes says kpcn.variance = spatial.
    Each layer's variance is the mean over its channels (format §1).
    max_depth, hide_emitters: as Mitsuba's `path` integrator (-1: unlimited; emitters seen by a
    camera ray left out).
    half_buffers: also the two half buffers of format §1 (exr.HALF_BUFFER_LAYERS: `<layer>A` the
    mean of the first half of the passes, `<layer>B` of the second, each with the variance of its
    mean: from its passes' spread, or with one pass a half, (A - B)^2 / 2), which NFOR needs; with
    "passes" and an even number of them.
    """
    mi = mitsuba()
    if variance_method not in VARIANCE_METHODS:
        raise RenderError(f"--varianceMethod must be one of {VARIANCE_METHODS} (got {variance_method!r})")
    check_size(width, height)
    sizes = pass_sizes(spp, passes, variance_method)
    estimate = variance_estimate(spp, passes, variance_method)
    if half_buffers and (estimate != "passes" or len(sizes) % 2 or len(set(sizes)) > 1):
        raise RenderError(f"half buffers need --varianceMethod=passes and an even --passes "
                          f"(got {variance_method}, passes={len(sizes)} of {'/'.join(map(str, sizes))} spp)")
    moments = estimate == "moments"
    integrator = mi.load_dict({"type": "kpcn_split_path", "max_depth": int(max_depth),
                               "moments": moments, "hide_emitters": bool(hide_emitters)})
    sensor = make_sensor(mi, camera, width, height, sizes[0])

    means = []
    for p, pass_spp in enumerate(sizes):
        image = mi.render(scene, sensor=sensor, integrator=integrator, spp=pass_spp,
                          seed=stream_seed(seed, p))
        means.append(_split_channels(np.array(image, dtype=np.float64), moments))

    layers = {}
    weights = np.asarray(sizes, np.float64)[:, None, None, None] / spp
    for name in exr.FEATURE_LAYERS:
        stack = np.stack([m[name] for m in means])          # passes x H x W x C
        if len(set(sizes)) == 1:
            layers[name] = stack.mean(axis=0)
        else:   # unequal passes: each mean weighed by its samples
            layers[name] = (weights * stack).sum(axis=0)
        if estimate == SPATIAL:
            continue
        if moments:
            second = means[0]["m2." + name][..., 0] / stack.shape[-1]     # mean_c E[x_c^2]
            spread = second - np.mean(np.square(layers[name]), axis=-1)
            variance = np.maximum(spread, 0) / (spp - 1)
        elif len(set(sizes)) == 1:
            variance = stack.var(axis=0, ddof=1).mean(axis=-1) / len(sizes)
        else:   # E[sum n_i (m_i - m)^2] = (P - 1) sigma^2, and var(m) = sigma^2 / spp
            variance = (weights * np.square(stack - layers[name])).sum(axis=0).mean(axis=-1) / (len(sizes) - 1)
        layers[name + "Variance"] = variance[..., None]
    if estimate == SPATIAL:
        layers |= single_render_variances(layers)
    if half_buffers:
        layers |= _half_buffers(means)
    return {name: value.astype(np.float32) for name, value in layers.items()}


def check_size(width: int, height: int) -> None:
    """RenderError unless the image is at least 1 x 1 (render_layers, and a dataset before its settings)."""
    if width < 1 or height < 1:
        raise RenderError(f"--width and --height must be at least 1 (got {width}x{height})")


def pass_sizes(spp: int, passes: int, variance_method: str = "passes") -> list[int]:
    """The samples per pixel of each pass render_layers makes: one render with "moments" or at
    1 spp with AUTO passes; `passes` equal passes (passes >= 2 dividing spp, else RenderError); with
    AUTO, min(AUTO_PASSES, spp) passes whose sizes differ by at most one sample."""
    if spp < 1:
        raise RenderError(f"--spp must be at least 1 (got {spp})")
    if variance_method == "moments" or (passes == AUTO and spp == 1):
        return [spp]
    if passes == AUTO:
        count = min(AUTO_PASSES, spp)
        return [spp // count + (p < spp % count) for p in range(count)]
    if passes < 2 or spp % passes:
        raise RenderError(f"--passes must be at least 2 and divide --spp (got spp={spp}, passes={passes}); "
                          "or leave --passes out (any spp: passes of unequal sizes, one render at 1 spp), "
                          "or use --varianceMethod=moments")
    return [spp // passes] * passes


def variance_estimate(spp: int, passes: int, variance_method: str = "passes") -> str:
    """What render_layers' variances hold (the header's kpcn.variance, format §1): "passes" (the
    spread of the passes), "moments" (per-sample second moments, from 2 spp) or "spatial" (one
    render of 1 spp: kpcnlib.variance)."""
    if len(pass_sizes(spp, passes, variance_method)) > 1:
        return "passes"
    return "moments" if spp > 1 else SPATIAL


def _half_buffers(means: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The half buffers (format §1) of the passes' means: A of the first half, B of the second."""
    half = len(means) // 2
    layers = {}
    for suffix, passes in (("A", means[:half]), ("B", means[half:])):
        for name in ("default", "albedo", "normal", "depth"):
            layers[name + suffix] = np.stack([m[name] for m in passes]).mean(axis=0)
    for name in ("default", "albedo", "normal", "depth"):
        for suffix, passes in (("A", means[:half]), ("B", means[half:])):
            stack = np.stack([m[name] for m in passes])
            if len(passes) > 1:
                variance = stack.var(axis=0, ddof=1).mean(axis=-1) / len(passes)
            else:   # one pass a half: the two halves are two draws of one estimate, E[(A - B)^2] / 2
                variance = np.mean(np.square(layers[name + "A"] - layers[name + "B"]), axis=-1) / 2
            layers[f"{name}Variance{suffix}"] = variance[..., None]
    return layers


def renderer_name() -> str:
    return RENDERER_NAME.format(version=mitsuba().__version__, variant=VARIANT)


def header_attributes(spp: int, passes: int, seed: int, label: str, variance_method: str,
                      seconds: float, assets: str) -> dict:
    """The format §1 header attributes of a render, plus its render time and the assets it used
    (scenes.assets_identity). passes as render_layers takes it (AUTO too); kpcn.passes is the
    number rendered, kpcn.variance what the variances hold (variance_estimate)."""
    return {"kpcn.spp": int(spp), "kpcn.passes": len(pass_sizes(spp, passes, variance_method)),
            "kpcn.variance": variance_estimate(spp, passes, variance_method),
            "kpcn.seed": int(seed), "kpcn.scene": label, "kpcn.renderer": renderer_name(),
            "kpcn.renderSeconds": float(seconds), "kpcn.assets": assets}


WRAPPING_INTEGRATORS = ("aov", "moment", "stokes")   # they hold the integrator that renders


def xml_settings(path: str) -> dict:
    """What an XML scene asks of its integrator and film that this renderer honours or replaces:
    {"max_depth": int or None, "hide_emitters": bool, "filter": the film's pixel filter type
    (Mitsuba's default when the film names none: gaussian)}. The integrator that renders is the
    scene's, or the one an aov / moment / stokes integrator wraps; `$name` values take the scene's
    <default name="name" value="..."/>."""
    root = ElementTree.parse(path).getroot()
    defaults = {d.get("name"): d.get("value") for d in root.iter("default")}

    def value(element, kind, name):
        found = element.find(f"{kind}[@name='{name}']")
        if found is None:
            return None
        text = found.get("value", "")
        return defaults.get(text[1:], text) if text.startswith("$") else text

    settings = {"max_depth": None, "hide_emitters": False, "filter": "gaussian"}
    integrator = root.find("integrator")
    while integrator is not None and integrator.get("type") in WRAPPING_INTEGRATORS:
        integrator = integrator.find("integrator")
    if integrator is not None:
        depth = value(integrator, "integer", "max_depth")
        settings["max_depth"] = int(depth) if depth is not None else None
        settings["hide_emitters"] = (value(integrator, "boolean", "hide_emitters") or "false").lower() == "true"
    film = root.find("sensor/film")
    rfilter = film.find("rfilter") if film is not None else None
    if rfilter is not None:
        settings["filter"] = rfilter.get("type")
    return settings


def render_to_file(output: str, scene_name: str, spp: int, passes: int, seed: int, width: int | None,
                   height: int | None, variance_method: str = "passes", max_depth: int | None = None,
                   assets_dir: str | None = None, variant: int = 0, half_buffers: bool = False) -> dict:
    """Render `scene_name` (a built-in family or an XML path) into the buffer file `output`.

    width, height: None keeps an XML scene's film size (DEFAULT_SIZE for a family).
    max_depth: None takes an XML scene's integrator's max_depth (else -1, unlimited); an XML
    scene's hide_emitters is honoured too. Its pixel filter is always replaced by a box (format §1).
    Returns a summary {"seconds", "samples_per_second", "width", "height", "attributes",
    "replaced": one line for each setting of the scene not used as it asked}.
    """
    mitsuba()
    scene, camera, label = scenes.load(scene_name, variant=variant, assets_dir=assets_dir)
    default_width, default_height = camera.get("size", DEFAULT_SIZE)
    width = default_width if width is None else width     # 0 is refused by render_layers, not replaced
    height = default_height if height is None else height
    asked = xml_settings(scene_name) if scene_name.lower().endswith(".xml") else {}
    replaced = []
    if asked.get("filter", "box") != "box":
        replaced.append(f"{scene_name}: its {asked['filter']} pixel filter replaced by a box (format §1: the "
                        "denoiser needs the noise of neighbouring pixels uncorrelated)")
    if max_depth is not None and asked.get("max_depth") not in (None, max_depth):
        replaced.append(f"{scene_name}: its max_depth {asked['max_depth']} replaced by --maxDepth={max_depth}")
    if max_depth is None:
        max_depth = asked.get("max_depth") if asked.get("max_depth") is not None else -1
    start = time.perf_counter()
    layers = render_layers(scene, camera, width, height, spp, passes, seed, variance_method,
                           max_depth, asked.get("hide_emitters", False), half_buffers)
    seconds = time.perf_counter() - start
    attributes = header_attributes(spp, passes, seed, label, variance_method, seconds,
                                   scenes.assets_identity(scene_name, assets_dir))
    exr.write_buffers(output, layers, attributes)
    return {"seconds": seconds, "samples_per_second": width * height * spp / seconds,
            "width": width, "height": height, "attributes": attributes, "replaced": replaced}


# ================================================================================================
# Command line
# ================================================================================================

COMMAND = Command("python -m renderer render", __doc__, tensorflow=False)
COMMAND.flag("string", "scene", "cornell", "A built-in scene family (renderer/scenes.py) or a Mitsuba 3 XML file.")
COMMAND.flag("integer", "variant", 0, "Randomized variant of a built-in family.")
COMMAND.flag("integer", "spp", 16, "Samples per pixel (all passes together).")
COMMAND.flag("integer", "passes", AUTO, "Independent passes for the variance (must divide spp). 0, the default: "
             f"{AUTO_PASSES}, or spp passes of 1 below {AUTO_PASSES} spp, of sizes as equal as spp allows (any "
             "spp); at 1 spp one render with the variance estimated from the image itself (docs/format.md §1).",
             lower_bound=0)
COMMAND.flag("enum", "varianceMethod", "passes", list(VARIANCE_METHODS),
             "Pixel variance from independent passes or from per-sample second moments (at 1 spp: from the image "
             "itself either way).")
COMMAND.flag("integer", "seed", 0, "Seed of the render (each pass derives its own).")
COMMAND.flag("integer", "width", None, "Image width in pixels (default: the XML film's, or 256).", lower_bound=1)
COMMAND.flag("integer", "height", None, "Image height in pixels (default: the XML film's, or 256).", lower_bound=1)
COMMAND.flag("integer", "maxDepth", None, "Longest path (-1: unlimited, Russian roulette ends paths; default: "
             "an XML scene's own max_depth, else -1).")
COMMAND.flag("string", "assetsDir", None, "Folder of meshes/ and textures/ for the built-in families "
             "(default: the repository's assets/; a folder without them: procedural stand-ins).")
COMMAND.flag("boolean", "halfBuffers", False, "Also write the two half buffers (format §1, layers <layer>A and "
             "<layer>B) that NFOR (baselines/nfor.py) filters against each other; needs an even --passes.")
COMMAND.flag("string", "output", "out/render.exr", "Buffer file to write.")


def main(command: Command, arguments: list[str]) -> int:
    f = command
    summary = render_to_file(f.output, f.scene, f.spp, f.passes, f.seed, f.width, f.height,
                             f.varianceMethod, f.maxDepth, f.assetsDir, f.variant, f.halfBuffers)
    for line in summary["replaced"]:
        print(line, file=sys.stderr)
    print(f"{f.output}: {summary['width']}x{summary['height']}, {f.spp} spp in {summary['seconds']:.1f} s "
          f"({summary['samples_per_second'] / 1e6:.2f} M samples/s)")
    return 0
