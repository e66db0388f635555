"""Benchmark of training and whole-image evaluation at full size on this machine, one run.

Training: the full KPCN (two 9-layer networks, k = 21, 65x65 patches, batch 5) in the precision
given, fed by the real pipeline (GZIP TFRecords -> parse -> shuffle -> batch -> prefetch) made from
synthetic buffer files; prints patches/s through both networks per phase and the share of time
spent waiting for data. Target (issue 5, 2-core CPU, mixed_bfloat16): >= 7 patches/s. Beside it,
the bare forward + backward of the two networks on the same batch (their convolution stacks on one
constant batch of network inputs, the gradient of a sum of their outputs, no kernel application,
loss, optimiser or data): training's patches/s over the bare figure is issue 31's training ratio
(target >= 0.9).

Validation: kpcnlib.validation.validate on the same records, eager at the training batch against
traced at utilities.VALIDATION_BATCH_SIZE (what training validates with).

Evaluation: denoise_image on a synthetic image at the default tile size; prints seconds and the
peak resident memory of the process (target: < 4 GB for any image size; tiles bound it).

Usage: python benchmarks/benchmark_training.py [--steps=40] [--precision=auto] [--evalSize=1024]
       [--evalTiles=256,512]   (--evalTiles=none: no evaluation figure)
"""

import os
import subprocess
import sys
import tempfile
import time

if __name__ == "__main__":   # a script: the repository on the path, TensorFlow's start-up lines quiet
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    import initialize

    initialize.quiet_start(sys.argv)

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

import denoiser  # noqa: E402
import model as kpcn  # noqa: E402
import utilities  # noqa: E402
from benchmarks.benchmark_network import cpu_model  # noqa: E402
from initialize import Command, Config, resolve_precision  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.validation import validate  # noqa: E402
from reports.stability import synthetic_frame  # noqa: E402


def peak_rss_gb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024 ** 2
    return float("nan")


COMMAND = Command("python benchmarks/benchmark_training.py", __doc__)
COMMAND.flag("integer", "steps", 40, "Measured steps per phase (after 5 warm-up steps).", lower_bound=1)
COMMAND.flag("enum", "precision", "auto", ["auto", "float32", "mixed_bfloat16"],
             "Keras dtype policy (auto: what this CPU runs fast, initialize.resolve_precision).")
COMMAND.flag("integer", "evalSize", 1024, "Side of the evaluated image.", lower_bound=1)
COMMAND.flag("list", "evalTiles", ["256", "512"], "Tile sizes of the evaluation figures (one process each); "
             "none: no evaluation figure.")
COMMAND.flag("integer", "evalTile", 256, "Internal: the tile size of an --evalOnly run.", lower_bound=1)
COMMAND.flag("boolean", "evalOnly", False, "Internal: only the evaluation figure, in this process.")

def bare_forward_backward_seconds(model, config: Config, steps: int, repeats: int = 3) -> float:
    """Seconds per step of the two networks' forward and backward passes alone: each FeedForward
    network on one constant batch of patch inputs [trainBatchSize, 65, 65, inputChannels] (the
    training patch), the gradient of the sum of its output with respect to its weights. What a
    training step cannot go below on this machine; the median of `repeats` runs of `steps`."""
    patch = config.patchSize
    x = tf.random.uniform([config.trainBatchSize, patch, patch, config.inputChannels])
    networks = (model.diffuseNetwork, model.specularNetwork)

    @tf.function
    def step(x):
        norms = []
        for network in networks:
            with tf.GradientTape() as tape:
                total = tf.reduce_sum(tf.cast(network(x, training=True), tf.float32))
            norms.append(tf.linalg.global_norm(tape.gradient(total, network.trainable_variables)))
        return norms

    [n.numpy() for n in step(x)]   # trace
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            [n.numpy() for n in step(x)]
        runs.append((time.perf_counter() - start) / steps)
    return float(np.median(runs))


def validation_seconds(model, config: Config) -> None:
    """Prints a validation's seconds on the benchmark's records (kpcnlib.validation.validate, as
    training runs it), eager at the training batch (how validation ran before its forward was
    traced) and traced at utilities.VALIDATION_BATCH_SIZE; each after one pass that warms it up."""
    figures = {}
    for label, eager, batch in (("eager, batches of the training's", True, config.trainBatchSize),
                                ("traced, batches of VALIDATION_BATCH_SIZE", False, utilities.VALIDATION_BATCH_SIZE)):
        batches = list(utilities.InputExr(config.outputDir, config, training=False, batchSize=batch)[0])
        tf.config.run_functions_eagerly(eager)
        try:
            validate(model, config, batches)   # warm-up: the trace (traced from the second call on)
            validate(model, config, batches)
            start = time.perf_counter()
            validate(model, config, batches)
            figures[label] = time.perf_counter() - start
        finally:
            tf.config.run_functions_eagerly(False)
        patches = sum(int(b["frame"].shape[0]) for b in batches)
        print(f"  validation, {label} ({batch}): {figures[label]:.1f} s for {patches} patches "
              f"({patches / figures[label]:.1f} patches/s)")
    eager, traced = figures.values()
    print(f"  validation: traced {eager / traced:.2f}x as fast as eager")


def main(command: Command, arguments: list[str]) -> int:
    if command.evalOnly:
        return evaluate_only(command)
    print(f"CPU: {cpu_model()}; precision {command.precision} -> {resolve_precision(command.precision)}")

    with tempfile.TemporaryDirectory() as tmp:
        for i in range(4):
            layers = synthetic_frame(256, 256, seed=i)
            exr.write_buffers(f"{tmp}/input/frame{i}.exr", layers)
            exr.write_buffers(f"{tmp}/gt/frame{i}.exr", layers)
        warm, steps = 5, command.steps
        config = Config.defaults(inputDir=f"{tmp}/input", gtDir=f"{tmp}/gt", outputDir=f"{tmp}/records",
                                 checkpointDir=f"{tmp}/run", precision=command.precision,
                                 numIterations=warm + steps + 1, fineTuneIterations=warm + steps + 1,
                                 summaryEvery=1000, checkpointEvery=100000)
        start = time.perf_counter()
        sidecar = utilities.GenerateTrainingData(config, progress=False)
        print(f"records: {sidecar['counts']['patches']} patches of 65x65 from 4 frames of 256x256 in "
              f"{time.perf_counter() - start:.1f} s")
        trainer = denoiser.Trainer(config)
        dataset, _ = utilities.InputExr(config.outputDir, config, shuffleBuffer=config.shuffleBuffer)
        print(f"training, full KPCN ({trainer.model.count_params():,} parameters), batch "
              f"{config.trainBatchSize}, {trainer.model.precision}, {trainer.replicas} replica(s)")
        bare = bare_forward_backward_seconds(trainer.model, config, max(3, steps // 4))
        print(f"  bare forward + backward of the two networks on the same batch: {bare * 1000:.0f} ms/step "
              f"({config.trainBatchSize / bare:.2f} patches/s; median of 3)")
        for phase in ("phase 1 (each network on its loss)", "phase 2 (joint fine-tuning)"):
            per_step, summary = trainer.seconds_per_step(dataset, warm, steps)
            seconds = per_step * steps
            print(f"  {phase}: {steps * config.trainBatchSize / seconds:.2f} patches/s "
                  f"({seconds / steps * 1000:.0f} ms/step), waiting for data "
                  f"{100 * summary['dataWaitSeconds'] / seconds:.1f}% of the time (target >= 7 patches/s; "
                  f"filling the shuffle buffer first took {summary['dataStartSeconds']:.1f} s); "
                  f"{bare / (seconds / steps):.2f}x the bare forward + backward's patches/s (target >= 0.9)")
        validation_seconds(trainer.model, config)

    # Evaluation in fresh processes, so the peak memory is that of evaluation alone.
    for tile in [t for t in command.evalTiles if t != "none"]:
        result = subprocess.run([sys.executable, __file__, "--evalOnly", f"--evalSize={command.evalSize}",
                                 f"--evalTile={tile}", f"--precision={command.precision}"],
                                capture_output=True, text=True)
        print(result.stdout.strip() or result.stderr[-2000:])


def evaluate_only(command):
    size = command.evalSize
    config = Config.defaults(precision=command.precision, tileSize=command.evalTile)
    model = kpcn.Denoiser(config)
    layers = synthetic_frame(size, size, seed=9)
    before = peak_rss_gb()
    tiling.denoise_image(model, config, layers)        # traces the tile function
    start = time.perf_counter()
    result = tiling.denoise_image(model, config, layers)
    seconds = time.perf_counter() - start
    print(f"evaluation {size}x{size}, tile {config.tileSize} (+{config.receptiveRadius} px overlap, "
          f"{result['tiles']} tiles): {seconds:.1f} s ({seconds / (size * size / 1e6):.1f} s/Mpx), "
          f"peak resident memory {peak_rss_gb():.2f} GB ({before:.2f} GB with the model and the buffers; "
          f"target < 4)")


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
