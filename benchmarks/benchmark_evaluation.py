"""Cost model of whole-frame evaluation on this machine: prints figures and ratios measured in one run.

    python benchmarks/benchmark_evaluation.py [--tiles=128,256,512] [--costSize=1024] [--sizes=2,32]

0. The targets of issue 31, medians of `repeats` runs: the evaluate command in a fresh process on a
   frame of `ratioMegapixels` with no skippable tile, less `import tensorflow` (timed alone in fresh
   processes), against the bare two-network stack on its output pixels (the convolutions alone on
   256^2 tiles with SAME padding and no overlap); the same for one 256^2 frame; and where the
   command's time goes (its OUT.json: network, features and file I/O; the rest is start-up).
1. Per configuration (precision x tile size), on a frame of costSize^2 pixels made by tiling a real
   render: the time of `denoiser.evaluate` per megapixel, split into the networks, features and file
   I/O; the bare convolution stack on the same tile windows (the networks' time without kernel
   application, crops and casts); and the share of the network time spent on the tiles' overlap,
   1 - tile^2 / (tile + 2m)^2 (each window is the tile grown by the receptive radius m).
2. Peak resident memory and s/Mpx of the evaluate command (a fresh process, default settings) on
   frames of `sizes` megapixels, made by tiling the same render: the memory bound of band-wise I/O.
3. A frame whose top half is a noise-free constant background: tiles run and time, with and without
   --convergedPassthrough.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __name__ == "__main__":   # a script: the repository on the path, TensorFlow's start-up lines quiet
    sys.path.insert(0, ROOT)

import renderer  # noqa: E402

renderer.mitsuba()   # it renders and denoises: Mitsuba before TensorFlow (README, Reliability)
if __name__ == "__main__":   # TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402  (loads TensorFlow)

import denoiser  # noqa: E402
from benchmarks.benchmark_network import bare_stack, cpu_model  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command, cpu_flags, resolve_precision  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.bands import BufferBands, band_writer  # noqa: E402
from renderer import render  # noqa: E402

COMMAND = Command("python benchmarks/benchmark_evaluation.py", __doc__)
COMMAND.flag("list", "tiles", ["128", "256", "512"], "Tile sizes (output pixels per side).")
COMMAND.flag("integer", "costSize", 1024, "Side of the frame of the cost model.", lower_bound=64)
COMMAND.flag("list", "sizes", ["2", "32"], "Megapixels of the frames of the memory figures.")
COMMAND.flag("float", "ratioMegapixels", 2.0, "Megapixels of the frame of the command-line ratio (section 0).",
             lower_bound=0.1)
COMMAND.flag("integer", "repeats", 3, "Runs per figure of section 0 (their median).", lower_bound=1)
COMMAND.flag("list", "sections", ["0", "1", "2", "3"], "The sections to run.")
COMMAND.flag("integer", "renderSize", 256, "Side of the render that is tiled into the frames.", lower_bound=32)


def render_frame(path: str, side: int) -> None:
    render.render_to_file(path, "gallery", spp=16, passes=4, seed=1, width=side, height=side)


def tiled_frame(source: str, path: str, height: int, width: int) -> None:
    """A large buffer file made by repeating a render (mirrored, so the seams are not edges)."""


    layers = exr.read_buffers(source).layers
    h, w = next(iter(layers.values())).shape[:2]
    rows, cols = tiling.reflect_index(np.arange(height), h), tiling.reflect_index(np.arange(width), w)
    with band_writer(path, width, height, {k: v.shape[-1] for k, v in layers.items()}) as write:
        for y in range(0, height, 512):
            band_rows = rows[y:y + 512]
            write({k: v[np.ix_(band_rows, cols)] for k, v in layers.items()})


def bare_stack_seconds(model, config, window: int, tiles: int) -> float:
    """The two networks' convolutions alone (benchmark_network.bare_stack) on `tiles` windows of
    window^2 pixels."""
    x = tf.random.uniform([1, window, window, config.inputChannels])
    run = bare_stack(model)
    [o.numpy() for o in run(x, x)]   # trace
    start = time.perf_counter()
    for _ in range(tiles):
        [o.numpy() for o in run(x, x)]
    return time.perf_counter() - start


def io_seconds(path: str, out: str) -> float:
    """Reading every band of a buffer file and writing a three-layer output: evaluate's file I/O."""

    start = time.perf_counter()
    bands = BufferBands(path)
    height, width = bands.shape
    with band_writer(out, width, height, {"default": 3, "diffuse": 3, "specular": 3}) as write:
        for y in range(0, height, 256):
            band = bands.rows(y, min(y + 256, height))
            zeros = np.zeros_like(band["default"])
            write({"default": zeros, "diffuse": zeros, "specular": zeros})
    return time.perf_counter() - start


def import_seconds(repeats: int) -> float:
    """Median seconds of `import tensorflow` in a fresh process (what every command pays first)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import tensorflow"], check=True, capture_output=True,
                       env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def command_seconds(frame: str, out: str, repeats: int) -> tuple[float, dict]:
    """Median seconds of the evaluate command on `frame` in a fresh process (default settings), and
    the OUT.json of its median run."""
    runs = []
    for _ in range(repeats):
        seconds, _ = peak_of_command([sys.executable, "denoiser.py", f"--input={frame}", f"--output={out}",
                                      "--overwrite"])
        with open(os.path.splitext(out)[0] + ".json") as f:
            runs.append((seconds, json.load(f)))
    runs.sort(key=lambda run: run[0])
    return runs[len(runs) // 2]


def bare_stack_per_pixel(model, config, repeats: int, side: int = 256) -> float:
    """Median seconds per output pixel of the two networks' convolutions alone on side^2 tiles with
    SAME padding (no overlap: each tile's pixels are its outputs)."""
    return float(np.median([bare_stack_seconds(model, config, side, 2) / 2 for _ in range(repeats)])) / side ** 2


def ratios(command: Command, source: str, work: str) -> None:
    """Section 0: the command line against the bare stack (issue 31's two targets)."""
    tf_import = import_seconds(command.repeats)
    model, config = denoiser.load_model(SHIPPED_WEIGHTS, "auto")
    bare = bare_stack_per_pixel(model, config, command.repeats)
    print(f"\n0. the command line against the bare two-network stack ({model.precision}; medians of "
          f"{command.repeats}): import tensorflow {tf_import:.2f} s; bare stack {bare * 1e6:.2f} s/Mpx "
          f"(256^2 tiles, SAME padding, no overlap)")
    megapixels = command.ratioMegapixels
    width = int(math.sqrt(megapixels * 1e6 * 4 / 3)) // 8 * 8
    height = int(megapixels * 1e6 / width)
    frames = {"large": (height, width), "one 256^2": (256, 256)}
    for label, (h, w) in frames.items():
        frame = os.path.join(work, f"ratio_{h}x{w}.exr")
        tiled_frame(source, frame, h, w)
        seconds, report = command_seconds(frame, os.path.join(work, "ratio_out.exr"), command.repeats)
        beyond_import = seconds - tf_import
        inner = report["seconds"]
        startup = beyond_import - inner["total"]
        print(f"{label} frame {w}x{h} ({w * h / 1e6:.2f} Mpx, {report['tiling']['strategy']}, "
              f"{report['tiling']['tiles']} {'strips' if report['tiling']['strategy'] == 'rows' else 'tiles'} of "
              f"{report['tiling']['tileInputShape']}): command {seconds:.2f} s, {beyond_import:.2f} s beyond the "
              f"import = {beyond_import / (bare * w * h):.2f}x the bare stack on its pixels "
              f"({bare * w * h:.2f} s); of it: network {inner['network']:.2f} s, features and file I/O "
              f"{inner['featuresAndIO']:.2f} s, the rest of evaluate {inner['total'] - inner['network'] - inner['featuresAndIO']:.2f} s, "
              f"start-up beyond the import (imports, model load) {startup:.2f} s")
        os.remove(frame)


def peak_of_command(arguments: list[str]) -> tuple[float, float]:
    """(seconds, peak resident GiB) of a command in a fresh process."""
    start = time.perf_counter()
    subprocess.run(arguments, check=True, cwd=ROOT, capture_output=True, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    seconds = time.perf_counter() - start
    return seconds, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20


def cost_model(command: Command, cost_frame: str, side: int, work: str, flags_of_cpu) -> None:
    """Section 1: where the time of denoiser.evaluate goes, per precision and strategy (rows, and tiles
    of each size), against the bare stack on the same windows and on the output pixels alone."""
    mpx = side * side / 1e6
    io = io_seconds(cost_frame, os.path.join(work, "io.exr"))
    print(f"\n1. cost model, {side}x{side} frame tiled from a {command.renderSize}^2 gallery render at 16 spp; "
          f"file I/O alone {io / mpx:.2f} s/Mpx")
    print(f"{'precision':15s} {'strategy':>10s} {'total s/Mpx':>12s} {'network':>8s} {'features':>9s} {'I/O':>6s} "
          f"{'bare on its windows s/Mpx':>26s} {'network/bare on outputs':>24s} {'overlap share':>14s}")
    precisions = ["mixed_bfloat16", "float32"] if {"amx_bf16", "avx512_bf16"} & flags_of_cpu else ["float32"]
    best = {}
    for precision in precisions:
        model, config = denoiser.load_model(SHIPPED_WEIGHTS, precision)
        m = config.receptiveRadius
        ideal = bare_stack_per_pixel(model, config, 1) * side * side
        for strategy, tile in [("rows", 256)] + [("tiles", int(t)) for t in command.tiles]:
            out = os.path.join(work, "out.exr")
            options = tiling.EvaluationOptions(tile_size=tile, strategy=strategy)
            denoiser.evaluate(cost_frame, out, SHIPPED_WEIGHTS, options=options, loaded=(model, config))  # trace
            report = denoiser.evaluate(cost_frame, out, SHIPPED_WEIGHTS, options=options, loaded=(model, config))
            seconds = report["seconds"]
            if strategy == "tiles":
                window = min(tile, side) + 2 * m
                bare = f"{bare_stack_seconds(model, config, window, report['tiling']['tiles']) / mpx:26.2f}"
                overlap = 1 - min(tile, side) ** 2 / window ** 2
            else:   # a stream computes the frame and its margin of m once
                bare, overlap = f"{'':26s}", 1 - side ** 2 / (side + 2 * m) ** 2
            features = max(seconds["featuresAndIO"] - io, 0.0)
            label = "rows" if strategy == "rows" else f"tiles {tile}"
            print(f"{precision:15s} {label:>10s} {seconds['total'] / mpx:12.2f} {seconds['network'] / seconds['total']:8.0%} "
                  f"{features / seconds['total']:9.0%} {io / seconds['total']:6.0%} {bare} "
                  f"{seconds['network'] / ideal:24.2f} {overlap:14.0%}")
            best.setdefault(precision, []).append((seconds["total"] / mpx, label))
    for precision, results in best.items():
        speed, label = min(results)
        print(f"fastest for {precision}: {label} ({speed:.2f} s/Mpx)")


def main(command: Command, arguments: list[str]) -> int:
    flags_of_cpu = cpu_flags()
    print(f"{cpu_model()}, {os.cpu_count()} CPUs; bfloat16 hardware: "
          f"{', '.join(sorted({'amx_bf16', 'avx512_bf16'} & flags_of_cpu)) or 'none'}; "
          f"--precision=auto runs {resolve_precision('auto')} here")
    work = tempfile.mkdtemp(prefix="kpcn-benchmark-")
    source = os.path.join(work, "render.exr")
    render_frame(source, command.renderSize)
    if "0" in command.sections:
        ratios(command, source, work)
    if not set(command.sections) & {"1", "2", "3"}:
        return 0
    side = command.costSize
    cost_frame = os.path.join(work, "cost.exr")
    tiled_frame(source, cost_frame, side, side)
    if "1" in command.sections:
        cost_model(command, cost_frame, side, work, flags_of_cpu)
    if "2" in command.sections:
        print("\n2. the evaluate command in a fresh process (default settings: auto precision, tile 256)")
        for megapixels in map(float, command.sizes):
            width = int(math.sqrt(megapixels * 1e6 * 4 / 3)) // 8 * 8
            height = int(megapixels * 1e6 / width)
            frame = os.path.join(work, f"frame_{megapixels:g}.exr")
            tiled_frame(source, frame, height, width)
            seconds, peak = peak_of_command([sys.executable, "denoiser.py", f"--input={frame}",
                                             f"--output={os.path.join(work, 'big_out.exr')}", "--overwrite"])
            print(f"{width}x{height} ({width * height / 1e6:.1f} Mpx): {seconds:.0f} s = "
                  f"{seconds / (width * height / 1e6):.2f} s/Mpx including start-up; peak resident memory of the "
                  f"largest process so far {peak:.2f} GiB")
            os.remove(frame)

    if "3" in command.sections:
        print("\n3. a frame whose top half is a constant, noise-free background")

        layers = exr.read_buffers(cost_frame).layers
        half = side // 2
        for name in ("default", "specular"):
            layers[name][:half] = 0.7
        layers["diffuse"][:half] = 0
        for name in ("defaultVariance", "diffuseVariance", "specularVariance"):
            layers[name][:half] = 0
        exr.write_buffers(os.path.join(work, "sky.exr"), layers)
        model, config = denoiser.load_model(SHIPPED_WEIGHTS, "auto")
        for passthrough in (False, True):
            report = denoiser.evaluate(os.path.join(work, "sky.exr"), os.path.join(work, "sky_out.exr"), SHIPPED_WEIGHTS,
                                       options=tiling.EvaluationOptions(converged_passthrough=passthrough),
                                       loaded=(model, config))
            print(f"convergedPassthrough={passthrough}: {report['seconds']['total']:.1f} s, tiles run {report['tilesRun']} "
                  f"of {report['tiling']['tiles']}")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
