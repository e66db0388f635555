"""Loss curves of a training run (from its TensorBoard logs) as a PNG.

    python -m reports.plot_training --checkpointDir=runs/kpcn --output=docs/training_curves.png
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

from initialize import Command, Config  # noqa: E402
from kpcnlib.errors import KpcnError  # noqa: E402
from kpcnlib.files import atomic_output  # noqa: E402


def read_scalars(log_dir: str) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of every scalar in the event files of log_dir (sorted by step). An
    events file whose last record is cut short (a run still writing it, or killed mid-write) gives
    the records before it."""
    scalars: dict[str, dict[int, float]] = {}
    files = sorted(os.path.join(log_dir, n) for n in os.listdir(log_dir) if "tfevents" in n)
    for path in files:
        try:
            for event in tf.compat.v1.train.summary_iterator(path):
                for value in event.summary.value:
                    if value.HasField("tensor") and not value.tensor.string_val:
                        scalars.setdefault(value.tag, {})[event.step] = float(tf.make_ndarray(value.tensor))
                    elif value.HasField("simple_value"):
                        scalars.setdefault(value.tag, {})[event.step] = value.simple_value
        except tf.errors.DataLossError:
            pass   # the partial record and anything after it: nothing whole is lost
    return {tag: sorted(points.items()) for tag, points in scalars.items()}


def power_law_trend(points: list[tuple[int, float]], share: float = 0.5) -> tuple[float, float] | None:
    """A straight line in log-log through the last `share` of (step, value) points (at least 3):
    (exponent b, coefficient a) of value = a * step^b, by least squares; None with too few points.
    What the curve says the next steps give, if it goes on as it went (it flattens, never steepens,
    in practice: an optimistic figure for a loss curve that is bending)."""
    points = [(s, v) for s, v in points if s > 0 and v > 0]
    tail = points[-max(3, int(round(len(points) * share))):]
    if len(tail) < 3:
        return None
    steps, values = np.log([p[0] for p in tail]), np.log([p[1] for p in tail])
    b, log_a = np.polyfit(steps, values, 1)
    return float(b), float(np.exp(log_a))


def plot(log_dir: str, output: str, fine_tune_start: int | None = None) -> None:
    scalars = read_scalars(log_dir)
    figure, (losses, validation, networks) = plt.subplots(1, 3, figsize=(16, 4))
    for tag in ("loss/diffuse", "loss/specular", "loss/final"):
        if tag in scalars:
            steps, values = map(np.array, zip(*scalars[tag]))
            window = max(1, len(values) // 50)
            smooth = np.convolve(values, np.ones(window) / window, mode="valid")
            losses.semilogy(steps, values, alpha=0.2)
            losses.semilogy(steps[window - 1:], smooth, label=f"{tag.split('/')[1]} (L1, training patches)",
                            color=losses.lines[-1].get_color())
    if "validation/relMSE_ratio_to_noisy" in scalars:
        # the figure reports.ship decides on, and its log-log trend to twice the steps
        points = scalars["validation/relMSE_ratio_to_noisy"]
        steps, values = zip(*points)
        validation.semilogy(steps, values, "o-", label="relMSE ratio to noisy (geometric mean per patch)")
        trend = power_law_trend(points)
        if trend:
            b, a = trend
            ahead = np.linspace(steps[len(steps) // 2], 2 * steps[-1], 50)
            validation.semilogy(ahead, a * ahead ** b, ":", color=validation.lines[-1].get_color(),
                                label=f"trend, step^{b:.2f}")
    elif "validation/relMSE" in scalars:
        steps, values = zip(*scalars["validation/relMSE"])
        validation.semilogy(steps, values, "o-", label="final image, validation patches")
    # Each network against its noisy input (what an identity kernel scores): a network whose curve
    # sits on the dashed one has stopped denoising.
    for name in ("diffuse", "specular"):
        if f"validation/{name}_L1" in scalars:
            steps, values = zip(*scalars[f"validation/{name}_L1"])
            networks.semilogy(steps, values, "o-", label=f"{name} network")
            steps, values = zip(*scalars[f"validation/{name}_L1_noisy_input"])
            networks.semilogy(steps, values, "--", color=networks.lines[-1].get_color(),
                              label=f"{name} noisy input")
    for ax, title in ((losses, "training loss"), (validation, "validation"),
                      (networks, "validation L1 per network")):
        if fine_tune_start is not None:
            ax.axvline(fine_tune_start, color="grey", linestyle="--", linewidth=0.8)
        ax.set_xlabel("step (batch of 5 patches)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    figure.tight_layout()
    with atomic_output(output, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=110)
    plt.close(figure)


COMMAND = Command("python -m reports.plot_training", __doc__)
COMMAND.flag("string", "checkpointDir", "runs/kpcn", "Training run folder (its logs/ are read).")
COMMAND.flag("string", "output", "docs/training_curves.png", "PNG to write.")


def main(command: Command, arguments: list[str]) -> int:
    log_dir = os.path.join(command.checkpointDir, "logs")
    if not os.path.isdir(log_dir):
        raise KpcnError(f"{log_dir}: no TensorBoard logs")
    config_path = os.path.join(command.checkpointDir, "config.json")
    start = Config.load(config_path).numIterations if os.path.exists(config_path) else None
    plot(log_dir, command.output, start)
    print(f"wrote {command.output}")
    ratio = read_scalars(log_dir).get("validation/relMSE_ratio_to_noisy", [])
    trend = power_law_trend(ratio)
    if trend:
        b, a = trend
        step = ratio[-1][0]
        print(f"validation relMSE ratio {ratio[-1][1]:.4f} at step {step}; the trend of the last half "
              f"(step^{b:.3f}) gives {a * (2 * step) ** b:.4f} at step {2 * step}")
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
