"""Which exposure rule evaluation should use (issue 26 item 2): candidate rules measured on frames as
they were rendered, against the rule the training data was exposed by.

    python -m reports.exposure_rules --inputDir=data/heldout/input --gtDir=data/heldout/gt \
        --spp=1,2,4,16,64 --output=docs/exposure_rules

The training frames were exposed by their *reference* (kpcnlib.exposure.exposure_for: the power of
two that brings the 90th-percentile luminance to about 0.8). Evaluation has only the noisy frame,
whose high percentiles noise and fireflies lift, most at a few spp. Each dataset frame is first
taken back to its brightness as rendered (its kpcn.exposure attribute undone), then each rule
chooses a factor from the noisy colour alone and the shipped KPCN denoises it there
(tiling.denoise_image, the output scaled back):

- percentile: the 90th percentile of the noisy luminance (today's `--exposure=auto`);
- block percentile: the same of the luminance averaged over 4x4 blocks (averaging keeps the mean
  and shrinks the noise, so the percentile comes nearer the reference's);
- median percentile: the same after a 3x3 median (a firefly is removed, an edge kept);
- geometric mean: Open Image Denoise's autoexposure (the geometric mean of 16x16 block means of
  luminance, blocks above 1e-8), brought to the key the training frames have on average;
- none: the frame as rendered;
- reference (an oracle, not a rule evaluation can use): the training data's rule on the reference.

Writes rules.csv (per frame and rule: factor, relMSE) and rules.md (per spp: the geometric mean of
relMSE, how often the rule picked the reference's factor, its worst frame against the oracle).
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":   # a command: Mitsuba (reports.compare imports the renderer) before TensorFlow
    import initialize
    import renderer

    renderer.mitsuba()
    initialize.quiet_start(sys.argv)

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

import denoiser  # noqa: E402
import metrics  # noqa: E402
import utilities  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command, UsageError  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.exposure import (EXPOSURE_LIMIT, EXPOSURE_PERCENTILE, EXPOSURE_TARGET, expose,  # noqa: E402
                              exposure_for, exposure_from_luminance, luminance)
from kpcnlib.files import make_folder, write_text_atomic  # noqa: E402
from reports.compare import _write_csv, geometric_mean  # noqa: E402

GEOMETRIC_MEAN_BLOCK = 16
GEOMETRIC_MEAN_FLOOR = 1e-8


def block_means(image: np.ndarray, block: int) -> np.ndarray:
    """H x W -> (H // block) x (W // block) means of block x block blocks (the rest cut off; the
    whole image when it is smaller than a block)."""
    h, w = image.shape
    if h < block or w < block:
        return np.array([[image.mean()]])
    h, w = h // block * block, w // block * block
    return image[:h, :w].reshape(h // block, block, w // block, block).mean(axis=(1, 3))


def geometric_mean_level(lum: np.ndarray) -> float:
    """Open Image Denoise's autoexposure level: the geometric mean of the 16x16 block means above 1e-8
    (0 for a black frame)."""
    blocks = block_means(lum, GEOMETRIC_MEAN_BLOCK)
    lit = blocks[blocks > GEOMETRIC_MEAN_FLOOR]
    return float(np.exp(np.mean(np.log(lit)))) if lit.size else 0.0


def power_of_two(target_over_level: float) -> float:
    if not target_over_level > 0 or not np.isfinite(target_over_level):
        return 1.0
    return float(2.0 ** np.clip(np.round(np.log2(target_over_level)), -EXPOSURE_LIMIT, EXPOSURE_LIMIT))


def rule_factors(noisy: np.ndarray, reference: np.ndarray, key: float) -> dict[str, float]:
    """Each candidate's factor for a frame (H x W x 3 noisy and reference colours as rendered)."""
    lum = luminance(noisy)
    return {
        "percentile": exposure_from_luminance(lum),
        "block percentile": exposure_from_luminance(block_means(lum, 4)),
        "median percentile": exposure_from_luminance(ndimage.median_filter(lum, size=3, mode="reflect")),
        "geometric mean": power_of_two(key / geometric_mean_level(lum)) if geometric_mean_level(lum) > 0 else 1.0,
        "none": 1.0,
        "reference": exposure_for(reference),
    }


def training_key(references: list[np.ndarray]) -> float:
    """The geometric-mean level the training rule gives frames on average: the geometric mean over
    the references (each exposed by the training rule) of their geometric_mean_level."""
    levels = [geometric_mean_level(luminance(expose({"default": r}, exposure_for(r))["default"])) for r in references]
    return float(np.exp(np.mean(np.log([v for v in levels if v > 0]))))


def measure(input_dir: str, gt_dir: str, spps: list[int], weights: str, output_dir: str) -> list[dict]:
    model, config = denoiser.load_model(weights, "auto")
    pairs = [(n, r) for n, r in utilities.list_frames(input_dir, gt_dir)
             if any(n.endswith(f"_{spp}spp.exr") for spp in spps)]
    references = {}
    for _, reference_path in pairs:
        if reference_path not in references:
            reference = exr.read_buffers(reference_path)
            references[reference_path] = reference.layers["default"] / float(reference.attributes.get("kpcn.exposure", 1.0))
    key = training_key(list(references.values()))
    rows = []
    for noisy_path, reference_path in pairs:
        noisy = exr.read_buffers(noisy_path)
        as_rendered = expose(noisy.layers, 1.0 / float(noisy.attributes.get("kpcn.exposure", 1.0)))
        reference = references[reference_path]
        spp = int(noisy.attributes.get("kpcn.spp", 0))
        passthrough = tiling.passthrough_applies(True, noisy.attributes)
        by_factor = {}
        for rule, factor in rule_factors(as_rendered["default"], reference, key).items():
            if factor not in by_factor:
                image = tiling.denoise_image(model, config, as_rendered, converged_passthrough=passthrough,
                                             exposure=factor)["default"]
                by_factor[factor] = metrics.relmse(image, reference)
            rows.append({"frame": os.path.basename(noisy_path), "spp": spp, "rule": rule, "factor": factor,
                         "relMSE": by_factor[factor], "noisyRelMSE": metrics.relmse(as_rendered["default"], reference)})
        print(os.path.basename(noisy_path), {r["rule"]: f"{r['factor']:g}:{r['relMSE']:.4f}" for r in rows[-6:]},
              flush=True)
    make_folder(output_dir)
    _write_csv(os.path.join(output_dir, "rules.csv"), rows)
    rules = list(dict.fromkeys(r["rule"] for r in rows))
    lines = [f"Exposure rules at evaluation (reports/exposure_rules.py): {len({r['frame'] for r in rows})} frames of "
             f"{input_dir}, each as rendered (its dataset exposure undone), the shipped KPCN. Per spp: geometric "
             f"mean of relMSE / the share of frames where the rule picked the reference's factor / the worst "
             f"frame's relMSE over the oracle's. Training rule: {EXPOSURE_PERCENTILE}th percentile of the "
             f"reference's luminance to {EXPOSURE_TARGET}; geometric-mean key {key:.4f} (the training frames' average).",
             "", "| spp | " + " | ".join(rules) + " |", "|---" * (1 + len(rules)) + "|"]
    for spp in sorted({r["spp"] for r in rows}):
        at = [r for r in rows if r["spp"] == spp]
        oracle = {r["frame"]: r["relMSE"] for r in at if r["rule"] == "reference"}
        oracle_factor = {r["frame"]: r["factor"] for r in at if r["rule"] == "reference"}
        cells = []
        for rule in rules:
            mine = [r for r in at if r["rule"] == rule]
            agree = np.mean([r["factor"] == oracle_factor[r["frame"]] for r in mine])
            worst = max(r["relMSE"] / oracle[r["frame"]] for r in mine)
            cells.append(f"{geometric_mean([r['relMSE'] for r in mine]):.5f} / {agree:.0%} / {worst:.2f}x")
        lines.append(f"| {spp} | " + " | ".join(cells) + " |")
    write_text_atomic(os.path.join(output_dir, "rules.md"), "\n".join(lines) + "\n")
    return rows


COMMAND = Command("python -m reports.exposure_rules", __doc__)
COMMAND.flag("string", "inputDir", "data/heldout/input", "Noisy frames (NAME_<spp>spp.exr).")
COMMAND.flag("string", "gtDir", "data/heldout/gt", "References (NAME.exr).")
COMMAND.flag("list", "spp", ["1", "2", "4", "16", "64"], "Sample counts to measure.")
COMMAND.flag("string", "weights", SHIPPED_WEIGHTS, "The model's weights.")
COMMAND.flag("string", "output", "docs/exposure_rules", "Folder of rules.csv and rules.md.")


def main(command: Command, arguments: list[str]) -> int:
    try:
        spp = [int(s) for s in command.spp]
    except ValueError:
        raise UsageError(f"--spp={','.join(command.spp)}: sample counts, e.g. 1,2,4,16,64") from None
    measure(command.inputDir, command.gtDir, spp, command.weights, command.output)
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
