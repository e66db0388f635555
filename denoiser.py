r"""Training and whole-image evaluation (the release's denoiser.py).

    python denoiser.py --mode=data --inputDir=data/train/input --gtDir=data/train/gt --outputDir=data/records
    python denoiser.py --mode=train --outputDir=data/records [--validationDir=data/val_records] \
        --checkpointDir=runs/kpcn --numIterations=20000 --fineTuneIterations=2000
    python denoiser.py --input=NOISY.exr --output=out/OUT.exr [--reference=REF.exr] \
        [--weights=runs/kpcn/model.weights.h5] [--tileSize=256]     (--mode=evaluate, the shipped model)
    python denoiser.py --input='renders/*.exr' --output=out/denoised/ [--reference=renders/gt/]
    python denoiser.py --mode=export --output=out/kpcn.savedmodel [--weights=W] [--precision=float32]

Training follows the paper: phase 1 trains the diffuse and specular networks each on its own loss
(two Adam optimisers, `learningRate` and `specularLearningRate`), phase 2 fine-tunes both on the loss of the final image
(eq. 4) at `fineTuneLearningRate`; beyond the paper, `learningRateSchedule`, `warmupSteps` and
`clipGradientNorm` (learning_rate). The run folder holds the resolved config (config.json), the
checkpoints (tf.train.CheckpointManager: weights, optimiser states, step, training seconds),
TensorBoard logs (logs/) and, at the end, the exported model (model.weights.h5 +
model.config.json), which evaluation rebuilds the model from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import resource
import shutil
import sys
import tempfile
import time

if __name__ == "__main__":   # a command, not an import: --help and a bad flag answered before TensorFlow
    from initialize import DENOISER   # loads, and its start-up lines hidden (--verbose shows them)

    if (status := DENOISER.start(sys.argv)) is not None:
        sys.exit(status)

import keras  # noqa: E402  (the imports below load TensorFlow)
import tensorflow as tf  # noqa: E402
from tqdm import tqdm  # noqa: E402

import initialize  # noqa: E402
import metrics  # noqa: E402
import model as kpcn  # noqa: E402
import utilities  # noqa: E402
from initialize import DENOISER, Config  # noqa: E402
from kpcnlib import callbacks, frames  # noqa: E402
from kpcnlib.bands import BufferBands, band_writer  # noqa: E402
from kpcnlib.distribute import LOST_WORKER_ERRORS, is_chief, make_strategy  # noqa: E402
from kpcnlib.errors import DivergedError, KpcnError, RecordsError, TrainingError, WeightsError  # noqa: E402
from kpcnlib.export import ExportedDenoiser, export_saved_model  # noqa: E402
from kpcnlib.exr import check_same_size, read_buffers  # noqa: E402
from kpcnlib.files import atomic_output, file_digest, make_folder, write_text_atomic  # noqa: E402
from kpcnlib.tiling import (EvaluationOptions, FileSink, denoise_image, passthrough_applies,  # noqa: E402
                            resident_bytes, tile_for_memory)
from kpcnlib.validation import validate  # noqa: E402

__all__ = ["ARCHITECTURE_KEYS", "WEIGHTS_NAME", "CHECKPOINTS_NAME", "config_path_for_weights", "Trainer", "prepare_run_folder", "train",
           "load_model", "validate_weights", "evaluate", "evaluate_frames", "main"]

# Architecture values: a run folder, a checkpoint and a weights file belong to one set of these
# (networkInputs changes no shape, but what the first layer's weights are weights of).
ARCHITECTURE_KEYS = ("model", "numLayers", "numKernels", "kernelSize", "reconPatchSize", "inputChannels",
                     "outputChannels", "networkInputs")
WEIGHTS_NAME = "model.weights.h5"
CHECKPOINTS_NAME = "checkpoints"   # the folder of a run's training checkpoints


def weights_stem(weights: str) -> str:
    """weights/kpcn.weights.h5 -> weights/kpcn: the name its config and training record share."""
    return weights[:-len(".weights.h5")] if weights.endswith(".weights.h5") else os.path.splitext(weights)[0]


def config_path_for_weights(weights: str) -> str:
    return weights_stem(weights) + ".config.json"


# ================================================================================================
# Training
# ================================================================================================

def learning_rate(rate: float, steps: int, warmup: int = 0, schedule: str = "constant"):
    """The learning rate of one phase of `steps` steps, as its Adam optimiser takes it (a function
    of the optimiser's own step count, which starts at 0 with the phase).

    constant without warm-up: `rate` itself (the paper's recipe; a float, as the runs before these
    flags had). Otherwise Keras's CosineDecay: rate * n / warmup for the first `warmup` steps, then
    constant: `rate` (alpha = 1), or cosine: rate * (1 + cos(pi * (n - warmup) / (steps - warmup))) / 2
    for n = warmup ... steps - 1 (alpha = 0; it would reach 0 one step after the phase)."""
    if schedule == "constant" and warmup == 0:
        return rate
    return keras.optimizers.schedules.CosineDecay(
        initial_learning_rate=0.0 if warmup else rate, decay_steps=max(1, steps - warmup),
        alpha=1.0 if schedule == "constant" else 0.0,
        warmup_target=rate if warmup else None, warmup_steps=warmup)


def _gradients(tape: tf.GradientTape, loss: tf.Tensor, variables: list) -> list[tf.Tensor]:
    """The loss's gradients, zeros (not None) for a network it does not reach (the diffuse one under
    model.skips_diffuse_network), so that every optimiser step and gradient norm is as if it ran.
    (tape.gradient's unconnected_gradients=ZERO does not take Keras 3 variables.)"""
    gradients = tape.gradient(loss, variables)
    return [tf.zeros_like(v) if g is None else g for g, v in zip(gradients, variables, strict=True)]


class Trainer:
    """The paper's two-phase schedule over a tf.data stream of patch batches, resumable.

    state (in every checkpoint): both networks, three Adam optimisers (diffuse, specular,
    fine-tune), the global step (batches consumed) and the training seconds so far.
    """

    def __init__(self, config: Config, strategy: tf.distribute.Strategy | None = None):
        self.config = config
        self.strategy = strategy or make_strategy()
        self.replicas = self.strategy.num_replicas_in_sync
        # The default (no-op) strategy reads the dataset directly: its distributed iterator costs
        # ~15% of a full-size step on 2 cores.
        self.distributed = self.strategy is not tf.distribute.get_strategy()
        if config.trainBatchSize % self.replicas:
            raise TrainingError(f"--trainBatchSize ({config.trainBatchSize}) must be a multiple of the "
                                f"{self.replicas} replicas")
        with self.strategy.scope():
            self.model = kpcn.Denoiser(config)
            self.diffuse_vars = self.model.diffuseNetwork.trainable_variables
            self.specular_vars = self.model.specularNetwork.trainable_variables
            self.all_vars = self.diffuse_vars + self.specular_vars
            clip = config.clipGradientNorm or None
            phase_1, phase_2 = config.numIterations, config.fineTuneIterations
            self.diffuse_optimizer = keras.optimizers.Adam(
                learning_rate(config.learningRate, phase_1, config.warmupSteps, config.learningRateSchedule),
                global_clipnorm=clip, name="diffuse_adam")
            self.specular_optimizer = keras.optimizers.Adam(
                learning_rate(config.specularLearningRate or config.learningRate, phase_1, config.warmupSteps,
                              config.learningRateSchedule), global_clipnorm=clip, name="specular_adam")
            self.fine_tune_optimizer = keras.optimizers.Adam(
                learning_rate(config.fineTuneLearningRate, phase_2, 0, config.learningRateSchedule),
                global_clipnorm=clip, name="fine_tune_adam")
            # Built now, so a checkpoint restores their slots instead of deferring them.
            self.diffuse_optimizer.build(self.diffuse_vars)
            self.specular_optimizer.build(self.specular_vars)
            self.fine_tune_optimizer.build(self.all_vars)
            self.step = tf.Variable(0, dtype=tf.int64, trainable=False, name="step")
            self.seconds = tf.Variable(0.0, dtype=tf.float64, trainable=False, name="train_seconds")
        self.checkpoint = tf.train.Checkpoint(
            model=self.model, diffuse_optimizer=self.diffuse_optimizer, specular_optimizer=self.specular_optimizer,
            fine_tune_optimizer=self.fine_tune_optimizer, step=self.step, seconds=self.seconds)
        # Only the chief writes the run folder. A multi-worker save is collective, so the other
        # workers save too, each into a folder of its own that is removed at the end; all of them
        # restore from the chief's checkpoints (the run folder is on storage they share).
        self.chief = is_chief(self.strategy)
        self.checkpoint_dir = os.path.join(config.checkpointDir, CHECKPOINTS_NAME)
        self._worker_dir = None if self.chief else tempfile.mkdtemp(prefix="kpcn-worker-checkpoints-")
        # Five: a call ended by its time limit saves at its own step, and the three regular ones
        # before it (the experiment runner scores a run's last three) must survive one or two such ends.
        self.manager = tf.train.CheckpointManager(self.checkpoint, self._worker_dir or self.checkpoint_dir,
                                                  max_to_keep=5)
        self._component_step = tf.function(self._component_replica_step_distributed)
        self._fine_tune_step = tf.function(self._fine_tune_replica_step_distributed)

    # --- one step ---------------------------------------------------------------------------
    def _losses(self, batch):
        output = self.model(batch, training=True)
        f = self.config.errorFunc
        # the losses of linear colour, each patch weighed back to its rendered exposure if asked
        weights = (kpcn.exposure_loss_weights(batch["exposure"], f) if self.config.exposureNormalizedLoss
                   else None)
        if self.config.specularLoss == "linear":   # the specular colour itself, weighed like the diffuse
            specular = kpcn.Loss(utilities.exp_transform(output["specular"]),
                                 utilities.exp_transform(tf.cast(batch["specGt"], tf.float32)), f, weights)
        else:                                        # the paper's: of log colour, every patch alike
            specular = kpcn.Loss(output["specular"], batch["specGt"], f)
        return (kpcn.Loss(output["diffuse"], batch["diffGt"], f, weights), specular,
                kpcn.Loss(output["final"], batch["finalGt"], f, weights))

    def _component_replica_step(self, batch):
        """Phase 1: each network on its own loss. Per-replica mean losses, scaled so that the sum
        of the replicas' gradients is the gradient of the global mean. Returns the three losses and
        the global norms of the diffuse and the specular network's gradients before clipping (with
        several replicas, the mean of each replica's share)."""
        with tf.GradientTape() as tape:
            diffuse, specular, final = self._losses(batch)
            # one backward pass: the diffuse loss depends on the diffuse network alone and the
            # specular loss on the specular one, so the sum's gradient holds each loss's own
            scaled = (diffuse + specular) / self.replicas
        gradients = _gradients(tape, scaled, self.all_vars)
        n = len(self.diffuse_vars)
        diffuse_gradients, specular_gradients = gradients[:n], gradients[n:]
        self.diffuse_optimizer.apply_gradients(zip(diffuse_gradients, self.diffuse_vars))
        self.specular_optimizer.apply_gradients(zip(specular_gradients, self.specular_vars))
        return (diffuse, specular, final, tf.linalg.global_norm(diffuse_gradients),
                tf.linalg.global_norm(specular_gradients))

    def _fine_tune_replica_step(self, batch):
        """Phase 2: both networks on the loss of the final image (eq. 4). Returns the three losses
        and the norms of the gradient's diffuse and specular parts (as phase 1)."""
        with tf.GradientTape() as tape:
            diffuse, specular, final = self._losses(batch)
            scaled = final / self.replicas
        gradients = _gradients(tape, scaled, self.all_vars)
        self.fine_tune_optimizer.apply_gradients(zip(gradients, self.all_vars))
        n = len(self.diffuse_vars)
        return diffuse, specular, final, tf.linalg.global_norm(gradients[:n]), tf.linalg.global_norm(gradients[n:])

    def _reduce(self, per_replica):
        return [self.strategy.reduce(tf.distribute.ReduceOp.MEAN, x, axis=None) for x in per_replica]

    def _component_replica_step_distributed(self, batch):
        return self._reduce(self.strategy.run(self._component_replica_step, args=(batch,)))

    def _fine_tune_replica_step_distributed(self, batch):
        return self._reduce(self.strategy.run(self._fine_tune_replica_step, args=(batch,)))

    # --- the loop -----------------------------------------------------------------------------
    def restore(self) -> str | None:
        """Restore the latest checkpoint (None when there is none)."""
        latest = tf.train.latest_checkpoint(self.checkpoint_dir)   # the chief's, for every worker
        if latest:
            try:
                self.checkpoint.restore(latest).assert_existing_objects_matched()
            except (tf.errors.OpError, ValueError, AssertionError, IndexError, OSError) as e:   # truncated, missing
                reason = (getattr(e, "message", None) or str(e)).strip().splitlines()[0]
                raise TrainingError(f"{latest}: cannot be restored ({reason}); remove its files and its line in "
                                    f"{os.path.join(self.checkpoint_dir, 'checkpoint')} to resume from the one "
                                    "before") from e
        return latest

    def total_steps(self) -> int:
        return self.config.numIterations + self.config.fineTuneIterations

    def last_good_checkpoint(self) -> str:
        return tf.train.latest_checkpoint(self.checkpoint_dir) or "none (no checkpoint yet)"

    def save(self) -> str:
        """A checkpoint of the current step. A failed write (a full disk, a folder that went away)
        stops training with one line: TensorFlow names the checkpoint state only after a complete
        save, so the last good checkpoint is untouched and the same command resumes from it."""
        try:
            return self.manager.save(checkpoint_number=int(self.step.numpy()))
        except (tf.errors.ResourceExhaustedError, tf.errors.UnknownError, tf.errors.InternalError,
                tf.errors.NotFoundError, tf.errors.PermissionDeniedError, OSError) as e:
            message = getattr(e, "message", str(e)).splitlines()[0]
            raise TrainingError(f"{self.checkpoint_dir}: cannot write the checkpoint of step {int(self.step.numpy())} "
                                f"({message}); stopped, the last good checkpoint is {self.last_good_checkpoint()}; "
                                "free space (or restore the folder) and run the same command to resume") from None

    def train(self, dataset: tf.data.Dataset, validation: tf.data.Dataset | None = None,
              progress: bool = True, stop_after_steps: int | None = None) -> dict:
        """Run (or resume) the schedule. `dataset` yields global batches forever, in an order fixed
        by the seed; the batches a resumed run has already consumed are skipped.

        stop_after_steps: return after this many steps of this call (tests simulate a kill).
        Returns a summary: steps, patches, seconds, and losses (the last step's diffuse, specular and
        final losses, then the diffuse and specular gradient norms), among others.
        """
        config = self.config
        start_step, total = int(self.step.numpy()), self.total_steps()
        iterator = self._batches(dataset, start_step)
        writer = (tf.summary.create_file_writer(os.path.join(config.checkpointDir, "logs")) if self.chief
                  else tf.summary.create_noop_writer())
        times = callbacks.StepTimes()
        steps = self._callbacks(writer, validation, times, progress and self.chief, start_step)
        losses = (float("nan"),) * 3
        steps_this_call = 0
        session_start = time.perf_counter()
        seconds_before = float(self.seconds.numpy())
        try:
            while int(self.step.numpy()) < total:
                if stop_after_steps is not None and steps_this_call >= stop_after_steps:
                    break
                if config.maxTrainSeconds and time.perf_counter() - session_start > config.maxTrainSeconds:
                    break
                losses = self._one_step(iterator, times, first=steps_this_call == 0)
                self.step.assign_add(1)
                self.seconds.assign(seconds_before + time.perf_counter() - session_start)
                steps_this_call += 1
                for callback in steps:
                    callback.on_step(int(self.step.numpy()), losses)
        except LOST_WORKER_ERRORS as e:
            if self.replicas == 1 or not getattr(self.strategy, "cluster_resolver", None):
                raise
            raise TrainingError(
                f"a worker of the cluster stopped at step {int(self.step.numpy())} ({e.message.splitlines()[0]}); "
                f"restart every worker with the same command to resume from "
                f"{tf.train.latest_checkpoint(self.checkpoint_dir) or 'the start (no checkpoint yet)'}") from None
        finally:
            for callback in steps:
                callback.close()
        for callback in steps:
            callback.on_end(int(self.step.numpy()))
        if self._worker_dir:   # a non-chief worker's own checkpoints, needed only for the collective save
            shutil.rmtree(self._worker_dir, ignore_errors=True)
        return {"steps": int(self.step.numpy()), "patches": int(self.step.numpy()) * config.trainBatchSize,
                "seconds": float(self.seconds.numpy()), "losses": losses,
                "dataWaitSeconds": times.wait, "dataStartSeconds": times.start_wait, "computeSeconds": times.compute}

    def seconds_per_step(self, dataset: tf.data.Dataset, warm: int, timed: int) -> tuple[float, dict]:
        """Training seconds per step on this machine, data wait included: `warm` steps, then a call
        of timed + 1 steps, whose first step (refilling the shuffle buffer, dataStartSeconds) is not
        counted. Trains the model (a calibration runs on a copy of a run). Returns the seconds and
        the timed call's summary."""
        self.train(dataset, progress=False, stop_after_steps=warm)
        summary = self.train(dataset, progress=False, stop_after_steps=timed + 1)
        return (summary["dataWaitSeconds"] + summary["computeSeconds"] * timed / (timed + 1)) / timed, summary

    def _batches(self, dataset: tf.data.Dataset, start_step: int):
        """An iterator over the batches from `start_step` on."""
        remaining = dataset.skip(start_step)
        if not self.distributed:
            return iter(remaining)
        # Every worker reads the same stream and keeps its part of each global batch (DATA, not
        # FILE, sharding): the batches, and so the weights, are those of one process.
        options = tf.data.Options()
        options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
        return iter(self.strategy.experimental_distribute_dataset(remaining.with_options(options)))

    def _callbacks(self, writer, validation, times: callbacks.StepTimes, progress: bool,
                   start_step: int) -> list[callbacks.TrainingCallback]:
        """What happens around the steps, in this order: summaries, validation, checkpoints, progress."""
        config, total = self.config, self.total_steps()
        bar = callbacks.ProgressBar(total, start_step, progress)
        steps = [callbacks.Summaries(writer, config.summaryEvery, total, config.trainBatchSize, config.numIterations,
                                     times, lambda: float(self.seconds.numpy()), bar)]
        if validation is not None:
            steps.append(callbacks.Validation(lambda w, step: self.validate(validation, w, step), writer,
                                              config.validationEvery, total, progress))
        return steps + [callbacks.Checkpoints(self.save, config.checkpointEvery, total, start_step), bar]

    def _one_step(self, iterator, times: callbacks.StepTimes, first: bool) -> tuple[float, ...]:
        """Read the next batch and train on it (phase 1 or 2 by the step); the three losses (diffuse,
        specular, final) and the two networks' gradient norms."""
        config, step = self.config, int(self.step.numpy())
        t0 = time.perf_counter()
        try:
            batch = next(iterator)
        except (tf.errors.NotFoundError, tf.errors.PermissionDeniedError) as e:
            # the records went away mid-run (a shard is opened again at every epoch)
            raise TrainingError(
                f"{config.outputDir}: the records cannot be read any more at step {step} "
                f"({e.message.splitlines()[0]}); stopped, the last good checkpoint is "
                f"{self.last_good_checkpoint()}; run the same command to resume once they are back") from None
        t1 = time.perf_counter()
        step_fn = self._component_step if step < config.numIterations else self._fine_tune_step
        losses = tuple(float(x) for x in step_fn(batch))
        t2 = time.perf_counter()
        if first:
            times.start_wait = t1 - t0   # filling the shuffle buffer (and skipping seen batches)
        else:
            times.wait += t1 - t0
        times.compute += t2 - t1
        # What the step optimises must be finite: in phase 1 the two components' losses (the final
        # image's is only reported there: an untrained DPCN's exp(log colour) of 1e38 has an infinite
        # float32 squared error, and stopping on it would keep a DPCN from ever being trained), in
        # phase 2 the final one; and both gradient norms.
        optimised = (losses[0], losses[1]) if step < config.numIterations else (losses[2],)
        if not all(math.isfinite(x) for x in optimised + tuple(losses[3:])):
            raise DivergedError(
                f"non-finite loss or gradient at step {step} (diffuse {losses[0]}, specular {losses[1]}, final "
                f"{losses[2]}; gradient norms {losses[3]}, {losses[4]}); stopped without saving, the last good "
                f"checkpoint is {self.last_good_checkpoint()}", step)
        return losses

    def validate(self, validation: tf.data.Dataset, writer=None, step: int = 0) -> dict:
        """validate(self.model, ...): the metrics of module function `validate`, logged."""
        return validate(self.model, self.config, validation, writer, step)

    def export(self, path: str | None = None) -> str:
        """Write the weights (Keras .weights.h5) and the config beside them, atomically."""
        path = path or os.path.join(self.config.checkpointDir, WEIGHTS_NAME)
        with atomic_output(path, ".tmp.weights.h5") as tmp:
            os.remove(tmp)   # Keras refuses to overwrite nothing but writes a fresh file
            self.model.save_weights(tmp)
        self.config.save(config_path_for_weights(path))
        return path


def prepare_run_folder(config: Config) -> None:
    """Save the resolved config in the run folder; refuse a folder of another architecture."""
    path = os.path.join(config.checkpointDir, "config.json")
    if os.path.exists(path):
        previous = Config.load(path)
        different = {k: (getattr(previous, k), getattr(config, k)) for k in ARCHITECTURE_KEYS + ("seed", "trainBatchSize")
                     if getattr(previous, k) != getattr(config, k)}
        if different:
            raise TrainingError(f"{path}: this run folder was made with other settings (run, now): "
                                + ", ".join(f"--{k}={a} vs {b}" for k, (a, b) in different.items())
                                + "; use another --checkpointDir")
    config.save(path)


def train(config: Config, progress: bool = True, strategy=None, stop_after_steps: int | None = None) -> dict:
    """--mode=train: records in config.outputDir (and config.validationDir) -> run folder."""
    # The strategy first: a multi-worker one must configure TensorFlow before any op runs.
    strategy = strategy or make_strategy()
    # Open the records first: a run that cannot start must not touch the run folder.
    dataset, sidecar = utilities.InputExr(config.outputDir, config, training=True,
                                          shuffleBuffer=config.shuffleBuffer)
    validation = None
    if config.validationDir:   # its patches may be of another size than the training ones
        validation, _ = utilities.InputExr(config.validationDir,
                                           utilities.config_for_records(config.validationDir, config), training=False)
    if is_chief(strategy):   # before the Trainer: a run folder of another architecture is refused untouched
        prepare_run_folder(config)
    trainer = Trainer(config, strategy)
    resumed = trainer.restore()
    if not resumed and config.initWeights:
        if os.path.isdir(config.initWeights):
            raise TrainingError(f"--initWeights={config.initWeights} is an exported SavedModel, which holds no "
                                "trainable networks; give the .weights.h5 it was exported from")
        source, weights_config = load_model(config.initWeights)   # checks file, config and architecture
        different = [k for k in ARCHITECTURE_KEYS if getattr(weights_config, k) != getattr(config, k)]
        if different:
            raise TrainingError(f"{config.initWeights}: weights of another architecture ({', '.join(different)})")
        # --initNetworks=diffuse|specular: the other network keeps its fresh seeded initialisation.
        for name in ("diffuse", "specular") if config.initNetworks == "both" else (config.initNetworks,):
            network = f"{name}Network"
            getattr(trainer.model, network).set_weights(getattr(source, network).get_weights())
    if progress and trainer.chief:
        start = (f"resumed from {resumed}" if resumed
                 else f"from {config.initWeights} ({config.initNetworks})" if config.initWeights
                 else "from scratch")
        print(f"training on {sidecar['counts']['patches']} patches from {sidecar['counts']['frames']} frames, "
              f"{trainer.replicas} replica(s), {start}", flush=True)
    try:
        summary = trainer.train(dataset, validation, progress=progress, stop_after_steps=stop_after_steps)
    except tf.errors.DataLossError as e:
        # raises RecordsError naming the corrupted file, of the training or the validation records
        utilities.check_record_files(utilities.record_files(config.outputDir, config.dataName, config)[0])
        folders = config.outputDir
        if config.validationDir:
            validation_config = utilities.config_for_records(config.validationDir, config)
            utilities.check_record_files(utilities.record_files(config.validationDir, validation_config.dataName,
                                                                validation_config)[0])
            folders += f" or {config.validationDir}"
        raise RecordsError(f"{folders}: corrupted TFRecords ({e.message.splitlines()[0]})") from e
    # Export whenever training made progress, so a time-limited run also leaves usable weights;
    # training.json says whether the schedule is complete.
    summary["complete"] = summary["steps"] >= trainer.total_steps()
    summary["phase"] = 1 if summary["steps"] <= config.numIterations else 2
    if not trainer.chief:
        return summary
    summary["weights"] = trainer.export()
    write_text_atomic(os.path.join(config.checkpointDir, "training.json"),
                      json.dumps({k: v for k, v in summary.items() if k != "losses"}
                                 | {"losses": dict(zip(("diffuse", "specular", "final"), summary["losses"]))},
                                 indent=2) + "\n")
    return summary


# ================================================================================================
# Loading a model; validation of a weights file
# ================================================================================================

def load_model(weights: str, precision: str | None = None) -> tuple[kpcn.Denoiser, Config]:
    """Rebuild the model from the config saved beside a weights file, then load the weights.

    precision: run in this dtype policy ('auto', 'float32', 'mixed_bfloat16') instead of the one
    it was trained in (the variables are float32 either way). `weights` may also be the folder of
    a model exported with --mode=export (its precision is the one it was exported in)."""
    if os.path.isdir(weights):
        exported = ExportedDenoiser(weights)
        return exported, exported.config
    config_path = config_path_for_weights(weights)
    if not os.path.exists(weights):
        raise WeightsError(f"{weights}: no such weights file")
    if not os.path.exists(config_path):
        raise WeightsError(f"{weights}: no config beside the weights (expected {config_path})")
    config = Config.load(config_path)
    if precision:
        config = config.replace(precision=precision)
    denoiser = kpcn.Denoiser(config, initialise=False)   # every variable is read from the file next
    try:
        denoiser.load_weights(weights)
    except Exception as e:  # h5py / Keras raise several types for a file of another architecture
        raise WeightsError(f"{weights}: cannot be loaded into the {config.model} of {config_path} "
                         f"({str(e).splitlines()[0]})") from e
    return denoiser, config


def validate_weights(weights: str, validation_dir: str, per_patch: bool = False,
                     exposures: str | None = None) -> dict:
    """validate() of a weights file (its config beside it) on a folder of validation records;
    exposures: the stops every patch is seen at (--validationExposures; None: the config's)."""
    model, config = load_model(weights)
    if exposures is not None:
        config = config.replace(validationExposures=exposures)
    records_config = utilities.config_for_records(validation_dir, config)
    dataset, _ = utilities.InputExr(validation_dir, records_config, training=False)
    try:
        return validate(model, config, dataset, per_patch=per_patch)
    except tf.errors.DataLossError as e:   # name the file (tf.data does not)
        utilities.check_record_files(utilities.record_files(validation_dir, records_config.dataName, records_config)[0])
        raise RecordsError(f"{validation_dir}: corrupted TFRecords ({e.message.splitlines()[0]})") from e


# ================================================================================================
# Whole-image evaluation: one frame, or many with one model
# ================================================================================================

def evaluate(input_path: str, output_path: str, weights: str, reference_path: str | None = None,
             options: EvaluationOptions = EvaluationOptions(), loaded: tuple | None = None,
             weights_digest: str | None = None) -> dict:
    """--mode=evaluate: denoise one buffer file; writes OUT.exr, OUT.png and OUT.json. Returns the JSON.

    The noisy file is read a band of lines at a time (kpcnlib.bands.BufferBands) and OUT.exr written
    band by band, so memory depends on the tile size and the width, not on the height; OUT.png is
    a preview (every f-th pixel beyond PREVIEW_PIXELS). With a reference, the metrics need the
    denoised, noisy and reference colours whole (36 bytes per pixel). loaded: (model, config) of
    load_model, else the weights are loaded here in options.precision; the JSON says which
    precision ran. The JSON also records what the output was made from (input, its size and time,
    the weights' SHA-256), which evaluate_frames compares to skip a frame already done."""
    total_start = time.perf_counter()
    denoiser, config = loaded or load_model(weights, options.precision)
    noisy = BufferBands(input_path)
    height, width = noisy.shape
    passthrough = passthrough_applies(options.converged_passthrough, noisy.attributes)
    tile = options.tile_size or config.tileSize
    if options.max_memory_mb:
        try:
            tile = tile_for_memory(config.replace(tileSize=tile), width, options.max_memory_mb * 2 ** 20,
                                   resident_bytes())
        except ValueError as e:
            raise KpcnError(f"--maxMemoryMB={options.max_memory_mb} is too little for {input_path}: {e}") from None
    base = os.path.splitext(output_path)[0]
    attributes = {"kpcn.denoiser": f"{config.model} {os.path.basename(weights or '')}",
                  "kpcn.source": os.path.basename(input_path)}
    with band_writer(output_path, width, height, {"default": 3, "diffuse": 3, "specular": 3}, attributes) as write:
        sink = FileSink(write, height, width)
        result = denoise_image(denoiser, config, noisy, tile, options.progress,
                               converged_passthrough=passthrough, sink=sink, exposure=options.exposure,
                               strategy=options.strategy)
    frames.write_png_atomic(base + ".png", sink.preview)
    report = {
        "input": input_path, "output": output_path, "weights": weights, "model": config.model,
        "precision": denoiser.precision,
        "madeFrom": frames.made_from(input_path, weights_digest or (file_digest(weights) if weights else None),
                                     denoiser.precision, options.converged_passthrough, reference_path,
                                     options.exposure),
        "size": [width, height],
        "tiling": {"strategy": result["strategy"], "tileSize": tile, "overlap": config.receptiveRadius,
                   "tiles": result["tiles"], "tileInputShape": list(result["tileShape"])},
        "skippedComponents": result["skipped"],
        "tilesRun": result["tilesRun"], "tilesSkipped": result["tilesSkipped"],
        "convergedPassthrough": passthrough, "convergedPixels": result["convergedPixels"],
        "exposure": result["exposure"], "previewStep": sink.step,
        "nonFiniteInputValues": noisy.nonfinite,
        "seconds": {"featuresAndIO": result["featureSeconds"], "network": result["networkSeconds"]},
    }
    if reference_path:
        report["metrics"] = _metrics_against(reference_path, input_path, output_path, noisy.shape)
        report["reference"] = reference_path
    report["seconds"]["total"] = time.perf_counter() - total_start
    report["peakMemoryMB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # the process's, so far
    # Written last: a JSON beside the EXR and PNG means the frame is complete (each write is atomic).
    write_text_atomic(base + ".json", json.dumps(report, indent=2) + "\n")
    return report


def _metrics_against(reference_path: str, input_path: str, output_path: str, shape: tuple[int, int]) -> dict:
    """format §5 metrics of the denoised and the noisy colour against the reference."""
    reference = read_buffers(reference_path, ("default",))
    check_same_size(reference_path, reference.shape, input_path, shape)
    ref = reference.layers["default"]
    denoised = read_buffers(output_path, ("default",)).layers["default"]
    noisy_colour = read_buffers(input_path, ("default",)).layers["default"]
    return {"denoised": metrics.all_metrics(denoised, ref), "noisy": metrics.all_metrics(noisy_colour, ref)}


def evaluate_frames(inputs: list[str], output_dir: str, weights: str, reference: str | None = None,
                    options: EvaluationOptions = EvaluationOptions(), overwrite: bool = False,
                    progress: bool = True) -> dict:
    """Denoise every frame of `inputs` into output_dir/<name>.exr (+ .png, .json) with one model.

    reference: a folder of references, paired with each input as for training data
    (utilities.reference_for). A frame whose outputs were made from the same input, weights,
    precision, converged passthrough, exposure and reference (frames.made_from) is skipped (unless
    overwrite), so an interrupted batch resumes. A frame that cannot be read is reported and the
    others go on. Writes output_dir/summary.json after
    every frame: each frame's status (denoised, skipped, failed), seconds and relMSE, and the
    means over frames with a reference. progress: a bar over the frames (and the options' over
    each frame's tiles). Returns the summary."""
    make_folder(output_dir)
    loaded = load_model(weights, options.precision)
    precision = loaded[0].precision
    digest = file_digest(weights)
    summary_path = os.path.join(output_dir, "summary.json")
    entries = []
    with tqdm(inputs, desc="frames", unit="frame", disable=not progress or len(inputs) < 2) as bar:
        for noisy_path in bar:
            output_path = frames.output_for(noisy_path, output_dir)
            entry = {"input": noisy_path, "output": output_path}
            try:
                reference_path = utilities.reference_for(noisy_path, reference) if reference else None
                done = not overwrite and frames.frame_is_done(output_path, frames.made_from(
                    noisy_path, digest, precision, options.converged_passthrough, reference_path, options.exposure))
                if done:
                    with open(os.path.splitext(output_path)[0] + ".json") as f:
                        report = json.load(f)
                else:
                    report = evaluate(noisy_path, output_path, weights, reference_path, options, loaded, digest)
                entry |= {"status": "skipped" if done else "denoised", "seconds": report["seconds"]["total"]}
                if "metrics" in report:
                    entry["relMSE"] = {k: report["metrics"][k]["relMSE"] for k in ("denoised", "noisy")}
            except KpcnError as e:
                entry |= {"status": "failed", "error": str(e)}
                tqdm.write(f"error: {e}", file=sys.stderr)
            entries.append(entry)
            write_text_atomic(summary_path, json.dumps(frames.summarise(entries, weights, precision), indent=2) + "\n")
    return frames.summarise(entries, weights, precision)


# ================================================================================================
# Command line
# ================================================================================================

def main(command, arguments) -> int:
    """The modes of DENOISER's flags (initialize.py): the release's data, train and evaluate, and
    export (not in the release)."""
    config = Config.from_flags(command.flags)
    if command.threads:   # before TensorFlow's runtime starts (the first operation)
        tf.config.threading.set_intra_op_parallelism_threads(command.threads)
        tf.config.threading.set_inter_op_parallelism_threads(command.threads)
    if command.mode == "data":
        if not config.inputDir or not config.gtDir:   # training patches need their references
            raise initialize.UsageError("--mode=data needs --inputDir (noisy buffer files) and --gtDir (their references)")
        sidecar = utilities.GenerateTrainingData(config, framesPerShard=config.framesPerShard)
        counts = sidecar["counts"]
        print(f"{config.outputDir}: {counts['patches']} patches from {counts['frames']} frames in "
              f"{len(sidecar['shards'])} shards ({counts['blackPatchesDropped']} black patches dropped, "
              f"{counts['skippedFrames']} frames too small)")
    elif command.mode == "train":
        summary = train(config)
        print(f"{config.checkpointDir}: {summary['steps']} steps, {summary['patches']} patches, "
              f"{summary['seconds'] / 3600:.2f} h" + (f"; weights {summary['weights']}" if "weights" in summary else ""))
    elif command.mode == "export":
        weights = command.weights or initialize.SHIPPED_WEIGHTS
        output = command.output or "out/kpcn.savedmodel"
        if os.path.exists(output) and not command.overwrite:   # before the model loads
            raise initialize.UsageError(f"--output={output} exists; --overwrite replaces it")
        model, model_config = load_model(weights, command.precision)
        if isinstance(model, ExportedDenoiser):
            raise initialize.UsageError(f"--weights={weights} is already an exported model")
        export_saved_model(model, model_config, output)
        print(f"{output}: {model_config.model} exported from {weights} ({model.precision})")
    else:
        return _evaluate_command(command)
    return 0


def _evaluate_command(command) -> int:
    """--mode=evaluate: one file to one output, or a folder / glob of frames to a folder."""
    if not command.input:
        raise initialize.UsageError("--mode=evaluate needs --input=NOISY.exr (or a folder, or a glob)")
    weights = command.weights or initialize.SHIPPED_WEIGHTS
    if os.path.isdir(weights) and command.evaluation == "rows":   # before the model loads
        raise initialize.UsageError(f"--evaluation=rows: --weights={weights} is an exported model, which "
                                    "evaluates by tiles only (--evaluation=tiles or auto)")
    options = EvaluationOptions(tile_size=command.tileSize, max_memory_mb=command.maxMemoryMB or None,
                                precision=command.precision,
                                converged_passthrough=command.convergedPassthrough, exposure=command.exposure,
                                strategy=command.evaluation)
    if not frames.is_batch(command.input, command.output):
        output = command.output or "out/denoised.exr"
        if os.path.splitext(output)[1].lower() != ".exr":
            raise initialize.UsageError(f"--output={output}: an .exr file (or a folder, ending in {os.sep})")
        frames.refuse_replacing_inputs([(command.input, output)], command.reference)
        if os.path.exists(output) and not command.overwrite:
            raise initialize.UsageError(f"--output={output} exists; --overwrite replaces it")
        report = evaluate(command.input, output, weights, command.reference,
                          dataclasses.replace(options, progress=True))
        line = f"{output}: {report['size'][0]}x{report['size'][1]} in {report['seconds']['total']:.1f} s"
        if "metrics" in report:
            line += (f", relMSE {report['metrics']['denoised']['relMSE']:.5f} "
                     f"(noisy {report['metrics']['noisy']['relMSE']:.5f})")
        print(line)
        return 0
    output_dir = command.output or "out/denoised"
    # an existing folder is a folder whatever its name (one frame goes in as <input name>.exr)
    if os.path.splitext(output_dir)[1].lower() == ".exr" and not os.path.isdir(output_dir):
        raise initialize.UsageError(f"--input={command.input} names a folder or glob: --output must be a folder, "
                                    f"not {output_dir}")
    if command.reference and not os.path.isdir(command.reference):
        raise initialize.UsageError(f"--reference={command.reference}: for several frames, a folder of references")
    inputs = frames.resolve_inputs(command.input)
    pairs = [(path, frames.output_for(path, output_dir)) for path in inputs]
    frames.refuse_shared_outputs(pairs)
    frames.refuse_replacing_inputs(pairs, command.reference)
    summary = evaluate_frames(inputs, output_dir, weights, command.reference,
                              dataclasses.replace(options, progress=True), command.overwrite)
    counts = summary["counts"]
    line = (f"{output_dir}: {counts['denoised']} denoised, {counts['skipped']} already done, "
            f"{counts['failed']} failed in {summary['seconds']:.1f} s")
    if "meanRelMSE" in summary:
        line += (f"; mean relMSE {summary['meanRelMSE']['denoised']:.5f} "
                 f"(noisy {summary['meanRelMSE']['noisy']:.5f})")
    print(line)
    if counts["failed"]:
        raise KpcnError(f"{counts['failed']} of {len(summary['frames'])} frames failed "
                        f"(each named above; {os.path.join(output_dir, 'summary.json')})")
    return 0


if __name__ == "__main__":
    sys.exit(DENOISER.run(main, sys.argv))
