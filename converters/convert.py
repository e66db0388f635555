"""Renders of one frame from another renderer -> one buffer file (docs/format.md §1, §9).

    python -m converters.convert --from=cycles --output=frame.exr R1.exr R2.exr R3.exr R4.exr
    python -m converters.convert --from=mitsuba-aov --output=frame.exr r1.exr r2.exr r3.exr r4.exr
    python -m converters.convert --from=exr --channelMap=MAP.json --output=frame.exr r1.exr r2.exr
    python -m converters.convert --from=cycles --output=frame.exr render.exr          (one render)
    python -m converters.convert --beauty=B.exr --albedo=A.exr --normal=N.exr [--depth=D.exr] \
        --output=frame.exr                    (one render as Open Image Denoise takes it)

K >= 2 renders of the frame with different seeds (4 or more give a usable variance): each layer
of the buffer file is the mean of the K renders, and each variance layer the variance of that
mean, estimated from their spread (the sample variance over K - 1, divided by K, averaged over the
colour channels); the denoiser reads the result like a render of this project's renderer with K
passes. One render (K = 1) of any source, or a beauty with its albedo and normal (--beauty,
--albedo, --normal, and --depth if there is one; each FILE or FILE:LAYER, ':LAYER' for a layer of
the beauty's file): each variance is estimated from the image itself (kpcnlib.variance: per pixel,
its deviation from the median of its 8 neighbours, bounded; header kpcn.variance = spatial, and
the converged passthrough stays off). The beauty form has no split: the whole beauty is specular
(--splitMissing). How each renderer's passes become the six layers: sources.py.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from converters import sources
from initialize import Command, UsageError
from kpcnlib.errors import BufferFileError
from kpcnlib.exr import write_buffers
from kpcnlib.variance import SPATIAL, single_render_variances

FORMATS = ("cycles", "mitsuba-aov", "exr")

COMMAND = Command("python -m converters.convert", __doc__, takes_arguments=True, tensorflow=False)
COMMAND.flag("enum", "from", "cycles", list(FORMATS), "What made the renders: Blender Cycles (multilayer "
             "EXR), Mitsuba 3's aov integrator, or any EXR described by --channelMap.")
COMMAND.flag("string", "output", None, "The buffer file to write.")
COMMAND.flag("string", "viewLayer", None, "Cycles: the view layer to read (default: the only one with a Combined pass).")
COMMAND.flag("string", "aovs", "", "mitsuba-aov: the aov integrator's aovs string, e.g. "
             "'albedo:albedo,nn:sh_normal,dd.y:depth' (default: detected from the channel names).")
COMMAND.flag("string", "channelMap", None, "exr: a JSON file naming the channels of each layer (sources.py).")
COMMAND.flag("enum", "splitMissing", "specular", list(sources.SPLIT_MISSING),
             "Without a diffuse/specular split (mitsuba-aov, or a channel map with neither), the component that "
             "gets the whole beauty; the other is zero and its network is not run (specular: measured 90x "
             "better than diffuse, sources.py).")
COMMAND.flag("integer", "spp", 0, "Samples per pixel of each render, recorded as kpcn.spp = K x spp (0: unknown).",
             lower_bound=0)
COMMAND.flag("string", "beauty", None, "One render as Open Image Denoise takes it, instead of renders as arguments: "
             "the beauty (colour), FILE or FILE:LAYER (the channels LAYER.R/G/B; without LAYER plain R/G/B). No "
             "split (--splitMissing) and a variance from the image itself.")
COMMAND.flag("string", "albedo", None, "With --beauty: the albedo, FILE[:LAYER] or :LAYER of the beauty's file "
             "(R/G/B; clipped to [0, 1]).")
COMMAND.flag("string", "normal", None, "With --beauty: the normal, FILE[:LAYER] or :LAYER (X/Y/Z or R/G/B; world "
             "or camera space).")
COMMAND.flag("string", "depth", None, "With --beauty, optional: the depth, FILE[:LAYER] or :LAYER (Z, Y, R, T or V; "
             "misses 0). Without it the depth layer is 0.")


def combine_renders(renders: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """K renders' layers -> the buffer file's layers: the mean of each layer, and `<layer>Variance`,
    the variance of that mean, H x W x 1: mean over channels of var_{K-1} / K (format §1). One
    render: its layers, and the variances of kpcnlib.variance.single_render_variances."""
    if not renders:
        raise ValueError("no renders")
    if len(renders) == 1:
        layers = {name: np.asarray(renders[0][name], np.float32) for name in sources.LAYERS}
        return layers | single_render_variances(layers)
    layers = {}
    for name in sources.LAYERS:
        stack = np.stack([np.asarray(r[name], np.float64) for r in renders])
        layers[name] = stack.mean(axis=0).astype(np.float32)
        variance_of_mean = stack.var(axis=0, ddof=1) / len(renders)
        layers[f"{name}Variance"] = variance_of_mean.mean(axis=-1, keepdims=True).astype(np.float32)
    return layers


def read_render(path: str, options: dict) -> dict[str, np.ndarray]:
    """One render as the six layers, by options["from"] (and the options of that source)."""
    if options["from"] == "cycles":
        return sources.read_cycles(path, options["viewLayer"])
    if options["from"] == "mitsuba-aov":
        return sources.read_mitsuba_aov(path, options["aovs"], options["splitMissing"])
    mapping = sources.load_channel_map(options["channelMap"])
    return sources.channel_map_layers(path, mapping, options["splitMissing"], options["channelMap"])


def convert(paths: list[str], output: str, source: str = "cycles", view_layer: str | None = None, aovs: str = "",
            channel_map: str | None = None, split_missing: str = "specular", spp: int = 0) -> dict:
    """Read K renders, check they are one frame rendered with different seeds, write the buffer
    file. Returns its layers."""
    options = {"from": source, "viewLayer": view_layer, "aovs": aovs, "channelMap": channel_map,
               "splitMissing": split_missing}
    renders = [read_render(path, options) for path in paths]
    shapes = {path: r["default"].shape[:2] for path, r in zip(paths, renders)}
    if len(set(shapes.values())) > 1:
        first = paths[0]
        odd = next(p for p in paths if shapes[p] != shapes[first])
        raise BufferFileError(f"{odd}: {shapes[odd][1]}x{shapes[odd][0]}, but {first} is "
                              f"{shapes[first][1]}x{shapes[first][0]} (the renders must be one frame)")
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            if np.array_equal(renders[i]["default"], renders[j]["default"]):
                raise BufferFileError(f"{paths[j]}: the same image as {paths[i]}; render each pass with its own "
                                      "seed (equal seeds give a variance of zero)")
    return write(output, combine_renders(renders), f"{source} (converters.convert)", paths, len(paths), spp)


def write(output: str, layers: dict, renderer: str, files: list[str], renders: int, spp: int) -> dict:
    """Write the buffer file with its header (format §1): kpcn.passes = the number of renders,
    kpcn.variance (passes; spatial for one render), kpcn.spp = renders x spp when spp is known,
    kpcn.source the files' names. Returns the layers."""
    attributes = {"kpcn.passes": renders, "kpcn.variance": SPATIAL if renders == 1 else "passes",
                  "kpcn.renderer": renderer,
                  "kpcn.source": ", ".join(os.path.basename(p) for p in dict.fromkeys(files))}
    if spp:
        attributes["kpcn.spp"] = spp * renders
    write_buffers(output, layers, attributes)
    return layers


def convert_plain(output: str, beauty: str, albedo: str, normal: str, depth: str | None = None,
                  split_missing: str = "specular", spp: int = 0) -> dict:
    """One render given as beauty, albedo, normal (and depth), each FILE or FILE:LAYER
    (sources.read_plain) -> the buffer file `output`, with the variances of one render
    (combine_renders). Returns its layers."""
    layers = combine_renders([sources.read_plain(beauty, albedo, normal, depth, split_missing)])
    beauty_file = sources.parse_image(beauty)[0]
    files = [beauty_file] + [sources.parse_image(spec, beauty_file)[0] for spec in (albedo, normal, depth) if spec]
    renderer = "beauty, albedo, normal" + (", depth" if depth else "") + " (converters.convert)"
    return write(output, layers, renderer, files, 1, spp)


def main(command: Command, arguments: list[str]) -> int:
    if not command.output:
        raise UsageError("--output=OUT.exr is required")
    plain = {name: getattr(command, name) for name in ("beauty", "albedo", "normal", "depth")}
    # the output is written atomically, but over an input it would still replace the user's render
    inputs = list(arguments) + [sources.parse_image(spec)[0] for spec in plain.values() if spec and spec[0] != ":"]
    if os.path.exists(command.output) and any(os.path.exists(p) and os.path.samefile(p, command.output) for p in inputs):
        raise UsageError(f"--output={command.output} is one of the renders it is made from; write it elsewhere")
    if any(plain.values()):
        if arguments or command.flags["from"].present:
            raise UsageError("--beauty (with --albedo and --normal) is one render by itself: give no --from and "
                             "no renders as arguments")
        missing = [f"--{name}" for name in ("beauty", "albedo", "normal") if not plain[name]]
        if missing:
            raise UsageError(f"a beauty needs its albedo and normal: add {', '.join(missing)} (FILE or FILE:LAYER)")
        layers = convert_plain(command.output, plain["beauty"], plain["albedo"], plain["normal"], plain["depth"],
                               command.splitMissing, command.spp)
        what = "one render (beauty, albedo, normal" + (", depth)" if plain["depth"] else "; no depth)")
    else:
        if not arguments:
            raise UsageError("give the renders of the frame (one, or K >= 2 with different seeds), or one render "
                             "as --beauty=B.exr --albedo=A.exr --normal=N.exr")
        if command.flags["from"].value == "exr" and not command.channelMap:
            raise UsageError("--from=exr needs --channelMap=FILE.json")
        layers = convert(arguments, command.output, command.flags["from"].value, command.viewLayer, command.aovs,
                         command.channelMap, command.splitMissing, command.spp)
        what = f"{len(arguments)} renders" if len(arguments) > 1 else "one render"
    height, width = layers["default"].shape[:2]
    variance = "the variance from the image itself (kpcn.variance=spatial)" if what.startswith("one") else \
        "the variance from their spread"
    print(f"{command.output}: {width}x{height} from {what}, {variance}")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
