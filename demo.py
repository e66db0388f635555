r"""The main job (`make demo`): render a built-in scene, denoise it with the shipped KPCN, compare.

    python demo.py [--scene=gallery --variant=2 --spp=16 --referenceSpp=1024 --size=256 \
        --weights=weights/kpcn.weights.h5 --output=out/demo]

Writes to --output: noisy.exr and reference.exr (the renders), kpcn.exr / kpcn.png / kpcn.json
(denoiser.evaluate), oidn.exr, comparison.png (noisy | KPCN | OIDN | reference) and metrics.json
(format §5 metrics of each against the reference, and the seconds each step took).
The default scene is a variant of the `gallery` family, which the shipped model was not trained on.
"""

from __future__ import annotations

import json
import os
import sys
import time

import renderer

import initialize

renderer.mitsuba()   # the demo renders and denoises: Mitsuba's LLVM backend before TensorFlow loads
if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    initialize.quiet_start(sys.argv)

import denoiser  # noqa: E402  (the imports below load TensorFlow)
import metrics  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command  # noqa: E402
from kpcnlib import exr, files  # noqa: E402
from renderer import render  # noqa: E402
from reports import compare  # noqa: E402

COMMAND = Command("python demo.py", __doc__)
COMMAND.flag("string", "scene", "gallery", "Built-in scene family or Mitsuba XML file.")
COMMAND.flag("integer", "variant", 2, "Variant of the family.")
COMMAND.flag("integer", "spp", 16, "Samples per pixel of the noisy render.", lower_bound=1)
COMMAND.flag("integer", "referenceSpp", 1024, "Samples per pixel of the reference.", lower_bound=1)
COMMAND.flag("integer", "size", 256, "Image side in pixels.", lower_bound=1)
COMMAND.flag("string", "weights", SHIPPED_WEIGHTS, "Shipped weights (config beside them).")
COMMAND.flag("string", "output", "out/demo", "Output folder.")


def run(scene: str, variant: int, spp: int, reference_spp: int, size: int, weights: str, output: str) -> dict:
    files.make_folder(output)
    seconds = {}
    paths = {name: os.path.join(output, f"{name}.exr") for name in ("noisy", "reference", "kpcn", "oidn")}
    # the renderer's own passes (render.AUTO): up to 4 of as equal sizes as spp allows, one render at 1 spp
    noisy = render.render_to_file(paths["noisy"], scene, spp, passes=render.AUTO, seed=1,
                                  width=size, height=size, variant=variant)
    seconds["render noisy"] = noisy["seconds"]
    print(f"rendered {scene}/{variant} at {spp} spp in {noisy['seconds']:.1f} s", flush=True)
    reference = render.render_to_file(paths["reference"], scene, reference_spp, passes=render.AUTO, seed=2,
                                      width=size, height=size, variant=variant)
    seconds["render reference"] = reference["seconds"]
    print(f"rendered the reference at {reference_spp} spp in {reference['seconds']:.1f} s", flush=True)

    report = denoiser.evaluate(paths["noisy"], paths["kpcn"], weights, paths["reference"])
    seconds["KPCN"] = report["seconds"]["featuresAndIO"] + report["seconds"]["network"]
    buffers = exr.read_buffers(paths["noisy"]).layers
    oidn_image, seconds["OIDN"] = compare.oidn_denoise(buffers)
    exr.write_buffers(paths["oidn"], {"default": oidn_image})
    reference_image = exr.read_buffers(paths["reference"], exr.REQUIRED_REFERENCE_LAYERS).layers["default"]
    kpcn_image = exr.read_buffers(paths["kpcn"], required=("default",)).layers["default"]
    images = {"noisy": buffers["default"], "KPCN": kpcn_image, "OIDN": oidn_image}
    errors = {label: metrics.all_metrics(image, reference_image) for label, image in images.items()}
    compare.comparison_png(os.path.join(output, "comparison.png"), {**images, "reference": reference_image}, errors)
    summary = {"scene": f"{scene}/{variant}", "spp": spp, "referenceSpp": reference_spp, "size": [size, size],
               "weights": weights, "metrics": errors, "seconds": seconds}
    files.write_text_atomic(os.path.join(output, "metrics.json"), json.dumps(summary, indent=2) + "\n")
    return summary


def main(command: Command, arguments: list[str]) -> int:
    f = command
    start = time.perf_counter()
    summary = run(f.scene, f.variant, f.spp, f.referenceSpp, f.size, f.weights, f.output)
    for label, e in summary["metrics"].items():
        print(f"  {label:<6} relMSE {e['relMSE']:.5f}  SSIM {e['SSIM']:.4f}  PSNR {e['PSNR']:.2f} dB")
    print(f"{f.output}/comparison.png and metrics.json written in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
