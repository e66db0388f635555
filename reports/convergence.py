"""How many samples a reference needs, per scene family: the measured convergence of its renders.

    python -m reports.convergence [--families=cornell,caustics] [--variants=2] [--size=64] [--spp=256,1024]

For each family and variant, two independent renders at each sample count N (different seeds) give
the reference's own error without knowing the truth: for unbiased estimates A and B of the same
pixel, E[(A - B)^2] = 2 Var_N, so

    err(N) = mean( (A - B)^2 / 2 / (((A + B) / 2)^2 + 0.01) )

is the relMSE (metrics.relmse) a single N-spp render has against the converged image. Both renders
are exposed first as the dataset exposes a variant (renderer.dataset.exposure_for), since relMSE's
0.01 is absolute. Monte Carlo error falls as 1/N, so err(N) * N should be flat in N; where it grows
with N the error is dominated by rare bright paths (fireflies), which converge more slowly than 1/N
suggests. The suggested reference spp of a family is the smallest power of two N' >= minSpp with
err(N_max) * N_max / N' <= target (the largest variant's error decides), at most maxSpp.

Writes --output (JSON: per family and variant err(N), err*N; the suggestion) and prints a table.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

import metrics
from initialize import Command, UsageError
from kpcnlib.exposure import exposure_for
from kpcnlib.files import write_text_atomic
from renderer import render, scenes


COMMAND = Command("python -m reports.convergence", __doc__, tensorflow=False)
COMMAND.flag("list", "families", [], "Families to measure (default: every family of renderer/scenes.py).")
COMMAND.flag("integer", "variants", 2, "Variants per family.", lower_bound=1)
COMMAND.flag("integer", "firstVariant", 0, "Index of the first variant.", lower_bound=0)
COMMAND.flag("integer", "size", 64, "Width and height of the renders (small: a measurement, not a dataset).",
             lower_bound=8)
COMMAND.flag("list", "spp", ["256", "1024"], "Sample counts measured.")
COMMAND.flag("float", "target", 5e-4, "Largest acceptable relMSE of a reference against the converged image.")
COMMAND.flag("integer", "minSpp", 1024, "Smallest reference spp suggested.", lower_bound=1)
COMMAND.flag("integer", "maxSpp", 16384, "Largest reference spp suggested.", lower_bound=1)
COMMAND.flag("string", "output", "docs/convergence.json", "JSON file of the measurements and suggestions.")


def pair_error(a: np.ndarray, b: np.ndarray) -> float:
    """relMSE of one of two independent renders against the converged image, from their difference."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    # E[(A - B)^2] / 2 is one render's expected squared error; relMSE's denominator at their mean
    return float(np.mean(np.square(a - b) / 2 / metrics.relmse_denominator((a + b) / 2)))


def suggest_spp(errors: dict[int, float], target: float, min_spp: int, max_spp: int) -> int:
    """Smallest power of two N >= min_spp with err(N_max) * N_max / N <= target, capped at max_spp."""
    n_max = max(errors)
    needed = errors[n_max] * n_max / target
    spp = min_spp
    while spp < needed and spp < max_spp:
        spp *= 2
    return min(spp, max_spp)


def measure(family: str, variant: int, size: int, spp_list: list[int]) -> dict[int, float]:
    scene, camera, _ = scenes.load(family, variant=variant)
    errors, exposure = {}, None
    for spp in sorted(spp_list, reverse=True):
        renders = [render.render_layers(scene, camera, size, size, spp, 4 if spp % 4 == 0 else 1,
                                        render.stream_seed(family, variant, "convergence", spp, copy),
                                        "passes" if spp % 4 == 0 else "moments")["default"] for copy in (0, 1)]
        if exposure is None:   # from the largest count, as the dataset exposes by its reference
            exposure = exposure_for((renders[0] + renders[1]) / 2)
        errors[spp] = pair_error(renders[0] * exposure, renders[1] * exposure)
    return errors


def main(command: Command, arguments: list[str]) -> int:
    try:   # every flag checked before the first render
        spp_list = sorted(int(s) for s in command.spp)
    except ValueError:
        raise UsageError(f"--spp={','.join(command.spp)}: sample counts, e.g. 256,1024") from None
    if not spp_list or spp_list[0] < 1:
        raise UsageError(f"--spp={','.join(command.spp)}: sample counts of at least 1")
    if not command.target > 0:
        raise UsageError(f"--target={command.target}: a relMSE above 0")
    if command.minSpp > command.maxSpp:
        raise UsageError(f"--minSpp={command.minSpp} is above --maxSpp={command.maxSpp}")
    unknown = [f for f in command.families if f not in scenes.FAMILIES and not os.path.isfile(f)]
    if unknown:
        raise UsageError(f"--families: unknown {', '.join(unknown)} (a Mitsuba XML file or one of "
                         f"{', '.join(scenes.FAMILIES)})")
    render.mitsuba()
    families = command.families or list(scenes.FAMILIES)
    results = {"size": command.size, "spp": spp_list, "target": command.target, "families": {}}
    print(f"{'family':12} {'variant':>7} " + " ".join(f"{'err@' + str(n):>11}" for n in spp_list)
          + " " + " ".join(f"{'err*N@' + str(n):>11}" for n in spp_list))
    for family in families:
        per_variant = {}
        for variant in range(command.firstVariant, command.firstVariant + command.variants):
            errors = measure(family, variant, command.size, spp_list)
            per_variant[variant] = errors
            print(f"{family:12} {variant:7d} " + " ".join(f"{errors[n]:11.2e}" for n in spp_list) + " "
                  + " ".join(f"{errors[n] * n:11.3f}" for n in spp_list), flush=True)
        worst = max(per_variant.values(), key=lambda e: e[max(e)])
        results["families"][family] = {
            "variants": {str(v): {str(n): e for n, e in errors.items()} for v, errors in per_variant.items()},
            "referenceSpp": suggest_spp(worst, command.target, command.minSpp, command.maxSpp)}
    print("suggested reference spp: " + ", ".join(f"{f}={r['referenceSpp']}" for f, r in results["families"].items()))
    os.makedirs(os.path.dirname(os.path.abspath(command.output)), exist_ok=True)
    write_text_atomic(command.output, json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
