"""Benchmark of the renderer: samples/s of the split integrator against Mitsuba's built-in `path`.

Both render the same scene, sensor (box filter) and spp in this process, best of `--repeats`
after a warm-up render that compiles the kernels. The split integrator writes every layer of
SPEC section 1 (beauty, diffuse, albedo, normal, depth; specular follows), also with per-sample
moments; `path` writes RGB only. Target (issue 3): at least 0.9x `path`'s samples/s.

Usage: python benchmarks/benchmark_renderer.py [--size=256] [--spp=64] [--repeats=3]
"""

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

import render  # noqa: E402
import scenes  # noqa: E402


def samples_per_second(mi, scene, sensor, integrator, size, spp, repeats):
    np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=spp, seed=1))   # compile
    best = float("inf")
    for r in range(repeats):
        start = time.perf_counter()
        np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=spp, seed=2 + r))
        best = min(best, time.perf_counter() - start)
    return size * size * spp / best


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenes", default="cornell/1,caustics/1,studio/1,gallery/2")
    args = parser.parse_args()

    mi = render.mitsuba()
    integrators = {"path": mi.load_dict({"type": "path"}),
                   "split": mi.load_dict({"type": "kpcn_split_path"}),
                   "split+moments": mi.load_dict({"type": "kpcn_split_path", "moments": True})}
    print(f"renderer benchmark: {args.size}x{args.size}, {args.spp} spp, best of {args.repeats}, "
          f"Mitsuba {mi.__version__} {render.VARIANT}, {os.cpu_count()} cores")
    print(f"{'scene':<14}" + "".join(f"{name:>16}" for name in integrators) + f"{'split/path':>12}{'+moments/path':>15}")
    ratios = []
    for entry in args.scenes.split(","):
        family, variant = entry.split("/")
        scene, camera, _ = scenes.load(family, variant=int(variant))
        sensor = render.make_sensor(mi, camera, args.size, args.size, args.spp)
        rates = {name: samples_per_second(mi, scene, sensor, integrator, args.size, args.spp, args.repeats)
                 for name, integrator in integrators.items()}
        ratio, ratio_moments = rates["split"] / rates["path"], rates["split+moments"] / rates["path"]
        ratios.append(ratio)
        print(f"{entry:<14}" + "".join(f"{rates[n] / 1e6:>13.2f} M/s" for n in integrators)
              + f"{ratio:>12.2f}{ratio_moments:>15.2f}")
    print(f"geometric mean split/path: {np.exp(np.mean(np.log(ratios))):.2f} (target >= 0.9)")


if __name__ == "__main__":
    main()
