"""Benchmark of the renderer: samples/s of the split integrator against Mitsuba's built-in `path`.

Both render the same scene, sensor (box filter) and spp in this process, best of `--repeats`
after a warm-up render that compiles the kernels. The split integrator writes every layer of
format §1 (beauty, diffuse, albedo, normal, depth; specular follows), also with per-sample
moments; `path` writes RGB only. Target (issue 3): at least 0.9x `path`'s samples/s.

Usage: python benchmarks/benchmark_renderer.py [--size=256] [--spp=64] [--repeats=3]
"""

import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from initialize import Command  # noqa: E402
from renderer import render, scenes  # noqa: E402


def samples_per_second(mi, scene, sensor, integrator, size, spp, repeats):
    np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=spp, seed=1))   # compile
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=spp, seed=2 + r))
        best = min(best, time.perf_counter() - start)
    return size * size * spp / best


COMMAND = Command("python benchmarks/benchmark_renderer.py", __doc__, tensorflow=False)
COMMAND.flag("integer", "size", 256, "Image side.", lower_bound=1)
COMMAND.flag("integer", "spp", 64, "Samples per pixel.", lower_bound=1)
COMMAND.flag("integer", "repeats", 3, "Timed renders per integrator (the best is reported).", lower_bound=1)
COMMAND.flag("list", "scenes", ["cornell/1", "caustics/1", "studio/1", "gallery/2"], "family/variant of each scene.")

def main(command: Command, arguments: list[str]) -> int:

    mi = render.mitsuba()
    integrators = {"path": mi.load_dict({"type": "path"}),
                   "split": mi.load_dict({"type": "kpcn_split_path"}),
                   "split+moments": mi.load_dict({"type": "kpcn_split_path", "moments": True})}
    print(f"renderer benchmark: {command.size}x{command.size}, {command.spp} spp, best of {command.repeats}, "
          f"Mitsuba {mi.__version__} {render.VARIANT}, {os.cpu_count()} cores")
    print(f"{'scene':<14}" + "".join(f"{name:>16}" for name in integrators) + f"{'split/path':>12}{'+moments/path':>15}")
    ratios = []
    for entry in command.scenes:
        family, variant = entry.split("/")
        scene, camera, _ = scenes.load(family, variant=int(variant))
        sensor = render.make_sensor(mi, camera, command.size, command.size, command.spp)
        rates = {name: samples_per_second(mi, scene, sensor, integrator, command.size, command.spp, command.repeats)
                 for name, integrator in integrators.items()}
        ratio, ratio_moments = rates["split"] / rates["path"], rates["split+moments"] / rates["path"]
        ratios.append(ratio)
        print(f"{entry:<14}" + "".join(f"{rates[n] / 1e6:>13.2f} M/s" for n in integrators)
              + f"{ratio:>12.2f}{ratio_moments:>15.2f}")
    print(f"geometric mean split/path: {np.exp(np.mean(np.log(ratios))):.2f} (target >= 0.9)")


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
