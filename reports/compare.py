r"""KPCN (and DPCN) against the noisy input, Open Image Denoise and NFOR: result tables and error against run time.

    python -m reports.compare --mode=table --inputDir=data/test2/input --gtDir=data/test2/gt --spp=4,16,64 \
        --weights=weights/kpcn.weights.h5 [--dpcnWeights=weights/dpcn.weights.h5] --output=out/results
    python -m reports.compare --mode=timing --scene=gallery --variant=0 --maxSpp=64 \
        --weights=weights/kpcn.weights.h5 --output=out/timing

table: every noisy file with the given spp -> results.csv (one row per scene, spp and method, with
its seconds) and results.md (relMSE / edge relMSE / SSIM / PSNR per scene and spp, the reference's
own relMSE, the means, and a summary: geometric means over all frames and over the frames of
families training never saw, every frame where a denoiser is worse than the noisy input, the
references above 5e-4, seconds per frame), all metrics from metrics.py; per scene (at --imageSpp)
a PNG with the images, a zoomed inset and per-pixel error maps. The methods (--methods): KPCN,
DPCN, Open Image Denoise, and NFOR (Bitterli et al. 2016, baselines/nfor.py) on the frames that
carry the two half buffers (format §1; none at 1 spp).
exposure: issue 26's sweep: the frames at each --spp made 2^stop times brighter (--stops, -4 ... +4),
denoised with --exposure=none, scaled back and scored against the reference, and with auto as
rendered (exposure.md: geometric means per stop, per frame its best and worst stop, the targets).
timing: renders the scene at spp = 1, 2, 4, ..., maxSpp (exposed by the datasets' rule), denoises
each with KPCN (warm, and with --coldCommandLine also one image through `denoiser.py` in a new
process), OIDN (albedo and normal as auxiliary images) and, from 2 spp, NFOR (the renders carry
their half buffers), and also renders the noisy image at the spp that costs as much time as
rendering + KPCN; timing.csv and a log-log plot of relMSE against seconds (timing.png).
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import tempfile
import time

if __name__ == "__main__":   # a command: Mitsuba (--mode=timing renders) before TensorFlow, which loads quietly
    import initialize
    import renderer

    renderer.mitsuba()
    initialize.quiet_start(sys.argv)

import matplotlib.pyplot as plt  # noqa: E402  (the imports below load TensorFlow)
import numpy as np  # noqa: E402
import pyoidn  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from tqdm import tqdm  # noqa: E402

import denoiser  # noqa: E402
import metrics  # noqa: E402
import utilities  # noqa: E402
from baselines.nfor import halves_from_layers, nfor  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command, UsageError  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.errors import BufferFileError  # noqa: E402
from kpcnlib.exposure import expose, exposure_for  # noqa: E402
from kpcnlib.files import atomic_output, make_folder, write_text_atomic  # noqa: E402
from kpcnlib.numeric import finite  # noqa: E402
from renderer import render, scenes  # noqa: E402
from initialize import cpu_description  # noqa: E402
from reports.ship import family_of, training_families  # noqa: E402

SHIPPED_DPCN = os.path.join(os.path.dirname(SHIPPED_WEIGHTS), "dpcn.weights.h5")
METHODS = ("noisy", "KPCN", "DPCN", "OIDN", "NFOR")   # the table's, in its order
NFOR_MIN_SPP = 2           # NFOR's two half buffers need two samples (issue 30)
REFERENCE_TARGET = 5e-4    # a reference's own relMSE at most (issue 27; reports.convergence --target)


def oidn_denoise(layers: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """Open Image Denoise (RT filter, HDR, high quality) with albedo and normal; (image, seconds)."""
    colour = np.maximum(finite(layers["default"], np.float32), 0)
    albedo = np.clip(finite(layers["albedo"], np.float32), 0, 1)
    normal = np.clip(finite(layers["normal"], np.float32), -1, 1)
    start = time.perf_counter()
    image = pyoidn.denoise(colour, albedo, normal, hdr=True, quality="high")
    return np.asarray(image, np.float32), time.perf_counter() - start


def comparison_png(path: str, images: dict[str, np.ndarray], errors: dict[str, dict] | None = None) -> None:
    """Images side by side (LDR of format §5), each titled with its relMSE / SSIM when given."""
    height, width = next(iter(images.values())).shape[:2]
    figure, axes = plt.subplots(1, len(images), figsize=(3.2 * len(images), 3.2 * height / width + 0.5), squeeze=False)
    for ax, (label, image) in zip(axes[0], images.items()):
        ax.imshow(metrics.ldr(image), interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(_title(label, errors), fontsize=9)
    figure.tight_layout()
    with atomic_output(path, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=110)
    plt.close(figure)


def _title(label: str, errors: dict[str, dict] | None) -> str:
    if not errors or label not in errors:
        return label
    e = errors[label]
    return label + f"\nrelMSE {e['relMSE']:.4f}" + (f", SSIM {e['SSIM']:.3f}" if e.get("SSIM") is not None else "")


def relative_error_map(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-pixel relMSE (format §5), the mean over the channels: [H, W, 3] -> [H, W]."""
    x, r = np.asarray(image, np.float64), np.asarray(reference, np.float64)
    return np.mean(metrics.relative_squared_error(x, r), axis=-1)


def inset_window(error: np.ndarray, side: int) -> tuple[int, int]:
    """(y, x) of the side x side window with the largest summed error (an [H, W] map)."""
    side = min(side, *error.shape)
    table = np.pad(np.cumsum(np.cumsum(error, 0), 1), ((1, 0), (1, 0)))
    sums = table[side:, side:] - table[:-side, side:] - table[side:, :-side] + table[:-side, :-side]
    y, x = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(y), int(x)


def inset_png(path: str, images: dict[str, np.ndarray], reference: np.ndarray,
              errors: dict[str, dict] | None = None, inset: int | None = None) -> tuple[int, int, int]:
    """One column per method and the reference: the image with the inset's square, the inset
    zoomed (nearest neighbour), and the map of per-pixel relMSE (log scale, one range for all).
    The inset is the window where the noisy image's error is largest (the same for every method,
    chosen without looking at any denoiser). Returns the inset (y, x, side)."""
    height, width = reference.shape[:2]
    side = inset or max(16, min(height, width) // 4)
    maps = {label: relative_error_map(image, reference) for label, image in images.items()}
    y, x = inset_window(maps.get("noisy", next(iter(maps.values()))), side)
    columns = {**images, "reference": reference}
    figure, axes = plt.subplots(3, len(columns), figsize=(2.3 * len(columns) + 0.6, 2.3 * (2 + height / width) + 0.5),
                                squeeze=False, layout="constrained")
    norm = LogNorm(vmin=1e-5, vmax=1.0)
    for column, (label, image) in enumerate(columns.items()):
        full, zoom, error = axes[0][column], axes[1][column], axes[2][column]
        shown = metrics.ldr(image)
        full.imshow(shown, interpolation="nearest")
        full.add_patch(Rectangle((x - 0.5, y - 0.5), side, side, fill=False, edgecolor="yellow", linewidth=1))
        full.set_title(_title(label, errors), fontsize=8)
        zoom.imshow(shown[y:y + side, x:x + side], interpolation="nearest")
        if label in maps:
            mapped = error.imshow(np.maximum(maps[label], 1e-5), norm=norm, cmap="inferno", interpolation="nearest")
        else:
            error.set_facecolor("white")
            error.text(0.5, 0.5, "per-pixel relMSE\n(log scale, 1e-5 .. 1)", ha="center", va="center", fontsize=8,
                       transform=error.transAxes)
        for ax in (full, zoom, error):
            ax.set_xticks([])
            ax.set_yticks([])
    if maps:
        figure.colorbar(mapped, ax=axes[2].tolist(), fraction=0.05, pad=0.01, label="per-pixel relMSE")
    with atomic_output(path, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=100)
    plt.close(figure)
    return y, x, side


def _write_csv(path: str, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def read_reference(path: str) -> tuple[np.ndarray, float | None]:
    """The reference colour [H, W, 3] and its own error: the relMSE it is expected to have against
    the converged image, from its variance layer (the variance of its pixel mean),
    mean(defaultVariance / (reference^2 + 0.01)); None when the file has no variance layer. A
    denoiser's relMSE near that figure is decided by the reference's noise, not by the denoiser.

    A reference with non-finite pixels is refused: the reader would set them to 0, and a bright
    pixel scored against 0 decides a frame's relMSE (hallway's 8 NaN pixels once made its noisy
    relMSE 7.05 instead of 0.50)."""
    reference = exr.read_buffers(path, exr.REQUIRED_REFERENCE_LAYERS)
    if reference.nonfinite.get("default"):
        raise BufferFileError(f"{path}: the reference has {reference.nonfinite['default']} non-finite "
                                        "values in its colour; render it again (errors against it would mean nothing)")
    colour = reference.layers["default"]
    variance = reference.layers.get("defaultVariance")
    own = None if variance is None else float(np.mean(
        np.asarray(variance, np.float64) / metrics.relmse_denominator(colour.astype(np.float64))))
    return colour, own


def nfor_denoise(layers: dict[str, np.ndarray]) -> tuple[np.ndarray, float] | None:
    """NFOR (Bitterli et al. 2016, baselines/nfor.py) of a frame from its two half buffers (format
    §1: `<layer>A`, `<layer>B`, read with extra=exr.HALF_BUFFER_LAYERS): (image H x W x 3, seconds),
    or None where the frame has none (1 spp, or rendered without --halfBuffers)."""
    try:
        halves = halves_from_layers(layers)
    except KeyError:
        return None
    start = time.perf_counter()
    image = nfor(*halves)
    return image, time.perf_counter() - start


def results_table(input_dir: str, gt_dir: str, spp: int | list[int], weights: str, output_dir: str, tile_size=None,
                  dpcn_weights: str | None = None, image_spp: int | None = None,
                  seen_families: list[str] | None = None, methods: list[str] | None = None,
                  pngs: bool = True, precision: str = "auto") -> list[dict]:
    """Metrics (metrics.all_metrics: relMSE, edge relMSE, SSIM, PSNR) and seconds of the noisy input
    and each method of METHODS for every `<name>_<spp>spp.exr` of input_dir, at each spp; writes
    results.csv, results.md and, at image_spp (default: the first spp), one PNG per scene: the
    images, a zoomed inset and per-pixel error maps.
    pngs=False writes none (the figures alone: they take two thirds of the time on 128x128 frames).
    precision: the dtype policy the networks run in (denoiser.load_model; 'auto' as the command line).

    methods: of METHODS, default all available (DPCN with dpcn_weights); the noisy input is always
    in. NFOR runs on the frames with half buffers at NFOR_MIN_SPP spp or more; other frames get no
    NFOR row (results.md shows "—"). Seconds are warm ones: on the first frame of each size KPCN,
    DPCN and OIDN run twice, the second run timed.
    seen_families: the families training saw (default: those of the KPCN weights' training data);
    results.md summarises the frames of the others apart (geometric means)."""
    spp_list = [spp] if isinstance(spp, int) else list(spp)
    image_spp = image_spp or spp_list[0]
    if methods is None:
        methods = [m for m in METHODS if m != "DPCN" or dpcn_weights]
    if set(methods) - set(METHODS) or ("DPCN" in methods and not dpcn_weights):
        raise ValueError(f"methods {methods}: of {', '.join(METHODS)} (DPCN with dpcn_weights)")
    methods = [m for m in METHODS if m == "noisy" or m in methods]
    models = {}
    if "KPCN" in methods:
        models["KPCN"] = denoiser.load_model(weights, precision)
    if "DPCN" in methods:
        models["DPCN"] = denoiser.load_model(dpcn_weights, precision)
    if seen_families is None and "KPCN" in models:
        seen_families = training_families(models["KPCN"][1], weights)
    extra = exr.HALF_BUFFER_LAYERS if "NFOR" in methods else ()
    rows, warm = [], set()
    make_folder(output_dir)
    for spp_value in spp_list:
        frames = [(n, r) for n, r in utilities.list_frames(input_dir, gt_dir) if n.endswith(f"_{spp_value}spp.exr")]
        if not frames:
            raise BufferFileError(f"{input_dir}: no files ending in _{spp_value}spp.exr")
        for noisy_path, reference_path in frames:
            scene = os.path.basename(noisy_path)[:-len(f"_{spp_value}spp.exr")]
            noisy = exr.read_buffers(noisy_path, extra=extra)
            layers = {k: v for k, v in noisy.layers.items() if k not in exr.HALF_BUFFER_LAYERS}
            reference, reference_error = read_reference(reference_path)
            # as the command line denoises (converged passthrough, auto exposure), so the table is what a user gets
            passthrough = tiling.passthrough_applies(True, noisy.attributes)
            images, seconds = {"noisy": layers["default"]}, {"noisy": 0.0}
            runs = 1 if reference.shape in warm else 2   # a new size traces the networks: the first run untimed
            warm.add(reference.shape)
            for method, (model, config) in models.items():
                for _ in range(runs):
                    start = time.perf_counter()
                    images[method] = tiling.denoise_image(model, config, layers, tile_size, exposure="auto",
                                                            converged_passthrough=passthrough)["default"]
                    seconds[method] = time.perf_counter() - start
            if "OIDN" in methods:
                for _ in range(runs):
                    images["OIDN"], seconds["OIDN"] = oidn_denoise(layers)
            if "NFOR" in methods and spp_value >= NFOR_MIN_SPP and (result := nfor_denoise(noisy.layers)):
                images["NFOR"], seconds["NFOR"] = result
            errors = {m: metrics.all_metrics(image, reference) for m, image in images.items()}
            if pngs and spp_value == image_spp:
                inset_png(os.path.join(output_dir, f"{scene}.png"), images, reference, errors)
            family = family_of(scene)
            seen = None if seen_families is None else family in seen_families
            for method in images:
                rows.append({"scene": scene, "family": family, "seenInTraining": seen, "spp": spp_value,
                             "method": method, **errors[method], "denoiseSeconds": seconds[method],
                             "pixels": reference.shape[0] * reference.shape[1], "referenceRelMSE": reference_error})
    _write_csv(os.path.join(output_dir, "results.csv"), rows)
    write_text_atomic(os.path.join(output_dir, "results.md"), markdown_table(rows, cpu_description()))
    return rows


def methods_of(rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["method"] for r in rows))


def geometric_mean(values) -> float:
    values = np.maximum(np.asarray(values, np.float64), 1e-12)
    return float(np.exp(np.mean(np.log(values))))


MISSING = "—"   # a method without a result for a frame (NFOR at 1 spp or without half buffers)
TABLE_METRICS = (("relMSE", "relMSE", ".4f"), ("edgeRelMSE", "edge relMSE", ".4f"), ("SSIM", "SSIM", ".3f"),
                 ("PSNR", "PSNR", ".1f"))


def _cell(value, spec: str) -> str:
    """A table value in `spec`, or in 3 significant digits where fixed point would be unreadable
    (a diverged denoiser's relMSE of 1e76 has 77 digits)."""
    if value is None:
        return MISSING
    return format(value, ".3g") if abs(value) >= 1e4 else format(value, spec)


def markdown_table(rows: list[dict], cpu: str = "") -> str:
    """One table per spp (the reference's own relMSE, then relMSE, edge relMSE, SSIM, PSNR of each
    method per scene, their means), then a summary: per spp the geometric mean of relMSE over all
    frames and over the frames of families training never saw, that of the edge relMSE, and the
    frames where a denoiser's relMSE is above the noisy input's; the references whose own relMSE is
    above REFERENCE_TARGET; the seconds per frame of each method. A method without a result for a
    frame shows "—" there, and in every mean of that spp."""
    methods = methods_of(rows)
    lines = []
    for spp in sorted({r["spp"] for r in rows}):
        at = [r for r in rows if r["spp"] == spp]
        scenes = sorted({r["scene"] for r in at})
        lookup = {(r["scene"], r["method"]): r for r in at}
        lines += [f"**{spp} spp**", "",
                  "| scene | reference's own relMSE | "
                  + " | ".join(f"{m} {label}" for _, label, _ in TABLE_METRICS for m in methods) + " |",
                  "|---" * (2 + len(TABLE_METRICS) * len(methods)) + "|"]
        for scene in scenes + ["mean"]:
            def value(method, key):
                if scene != "mean":
                    return lookup.get((scene, method), {}).get(key)
                values = [lookup.get((s, method), {}).get(key) for s in scenes]
                return None if None in values else float(np.mean(values))
            unseen = lookup.get((scene, "noisy"), {}).get("seenInTraining") is False
            cells = [_cell(value(m, key), spec) for key, _, spec in TABLE_METRICS for m in methods]
            name = "**mean**" if scene == "mean" else scene + (" (unseen family)" if unseen else "")
            own = None if scene == "mean" else lookup[(scene, "noisy")].get("referenceRelMSE")
            lines.append(f"| {name} | {'-' if own is None else f'{own:.5f}'} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["**Summary** (geometric mean of relMSE, and of the edge relMSE; frames where a denoiser is worse "
              "than the noisy input)", "",
              "| spp | frames | " + " | ".join(f"{m} all" for m in methods) + " | "
              + " | ".join(f"{m} unseen families" for m in methods) + " | "
              + " | ".join(f"{m} edge" for m in methods) + " | worse than noisy |",
              "|---" * (3 + 3 * len(methods)) + "|"]

    def summary(per, scenes, key="relMSE"):
        if not scenes or any(s not in per for s in scenes):
            return MISSING if scenes else "-"
        return _cell(geometric_mean([per[s][key] for s in scenes]), ".5f")

    for spp in sorted({r["spp"] for r in rows}):
        at = [r for r in rows if r["spp"] == spp]
        per = {m: {r["scene"]: r for r in at if r["method"] == m} for m in methods}
        frames = sorted(per["noisy"])
        unseen = [s for s in frames if per["noisy"][s].get("seenInTraining") is False]
        cells = ([summary(per[m], frames) for m in methods] + [summary(per[m], unseen) for m in methods]
                 + [summary(per[m], frames, "edgeRelMSE") for m in methods])
        worse = [f"{m}: {s}" for m in methods if m != "noisy" for s in sorted(per[m])
                 if per[m][s]["relMSE"] > per["noisy"][s]["relMSE"]]
        lines.append(f"| {spp} | {len(frames)} ({len(unseen)} unseen) | " + " | ".join(cells) + " | "
                     + (", ".join(worse) or "none") + " |")
    own = {r["scene"]: r.get("referenceRelMSE") for r in rows if r["method"] == "noisy"}
    above = [f"{s} ({e:.5f})" for s, e in sorted(own.items()) if e is not None and e > REFERENCE_TARGET]
    unknown = sorted(s for s, e in own.items() if e is None)
    lines += ["", f"References whose own relMSE is above {REFERENCE_TARGET:g} (render them with more samples): "
              + (", ".join(above) or "none")
              + (f"; without a variance layer (not measured): {', '.join(unknown)}" if unknown else "") + "."]
    converged = sorted(s for s, e in own.items() if e is not None and e <= REFERENCE_TARGET)
    if above and converged:   # the figures a reader can trust: frames whose reference is converged
        lines += ["", f"**On the {len(converged)} frames whose references are converged** (own relMSE <= "
                  f"{REFERENCE_TARGET:g}): geometric mean of relMSE, and each denoiser over OIDN", "",
                  "| spp | " + " | ".join(methods) + " | " + " | ".join(f"{m} / OIDN" for m in methods
                                                                  if m not in ("noisy", "OIDN")) + " |",
                  "|---" * (1 + len(methods) + len([m for m in methods if m not in ("noisy", "OIDN")])) + "|"]
        for spp in sorted({r["spp"] for r in rows}):
            per = {m: {r["scene"]: r for r in rows if r["spp"] == spp and r["method"] == m} for m in methods}
            cells = [summary(per[m], converged) for m in methods]
            oidn = summary(per.get("OIDN", {}), converged) if "OIDN" in methods else MISSING
            for m in methods:
                if m in ("noisy", "OIDN"):
                    continue
                mine = summary(per[m], converged)
                cells.append(_cell(float(mine) / float(oidn), ".2f") if MISSING not in (mine, oidn) else MISSING)
            lines.append(f"| {spp} | " + " | ".join(cells) + " |")
    lines += ["", f"**Seconds per frame** (denoising only, the mean over the frames; s/Mpx in brackets; "
              f"{cpu or 'this CPU'})", "", "| spp | " + " | ".join(m for m in methods if m != "noisy") + " |",
              "|---" * len(methods) + "|"]
    for spp in sorted({r["spp"] for r in rows}):
        cells = []
        for m in methods[1:]:
            done = [r for r in rows if r["spp"] == spp and r["method"] == m]
            seconds = sum(r["denoiseSeconds"] for r in done)
            pixels = sum(r.get("pixels", 0) for r in done)
            cells.append(f"{seconds / len(done):.2f} ({seconds / pixels * 1e6:.0f})" if done and pixels else MISSING)
        lines.append(f"| {spp} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


EXPOSURE_STOPS = tuple(range(-4, 5))   # issue 26's sweep: -4 ... +4 stops
EXPOSURE_SPREAD_TARGET = 1.25          # a frame's worst stop within 1.25x of its best (--exposure=none)
EXPOSURE_AUTO_TARGET = 1.02            # the default rule as rendered at most 2% worse than none


def exposure_robustness(input_dir: str, gt_dir: str, spp: int | list[int], weights: str, output_dir: str,
                        stops: tuple[int, ...] = EXPOSURE_STOPS) -> list[dict]:
    """Issue 26's sweep: every frame at each of `spp`, its radiance made s = 2^stop times brighter
    (kpcnlib.exposure.expose: radiance x s, variances x s^2), denoised with --exposure=none (the
    networks see that brightness), the output divided by s and scored against the reference as
    rendered; at stop 0 also with --exposure=auto (the default rule: its factor is a power of two
    chosen from the frame, so 2^stop changes only that factor and auto gives every stop the stop-0
    result; it is run once). relMSE per frame, spp, stop and mode in exposure.csv; exposure.md: per
    spp the geometric mean over the frames per stop, then per frame the best and worst stop, their
    ratio (target <= 1.25), whether any stop is worse than the noisy input, and auto against none
    as rendered (target <= 1.02), with how many frames meet each target."""
    model, config = denoiser.load_model(weights, "auto")
    spps = [spp] if isinstance(spp, int) else list(spp)
    rows = []
    for count in spps:
        frames = [(n, r) for n, r in utilities.list_frames(input_dir, gt_dir) if n.endswith(f"_{count}spp.exr")]
        if not frames:
            raise BufferFileError(f"{input_dir}: no files ending in _{count}spp.exr")
        for noisy_path, reference_path in tqdm(frames, desc=f"exposure sweep, {count} spp", unit="frame"):
            scene = os.path.basename(noisy_path)[:-len(f"_{count}spp.exr")]
            noisy = exr.read_buffers(noisy_path)
            reference, _ = read_reference(reference_path)
            passthrough = tiling.passthrough_applies(True, noisy.attributes)
            noisy_error = metrics.relmse(noisy.layers["default"], reference)
            for stop in stops:
                factor = 2.0 ** stop
                layers = expose(noisy.layers, factor)
                for mode in ("none", "auto") if stop == 0 else ("none",):
                    image = tiling.denoise_image(model, config, layers, converged_passthrough=passthrough,
                                                 exposure=mode)["default"]
                    rows.append({"scene": scene, "spp": count, "stop": stop, "exposure": mode,
                                 "relMSE": metrics.relmse(image / factor, reference), "noisyRelMSE": noisy_error})
    make_folder(output_dir)
    _write_csv(os.path.join(output_dir, "exposure.csv"), rows)
    write_text_atomic(os.path.join(output_dir, "exposure.md"), exposure_markdown(rows, stops))
    return rows


def exposure_markdown(rows: list[dict], stops: tuple[int, ...]) -> str:
    """exposure.md of exposure_robustness's rows."""
    spps = sorted({r["spp"] for r in rows})
    lines = ["# The same frames at other exposures", "",
             "Each frame's radiance made 2^stop times brighter (variances 4^stop), denoised with `--exposure=none`, "
             "the output scaled back and scored against the reference as rendered (`python -m reports.compare "
             "--mode=exposure`). `auto`, the default, is run as rendered (stop 0): at any stop it gives the same "
             "result, its factor being a power of two chosen from the frame.", "",
             "## Geometric mean of relMSE over the frames", "",
             "| spp | frames | " + " | ".join(f"{s:+d}" for s in stops) + " | auto | noisy |",
             "|---|---|" + "---|" * (len(stops) + 2)]
    per_frame = []
    for count in spps:
        mine = [r for r in rows if r["spp"] == count]
        scenes = sorted({r["scene"] for r in mine})
        cells = [geometric_mean([r["relMSE"] for r in mine if r["stop"] == s and r["exposure"] == "none"])
                 for s in stops]
        auto = geometric_mean([r["relMSE"] for r in mine if r["exposure"] == "auto"])
        noisy = geometric_mean([r["noisyRelMSE"] for r in mine if r["exposure"] == "auto"])
        lines.append(f"| {count} | {len(scenes)} | " + " | ".join(f"{c:.4g}" for c in cells)
                     + f" | {auto:.4g} | {noisy:.4g} |")
        for scene in scenes:
            none = {r["stop"]: r["relMSE"] for r in mine if r["scene"] == scene and r["exposure"] == "none"}
            auto_error = next(r["relMSE"] for r in mine if r["scene"] == scene and r["exposure"] == "auto")
            noisy_error = next(r["noisyRelMSE"] for r in mine if r["scene"] == scene)
            best, worst = min(none, key=none.get), max(none, key=none.get)
            per_frame.append({"scene": scene, "spp": count, "best": best, "worst": worst,
                              "spread": none[worst] / none[best], "bestRelMSE": none[best],
                              "worstRelMSE": none[worst], "worseThanNoisy": [s for s in stops if none[s] > noisy_error],
                              "autoOverNone": auto_error / none[0]})
    spread_ok = sum(f["spread"] <= EXPOSURE_SPREAD_TARGET for f in per_frame)
    noisy_ok = sum(not f["worseThanNoisy"] for f in per_frame)
    auto_ok = sum(f["autoOverNone"] <= EXPOSURE_AUTO_TARGET for f in per_frame)
    n = len(per_frame)
    lines += ["", "## Targets (issue 26)", "",
              f"- worst stop within {EXPOSURE_SPREAD_TARGET}x of the best stop: **{spread_ok} of {n}** frames",
              f"- no stop worse than the noisy input: **{noisy_ok} of {n}**",
              f"- `auto` as rendered at most {EXPOSURE_AUTO_TARGET - 1:.0%} worse than `none`: **{auto_ok} of {n}**",
              "", "## Per frame", "",
              "| frame | spp | best stop (relMSE) | worst stop (relMSE) | worst / best | stops worse than noisy | "
              "auto / none |", "|---|---|---|---|---|---|---|"]
    for f in per_frame:
        lines.append(f"| {f['scene']} | {f['spp']} | {f['best']:+d} ({f['bestRelMSE']:.4g}) | {f['worst']:+d} "
                     f"({f['worstRelMSE']:.4g}) | {f['spread']:.2f} | "
                     f"{', '.join(f'{s:+d}' for s in f['worseThanNoisy']) or 'none'} | {f['autoOverNone']:.3f} |")
    return "\n".join(lines) + "\n"


COLD_METHOD = "KPCN, one image from the command line"


def command_line_denoise(layers: dict[str, np.ndarray], spp: int, weights: str) -> tuple[np.ndarray, float]:
    """What a user pays for one image: `python denoiser.py --input=... --output=...` in a new process
    (interpreter start, imports, model load, tracing, denoising, writing), timed from outside, in a
    temporary folder (its files are not results: 4.6 MB at 256x256 once sat in docs/timing/).
    Returns (the denoised image it wrote, wall seconds)."""
    with tempfile.TemporaryDirectory(prefix="kpcn-command-line-") as folder:
        noisy, output = os.path.join(folder, "noisy.exr"), os.path.join(folder, "denoised.exr")
        exr.write_buffers(noisy, layers, {"kpcn.spp": int(spp)})
        script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "denoiser.py")
        start = time.perf_counter()
        subprocess.run([sys.executable, script, f"--input={noisy}", f"--output={output}", f"--weights={weights}"],
                       check=True, capture_output=True)
        seconds = time.perf_counter() - start
        return exr.read_buffers(output, required=("default",)).layers["default"], seconds


def error_against_time(scene_name: str, variant: int, max_spp: int, weights: str, output_dir: str,
                       width: int = 256, height: int = 256, reference_spp: int = 1024, seed: int = 0,
                       cold: bool = True, auto_exposure: bool = True) -> list[dict]:
    """Render seconds, denoise seconds and errors of noisy / KPCN / OIDN for spp = 1, 2, 4, ..., max_spp,
    and of NFOR (nfor_denoise) from NFOR_MIN_SPP spp on (the noisy renders carry the half buffers
    there: two passes, one a half), plus the noisy image at the spp costing as much as render + KPCN;
    writes timing.csv and timing.png.

    KPCN's time is the warm figure (model loaded, traced); with `cold`, also the command line's
    for one image (COLD_METHOD: a new process each time, command_line_denoise). auto_exposure: the
    datasets' exposure rule (kpcnlib.exposure.exposure_for of the reference), else exposure 1."""
    model, config = denoiser.load_model(weights, "auto")
    scene, camera, label = scenes.load(scene_name, variant=variant)
    reference = render.render_layers(scene, camera, width, height, reference_spp, render.AUTO,
                                     render.stream_seed(label, "reference", seed))["default"]
    # the exposure rule of the datasets (renderer/dataset.py): exact scaling by a power of two
    exposure = exposure_for(reference) if auto_exposure else 1.0
    reference = reference * exposure
    # warm-up: compile the render kernels and trace the network once
    warm = render.render_layers(scene, camera, width, height, 2, 2, 1)
    render.render_layers(scene, camera, width, height, 1, 2, 1, "moments")   # the 1-spp path's kernels too
    tiling.denoise_image(model, config, warm)
    rows = []

    def noisy_render(spp, half_buffers=False):
        # two passes for the variance where they divide spp, per-sample moments otherwise; the half
        # buffers NFOR needs are those two passes
        method = "passes" if spp >= 2 and spp % 2 == 0 else "moments"
        start = time.perf_counter()
        layers = render.render_layers(scene, camera, width, height, spp, 2, render.stream_seed(label, "noisy", spp, seed),
                                      method, half_buffers=half_buffers and method == "passes")
        seconds = time.perf_counter() - start
        return expose(layers, exposure), seconds

    spp_list = [2 ** i for i in range(int(np.log2(max_spp)) + 1)]
    per_spp = []
    for spp in spp_list:
        layers, render_seconds = noisy_render(spp, half_buffers=spp >= NFOR_MIN_SPP)
        halves = {name: layers.pop(name) for name in exr.HALF_BUFFER_LAYERS if name in layers}
        per_spp.append(render_seconds / spp)
        start = time.perf_counter()
        kpcn_image = tiling.denoise_image(model, config, layers, exposure="auto",
                                            converged_passthrough=tiling.passthrough_applies(True, spp))["default"]
        kpcn_seconds = time.perf_counter() - start
        oidn_image, oidn_seconds = oidn_denoise(layers)
        results = [("noisy", layers["default"], 0.0), ("KPCN", kpcn_image, kpcn_seconds),
                   ("OIDN", oidn_image, oidn_seconds)]
        if halves:
            results.append(("NFOR", *nfor_denoise(halves)))
        if cold:
            cold_image, cold_seconds = command_line_denoise(layers, spp, weights)
            results.append((COLD_METHOD, cold_image, cold_seconds))
        for method, image, seconds in results:
            rows.append({"scene": label, "spp": spp, "method": method, "renderSeconds": render_seconds,
                         "denoiseSeconds": seconds, "totalSeconds": render_seconds + seconds,
                         **metrics.all_metrics(image, reference)})
    seconds_per_spp = float(np.median(per_spp[len(per_spp) // 2:]))
    for row in [r for r in rows if r["method"] == "KPCN"]:
        equal_spp = max(1, int(round(row["totalSeconds"] / seconds_per_spp)))
        layers, render_seconds = noisy_render(equal_spp)
        rows.append({"scene": label, "spp": equal_spp, "method": f"noisy at KPCN's time ({row['spp']} spp)",
                     "renderSeconds": render_seconds, "denoiseSeconds": 0.0, "totalSeconds": render_seconds,
                     **metrics.all_metrics(layers["default"], reference)})
    make_folder(output_dir)
    _write_csv(os.path.join(output_dir, "timing.csv"), rows)
    _timing_plot(os.path.join(output_dir, "timing.png"), rows, label, cpu_description())
    return rows


def _timing_plot(path: str, rows: list[dict], label: str, cpu: str = "") -> None:
    figure, ax = plt.subplots(figsize=(6, 4.2))
    for method, style in (("noisy", "o-"), ("KPCN", "s-"), (COLD_METHOD, "s--"), ("OIDN", "^-"), ("NFOR", "d-")):
        points = sorted((r["totalSeconds"], r["relMSE"], r["spp"]) for r in rows if r["method"] == method)
        if not points:
            continue
        ax.loglog([p[0] for p in points], [p[1] for p in points], style, label=method)
        for t, e, spp in points:
            ax.annotate(str(spp), (t, e), fontsize=6, xytext=(2, 2), textcoords="offset points")
    ax.set_xlabel("seconds (render + denoise)")
    ax.set_ylabel("relMSE")
    ax.set_title(f"error against time: {label}\n{cpu or 'this CPU'}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    figure.tight_layout()
    with atomic_output(path, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=120)
    plt.close(figure)


COMMAND = Command("python -m reports.compare", __doc__)
COMMAND.flag("enum", "mode", "table", ["table", "timing", "exposure"], "table: metrics per test file; timing: "
             "error against time; exposure: the frames at other brightnesses (issue 26's sweep).")
COMMAND.flag("string", "inputDir", "data/test/input", "table, exposure: noisy buffer files.")
COMMAND.flag("string", "gtDir", "data/test/gt", "table, exposure: reference buffer files.")
COMMAND.flag("list", "spp", ["16"], "table, exposure: the sample counts of the files to compare (4,16,64).")
COMMAND.flag("integer", "imageSpp", 0, "table: the sample count of the per-scene images (0: the first of --spp).")
COMMAND.flag("string", "dpcnWeights", "auto", "table: DPCN weights as a fourth method ('auto': "
             "weights/dpcn.weights.h5 when it exists, '' for none).")
COMMAND.flag("list", "methods", ["all"], "table: the methods, of " + ",".join(METHODS) + " ('all': every one "
             "available, DPCN where --dpcnWeights gives weights; the noisy input is always in). NFOR needs the half "
             "buffers (render with --halfBuffers) and 2 spp or more; other frames get none.")
COMMAND.flag("list", "stops", [str(s) for s in EXPOSURE_STOPS], "exposure: the stops of the sweep (radiance x 2^stop).")
COMMAND.flag("string", "scene", "gallery", "timing: scene family or XML file.")
COMMAND.flag("integer", "variant", 0, "timing: variant of the family.")
COMMAND.flag("integer", "maxSpp", 64, "timing: the largest spp (a power of two).", lower_bound=1)
COMMAND.flag("integer", "size", 256, "timing: image side.", lower_bound=1)
COMMAND.flag("integer", "referenceSpp", 4096, "timing: reference spp (docs/convergence.json: gallery 4096).",
             lower_bound=1)
COMMAND.flag("boolean", "coldCommandLine", True, "timing: also time one image from the command line (a new "
             "process: start, imports, model load, tracing).")
COMMAND.flag("enum", "exposure", "auto", ["auto", "none"], "timing: the datasets' exposure rule, or exposure 1.")
COMMAND.flag("string", "weights", SHIPPED_WEIGHTS, "Weights (with <name>.config.json beside).")
COMMAND.flag("string", "output", "out/results", "Output folder.")


def main(command: Command, arguments: list[str]) -> int:
    f = command
    if f.mode == "table":
        dpcn = f.dpcnWeights
        if dpcn == "auto":
            dpcn = SHIPPED_DPCN if os.path.exists(SHIPPED_DPCN) else None
        try:
            spp = [int(v) for v in f.spp]
        except ValueError:
            raise UsageError(f"--spp={','.join(f.spp)}: sample counts, e.g. 4,16,64") from None
        if f.imageSpp and f.imageSpp not in spp:   # else no frame would match and no image be written
            raise UsageError(f"--imageSpp={f.imageSpp} is not one of --spp={','.join(f.spp)}")
        methods = None if f.methods == ["all"] else f.methods
        if methods is not None and (set(methods) - set(METHODS) or ("DPCN" in methods and not dpcn)):
            raise UsageError(f"--methods={','.join(f.methods)}: 'all' or some of {','.join(METHODS)} "
                             f"(DPCN needs --dpcnWeights or {SHIPPED_DPCN})")
        rows = results_table(f.inputDir, f.gtDir, spp, f.weights, f.output, dpcn_weights=dpcn or None,
                             image_spp=f.imageSpp or None, methods=methods)
        print(markdown_table(rows, cpu_description()))
    elif f.mode == "exposure":
        try:
            spp, stops = [int(v) for v in f.spp], tuple(int(v) for v in f.stops)
        except ValueError:
            raise UsageError(f"--spp={','.join(f.spp)} --stops={','.join(f.stops)}: whole numbers") from None
        exposure_robustness(f.inputDir, f.gtDir, spp, f.weights, f.output, stops)
        print(open(os.path.join(f.output, "exposure.md")).read())
    else:
        if f.maxSpp & (f.maxSpp - 1):   # before the model loads and the reference renders
            raise UsageError(f"--maxSpp={f.maxSpp} must be a power of two (the sample counts are 1, 2, 4, ..., maxSpp)")
        rows = error_against_time(f.scene, f.variant, f.maxSpp, f.weights, f.output, f.size, f.size, f.referenceSpp,
                                  cold=f.coldCommandLine, auto_exposure=f.exposure == "auto")
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
