"""Benchmark of the network on this machine: prints figures and ratios measured in one run.

  kernel application (weighted_average, and ApplyKernel = crop + softmax + weighted_average) at
  1 Mpx with k = 21: seconds and peak memory against the size of its weights tensor;
  the CPU model, its bfloat16 features and what --precision=auto picks; how far the shipped model's
  output moves between the two precisions on one frame;
  the two-network forward pass per Mpx in float32 and mixed_bfloat16, each against the bare
  convolution stack of the same shapes (the ratio is the overhead of everything that is not
  convolution: casts, crop, softmax, kernel application, eq. 4).

Targets (issue 4, 2-core CPU): forward <= 10 s/Mpx in bfloat16; non-convolution <= 15% of it;
kernel application peak memory <= 1.5x its weights tensor.

Usage: python benchmarks/benchmark_network.py [--size=1000] [--float32Size=512] [--repeats=2]
Each memory figure is measured in a fresh subprocess: the peak resident set above the one with the
inputs allocated, first (compiling) call included.
"""

import json
import os
import subprocess
import sys
import threading
import time

if __name__ == "__main__":   # a script: the repository on the path, TensorFlow's start-up lines quiet
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import initialize

    initialize.quiet_start(sys.argv)

import keras  # noqa: E402
import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

import denoiser  # noqa: E402
import model as M  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command, Config, cpu_flags, resolve_precision  # noqa: E402
from kpcnlib import tiling  # noqa: E402
from reports.stability import synthetic_frame  # noqa: E402
from weighted_average import softmax_weighted_average, weighted_average  # noqa: E402

K = 21


def rss_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Peak resident set while the block runs, above the resident set when it started (5 ms samples)."""

    def __enter__(self):
        self.start = self.peak = rss_bytes()
        self.running = True
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()
        return self

    def _sample(self):
        while self.running:
            self.peak = max(self.peak, rss_bytes())
            time.sleep(0.005)

    def __exit__(self, *exc):
        self.running = False
        self.thread.join()
        self.peak = max(self.peak, rss_bytes())
        self.above = self.peak - self.start


def best_time(fn, repeats):
    """Best of `repeats` timed calls after one warm-up call (which compiles)."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), first


def kernel_inputs(size):
    """Inputs made by NumPy (float32 directly), so no freed temporaries sit in TensorFlow's
    allocator, where later allocations would reuse them unseen by the resident-set measurement."""
    rng = np.random.default_rng(0)
    image = tf.constant(rng.random((1, size + K - 1, size + K - 1, 3), dtype=np.float32))
    logits = tf.constant(rng.standard_normal((1, size + K - 1, size + K - 1, K * K), dtype=np.float32))
    return image, logits


def measure_kernel(size, which, implementation):
    """Run in a subprocess: time and peak memory of one kernel-application variant."""
    image, logits = kernel_inputs(size)
    if which == "weighted_average":
        weights = tf.constant(np.random.default_rng(1).random((1, size, size, K * K), dtype=np.float32))
        del logits
        fn = lambda: weighted_average(image, weights, implementation).numpy()  # noqa: E731
    else:  # model.ApplyKernel: crop + softmax + weighted_average
        fn = lambda: softmax_weighted_average(image, logits, implementation).numpy()  # noqa: E731
    weights_bytes = size * size * K * K * 4
    # The first call is inside the measurement: TensorFlow's allocator keeps freed blocks, so
    # later calls reuse them without growing the resident set.
    with PeakMemory() as memory:
        seconds, first = best_time(fn, 2)
    return {"seconds": seconds, "peak_above_inputs": memory.above, "weights_bytes": weights_bytes}


def bare_stack(model):
    """The two networks' Conv2D layers alone, traced: (diffuse input, specular input), each
    [B, H, W, 27], -> one value of each output (so nothing is left out, and nothing but the
    convolutions with their bias and ReLU is computed: no input clamp, kernel application, crop or
    cast), each layer SAME on all its pixels: issue 31's yardstick, the convolutions of the output
    pixels without overlap. (The networks' own last layers are VALID, model.FeedForward, which
    leaves out a border no output needs: on a tile's window they compute less than this.)"""
    stacks = [[layer for layer in net.layers if isinstance(layer, keras.layers.Conv2D)]
              for net in (model.diffuseNetwork, model.specularNetwork)]

    @tf.function
    def run(*inputs):
        outs = []
        for stack, x in zip(stacks, inputs):
            for layer in stack:   # every layer SAME (the networks' last ones are VALID: model.FeedForward)
                x = tf.cast(x, layer.compute_dtype)
                x = tf.nn.conv2d(x, tf.cast(layer.kernel, x.dtype), strides=1, padding="SAME")
                x = layer.activation(tf.nn.bias_add(x, tf.cast(layer.bias, x.dtype)))
            outs.append(tf.reduce_sum(x[:1, :1, :1, :1]))
        return outs

    return run


def forward_timings(size, precision, repeats):
    config = Config.defaults(precision=precision)
    denoiser = M.Denoiser(config)
    pad = size + K - 1
    data = {"diffInput": tf.random.uniform([1, pad, pad, 27]), "specInput": tf.random.uniform([1, pad, pad, 27]),
            "albedo": tf.random.uniform([1, pad, pad, 3])}
    full = tf.function(lambda d: denoiser(d)["final"])
    bare = bare_stack(denoiser)
    full_s, _ = best_time(lambda: full(data).numpy(), repeats)
    bare_s, _ = best_time(lambda: [o.numpy() for o in bare(data["diffInput"], data["specInput"])], repeats)
    mpx = size * size / 1e6
    return {"size": size, "full_s_per_mpx": full_s / mpx, "bare_s_per_mpx": bare_s / mpx,
            "overhead_fraction": (full_s - bare_s) / full_s}


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return "unknown CPU"


def precision_difference(size: int = 256) -> dict:
    """The shipped model's output on one frame in both precisions: how far bfloat16 moves pixels."""
    layers = synthetic_frame(size, size, seed=3)
    outputs = [tiling.denoise_image(*denoiser.load_model(SHIPPED_WEIGHTS, precision), layers)["default"]
               for precision in ("float32", "mixed_bfloat16")]
    difference = np.abs(outputs[1].astype(np.float64) - outputs[0])
    return {"max": float(difference.max()), "mean": float(difference.mean()), "peak": float(np.abs(outputs[0]).max())}


COMMAND = Command("python benchmarks/benchmark_network.py", __doc__)
COMMAND.flag("integer", "size", 1000, "Output side of the 1 Mpx figures.", lower_bound=64)
COMMAND.flag("integer", "float32Size", 512, "Output side of the float32 forward pass.", lower_bound=64)
COMMAND.flag("integer", "repeats", 2, "Timed repeats (the best is reported).", lower_bound=1)
COMMAND.flag("enum", "measure", None, ["weighted_average", "ApplyKernel"],
             "Internal: measure one kernel application in this process and print JSON.")
COMMAND.flag("enum", "implementation", None, ["native", "xla"], "Internal: the implementation --measure uses.")

def main(command: Command, arguments: list[str]) -> int:
    if command.measure:
        print(json.dumps(measure_kernel(command.size, command.measure, command.implementation)))
        return 0

    flags_of_cpu = cpu_flags()
    print(f"TensorFlow {tf.__version__}, {os.cpu_count()} CPUs, {cpu_model()}; bfloat16 hardware: "
          f"{', '.join(sorted({'amx_bf16', 'avx512_bf16'} & flags_of_cpu)) or 'none'} "
          f"(avx2: {'avx2' in flags_of_cpu}); --precision=auto runs {resolve_precision('auto')} here")
    mpx = command.size ** 2 / 1e6
    seconds = {}
    for which in ("weighted_average", "ApplyKernel"):
        for implementation in ("native", "xla"):
            out = subprocess.run([sys.executable, __file__, f"--size={command.size}", f"--measure={which}",
                                  f"--implementation={implementation}"], capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            seconds[which, implementation] = r["seconds"]
            print(f"{which:16s} {implementation:6s} {command.size}x{command.size} k={K}: {r['seconds'] / mpx:.3f} s/Mpx, "
                  f"peak memory above inputs {r['peak_above_inputs'] / 2**30:.2f} GiB = "
                  f"{r['peak_above_inputs'] / r['weights_bytes']:.2f}x the float32 weights tensor "
                  f"({r['weights_bytes'] / 2**30:.2f} GiB; target <= 1.5x)")
        print(f"{which:16s} native speed-up over xla: {seconds[which, 'xla'] / seconds[which, 'native']:.2f}x")

    for precision, size in (("mixed_bfloat16", command.size), ("float32", command.float32Size)):
        r = forward_timings(size, precision, command.repeats)
        print(f"forward {precision:15s} at {size}x{size}: two networks {r['full_s_per_mpx']:.2f} s/Mpx, "
              f"bare convolution stack {r['bare_s_per_mpx']:.2f} s/Mpx, ratio {r['full_s_per_mpx'] / r['bare_s_per_mpx']:.3f}, "
              f"non-convolution {100 * r['overhead_fraction']:.1f}% of the forward pass"
              + (" (targets: <= 10 s/Mpx, <= 15%)" if precision == "mixed_bfloat16" else ""))
    difference = precision_difference()
    print(f"shipped model, 256x256 synthetic frame: |mixed_bfloat16 - float32| output max {difference['max']:.4g}, "
          f"mean {difference['mean']:.3g} (values up to {difference['peak']:.3g})")


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
