"""What a training loop does around its steps: progress, TensorBoard summaries, validation, checkpoints.

denoiser.Trainer.train runs the paper's schedule one step at a time and hands every step to its
callbacks, in the order given: each callback does one thing every so many steps. `on_step(step,
losses)` comes after step `step` (1-based: the number of batches consumed so far) with its three
losses (diffuse, specular, final) and its two networks' gradient norms; `on_end(step)` once the loop has stopped without an error;
`close()` always, error or not.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np
import tensorflow as tf
from tqdm import tqdm

__all__ = ["StepTimes", "TrainingCallback", "ProgressBar", "Summaries", "Validation", "Checkpoints"]


@dataclasses.dataclass
class StepTimes:
    """Where the loop's time went: waiting for the first batch (filling the shuffle buffer, skipping
    the batches a resumed run has seen), waiting for the others, and computing steps."""

    start_wait: float = 0.0
    wait: float = 0.0
    compute: float = 0.0

    @property
    def wait_fraction(self) -> float:
        return self.wait / max(self.wait + self.compute, 1e-9)


class TrainingCallback:
    """A no-op: subclasses override what they need."""

    def on_step(self, step: int, losses: tuple[float, ...]) -> None:
        pass

    def on_end(self, step: int) -> None:
        pass

    def close(self) -> None:
        pass


class ProgressBar(TrainingCallback):
    """A tqdm bar over the schedule's steps; `describe` sets the text after it."""

    def __init__(self, total: int, initial: int, enabled: bool):
        self.bar = tqdm(total=total, initial=initial, desc="training", unit="step", disable=not enabled,
                        dynamic_ncols=True)

    def describe(self, text: str) -> None:
        self.bar.set_postfix_str(text)

    def on_step(self, step, losses):
        self.bar.update(1)

    def close(self):
        self.bar.close()


class Summaries(TrainingCallback):
    """Every `every` steps (and at the last): the mean losses since the previous summary, patches per
    second, the data-wait fraction and the training seconds so far, as TensorBoard scalars and as
    the progress bar's text."""

    def __init__(self, writer, every: int, total: int, batch_size: int, fine_tune_from: int, times: StepTimes,
                 train_seconds: Callable[[], float], progress: ProgressBar | None = None):
        self.writer, self.every, self.total, self.batch_size = writer, every, total, batch_size
        self.fine_tune_from, self.times, self.train_seconds, self.progress = fine_tune_from, times, train_seconds, progress
        self._restart()

    def _restart(self) -> None:
        self.window_start, self.window_steps, self.window_losses = time.perf_counter(), 0, 0.0

    def on_step(self, step, losses):
        self.window_steps += 1
        self.window_losses = self.window_losses + np.asarray(losses, np.float64)
        if step % self.every and step != self.total:
            return
        elapsed = time.perf_counter() - self.window_start
        rate = self.window_steps * self.batch_size / max(elapsed, 1e-9)
        mean = self.window_losses / self.window_steps   # the mean over the window, not one batch
        with self.writer.as_default(step=step):
            tf.summary.scalar("loss/diffuse", mean[0])
            tf.summary.scalar("loss/specular", mean[1])
            tf.summary.scalar("loss/final", mean[2])
            if len(mean) == 5:   # each network's gradient norm before clipping (--clipGradientNorm)
                tf.summary.scalar("gradient/diffuse_norm", mean[3])
                tf.summary.scalar("gradient/specular_norm", mean[4])
            tf.summary.scalar("speed/patches_per_second", rate)
            tf.summary.scalar("speed/data_wait_fraction", self.times.wait_fraction)
            # training seconds so far (across resumed calls): curves against time
            tf.summary.scalar("time/train_seconds", self.train_seconds())
        if self.progress is not None:   # %g: a diverging DPCN's final loss reaches 1e12 and more
            self.progress.describe(f"phase {1 if step <= self.fine_tune_from else 2} loss d={mean[0]:.5g} "
                                   f"s={mean[1]:.5g} f={mean[2]:.5g} {rate:.1f} patches/s "
                                   f"data wait {100 * self.times.wait_fraction:.1f}%")
        self._restart()

    def close(self):
        self.writer.flush()


class Validation(TrainingCallback):
    """Every `every` steps (and at the last): validate(writer, step), logged by it, one line printed."""

    def __init__(self, validate: Callable[..., dict], writer, every: int, total: int, verbose: bool):
        self.validate, self.writer, self.every, self.total, self.verbose = validate, writer, every, total, verbose

    def on_step(self, step, losses):
        if step % self.every and step != self.total:
            return
        v = self.validate(self.writer, step)
        if self.verbose:   # %g: a diverging DPCN's relMSE reaches 1e74
            tqdm.write(f"step {step} validation: relMSE {v['relMSE']:.4g} (ratio to noisy {v['relMSERatio']:.5g}); "
                       f"L1 diffuse {v['diffuse']:.4f} (noisy {v['diffuseNoisy']:.4f}), specular "
                       f"{v['specular']:.4f} (noisy {v['specularNoisy']:.4f})")


class Checkpoints(TrainingCallback):
    """A checkpoint every `every` steps and at the last; at the end, one of the last step when the
    call did any step since the previous checkpoint (a time-limited call keeps what it did)."""

    def __init__(self, save: Callable[[], str], every: int, total: int, start_step: int):
        self.save, self.every, self.total, self.start_step = save, every, total, start_step

    def on_step(self, step, losses):
        if step % self.every == 0 or step == self.total:
            self.save()

    def on_end(self, step):
        if step > self.start_step and step % self.every:
            self.save()
