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
(eq. 4) at `fineTuneLearningRate`. The run folder holds the resolved config (config.json), the
checkpoints (tf.train.CheckpointManager: weights, optimiser states, step, training seconds),
TensorBoard logs (logs/) and, at the end, the exported model (model.weights.h5 +
model.config.json), which evaluation rebuilds the model from.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
import weakref

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

import initialize  # noqa: E402
import metrics  # noqa: E402
import model as kpcn  # noqa: E402
import utilities  # noqa: E402
from initialize import DENOISER, Config  # noqa: E402
from utilities import KpcnError, atomic_output, write_text_atomic  # noqa: E402

# Architecture values: a run folder, a checkpoint and a weights file belong to one set of these.
ARCHITECTURE_KEYS = ("model", "numLayers", "numKernels", "kernelSize", "reconPatchSize", "inputChannels",
                     "outputChannels")
WEIGHTS_NAME = "model.weights.h5"


class TrainingError(KpcnError, RuntimeError):
    """Training cannot go on (non-finite loss, a run folder of another architecture, ...)."""


class WeightsError(KpcnError, ValueError):
    """A weights file that cannot be loaded (missing, no config beside it, another architecture)."""


def config_path_for_weights(weights: str) -> str:
    base = weights[:-len(".weights.h5")] if weights.endswith(".weights.h5") else os.path.splitext(weights)[0]
    return base + ".config.json"


# ================================================================================================
# Distribution
# ================================================================================================

def make_strategy() -> tf.distribute.Strategy:
    """MultiWorkerMirrored when TF_CONFIG names a cluster, else Mirrored over the GPUs, else over the
    logical CPU devices when there are several (tests configure two), else the default strategy."""
    if os.environ.get("TF_CONFIG"):
        return tf.distribute.MultiWorkerMirroredStrategy()
    gpus = tf.config.list_logical_devices("GPU")
    if gpus:
        return tf.distribute.MirroredStrategy([d.name for d in gpus])
    cpus = tf.config.list_logical_devices("CPU")
    if len(cpus) > 1:
        return tf.distribute.MirroredStrategy([d.name for d in cpus])
    return tf.distribute.get_strategy()


def is_chief(strategy: tf.distribute.Strategy) -> bool:
    """Whether this process writes the run folder: every process but the non-chief workers of a
    multi-worker cluster (the chief, or worker 0 when the cluster names no chief)."""
    resolver = getattr(strategy, "cluster_resolver", None)
    if resolver is None or not resolver.task_type:
        return True
    if resolver.task_type == "chief":
        return True
    return resolver.task_type == "worker" and resolver.task_id == 0 and "chief" not in resolver.cluster_spec().as_dict()


# Errors of a collective op whose peer is gone (a worker killed, its machine lost).
LOST_WORKER_ERRORS = (tf.errors.UnavailableError, tf.errors.DeadlineExceededError, tf.errors.CancelledError,
                      tf.errors.AbortedError)


# ================================================================================================
# Training
# ================================================================================================

def _ldr_batch(images: tf.Tensor) -> tf.Tensor:
    return tf.pow(tf.clip_by_value(images, 0.0, 1.0), 1 / 2.2)


def crop_to_output(t: tf.Tensor, config: Config) -> tf.Tensor:
    """A patch batch [B, P, P, C] cut to the output region [B, P-k+1, P-k+1, C], as float32."""
    return kpcn.crop_to_valid(tf.cast(t, tf.float32), config.reconPatchSize)


def noisy_final(batch: dict, config: Config) -> tf.Tensor:
    """The noisy image of a batch on the output region (eq. 4 applied to the noisy components)."""
    c = config.outputChannels
    return kpcn.combine_components(crop_to_output(batch["diffInput"][..., :c], config),
                                  crop_to_output(batch["specInput"][..., :c], config),
                                  crop_to_output(batch["albedo"], config))


class Trainer:
    """The paper's two-phase schedule over a tf.data stream of patch batches, resumable.

    state (in every checkpoint): both networks, three Adam optimisers (diffuse, specular,
    fine-tune), the global step (batches consumed) and the training seconds so far.
    """

    def __init__(self, config: Config, strategy: tf.distribute.Strategy | None = None):
        import keras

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
            self.diffuse_optimizer = keras.optimizers.Adam(config.learningRate, name="diffuse_adam")
            self.specular_optimizer = keras.optimizers.Adam(config.specularLearningRate or config.learningRate,
                                                            name="specular_adam")
            self.fine_tune_optimizer = keras.optimizers.Adam(config.fineTuneLearningRate, name="fine_tune_adam")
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
        self.checkpoint_dir = os.path.join(config.checkpointDir, "checkpoints")
        self._worker_dir = None if self.chief else tempfile.mkdtemp(prefix="kpcn-worker-checkpoints-")
        self.manager = tf.train.CheckpointManager(self.checkpoint, self._worker_dir or self.checkpoint_dir,
                                                  max_to_keep=3)
        self._component_step = tf.function(self._component_replica_step_distributed)
        self._fine_tune_step = tf.function(self._fine_tune_replica_step_distributed)

    # --- one step ---------------------------------------------------------------------------
    def _losses(self, batch):
        output = self.model(batch, training=True)
        f = self.config.errorFunc
        return (kpcn.Loss(output["diffuse"], batch["diffGt"], f), kpcn.Loss(output["specular"], batch["specGt"], f),
                kpcn.Loss(output["final"], batch["finalGt"], f))

    def _component_replica_step(self, batch):
        """Phase 1: each network on its own loss. Per-replica mean losses, scaled so that the sum
        of the replicas' gradients is the gradient of the global mean."""
        with tf.GradientTape(persistent=True) as tape:
            diffuse, specular, final = self._losses(batch)
            scale = 1.0 / self.replicas
            scaled_diffuse, scaled_specular = diffuse * scale, specular * scale
        self.diffuse_optimizer.apply_gradients(zip(tape.gradient(scaled_diffuse, self.diffuse_vars), self.diffuse_vars))
        self.specular_optimizer.apply_gradients(zip(tape.gradient(scaled_specular, self.specular_vars),
                                                    self.specular_vars))
        del tape
        return diffuse, specular, final

    def _fine_tune_replica_step(self, batch):
        """Phase 2: both networks on the loss of the final image (eq. 4)."""
        with tf.GradientTape() as tape:
            diffuse, specular, final = self._losses(batch)
            scaled = final / self.replicas
        self.fine_tune_optimizer.apply_gradients(zip(tape.gradient(scaled, self.all_vars), self.all_vars))
        return diffuse, specular, final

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
            self.checkpoint.restore(latest).assert_existing_objects_matched()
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
        Returns a summary (steps, patches, seconds, last losses).
        """
        from tqdm import tqdm

        config = self.config
        start_step = int(self.step.numpy())
        total = self.total_steps()
        remaining = dataset.skip(start_step)
        if self.distributed:
            # Every worker reads the same stream and keeps its part of each global batch (DATA, not
            # FILE, sharding): the batches, and so the weights, are those of one process.
            options = tf.data.Options()
            options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
            remaining = remaining.with_options(options)
        iterator = iter(self.strategy.experimental_distribute_dataset(remaining) if self.distributed else remaining)
        writer = (tf.summary.create_file_writer(os.path.join(config.checkpointDir, "logs")) if self.chief
                  else tf.summary.create_noop_writer())
        progress = progress and self.chief
        bar = tqdm(total=total, initial=start_step, desc="training", unit="step", disable=not progress,
                   dynamic_ncols=True)
        wait = compute = start_wait = 0.0
        window_start, window_steps = time.perf_counter(), 0
        window_losses = np.zeros(3)   # summed over the steps since the last summary
        losses = (float("nan"),) * 3
        steps_this_call = 0
        session_start = time.perf_counter()
        seconds_before = float(self.seconds.numpy())
        try:
            while int(self.step.numpy()) < total:
                step = int(self.step.numpy())
                if stop_after_steps is not None and steps_this_call >= stop_after_steps:
                    break
                if config.maxTrainSeconds and time.perf_counter() - session_start > config.maxTrainSeconds:
                    break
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
                if steps_this_call == 0:
                    start_wait = t1 - t0   # filling the shuffle buffer (and skipping seen batches)
                else:
                    wait += t1 - t0
                compute += t2 - t1
                if not all(math.isfinite(x) for x in losses):
                    raise TrainingError(
                        f"non-finite loss at step {step} (diffuse {losses[0]}, specular {losses[1]}, final "
                        f"{losses[2]}); stopped without saving, the last good checkpoint is "
                        f"{self.last_good_checkpoint()}")
                self.step.assign_add(1)
                self.seconds.assign(seconds_before + time.perf_counter() - session_start)
                steps_this_call += 1
                window_steps += 1
                window_losses += losses
                step += 1
                if step % config.summaryEvery == 0 or step == total:
                    elapsed = time.perf_counter() - window_start
                    rate = window_steps * config.trainBatchSize / max(elapsed, 1e-9)
                    mean = window_losses / window_steps   # the mean over the window, not one batch
                    with writer.as_default(step=step):
                        tf.summary.scalar("loss/diffuse", mean[0])
                        tf.summary.scalar("loss/specular", mean[1])
                        tf.summary.scalar("loss/final", mean[2])
                        tf.summary.scalar("speed/patches_per_second", rate)
                        tf.summary.scalar("speed/data_wait_fraction", wait / max(wait + compute, 1e-9))
                        # training seconds so far (across resumed calls): curves against time
                        tf.summary.scalar("time/train_seconds", float(self.seconds.numpy()))
                    bar.set_postfix_str(f"phase {1 if step <= config.numIterations else 2} loss d={mean[0]:.4f} "
                                        f"s={mean[1]:.4f} f={mean[2]:.4f} {rate:.1f} patches/s "
                                        f"data wait {100 * wait / max(wait + compute, 1e-9):.1f}%")
                    window_start, window_steps, window_losses = time.perf_counter(), 0, np.zeros(3)
                if validation is not None and (step % config.validationEvery == 0 or step == total):
                    v = self.validate(validation, writer, step)
                    if progress:
                        bar.write(f"step {step} validation: relMSE {v['relMSE']:.4f} (ratio to noisy "
                                  f"{v['relMSERatio']:.4f}); L1 diffuse "
                                  f"{v['diffuse']:.4f} (noisy {v['diffuseNoisy']:.4f}), specular "
                                  f"{v['specular']:.4f} (noisy {v['specularNoisy']:.4f})")
                if step % config.checkpointEvery == 0 or step == total:
                    self.save()
                bar.update(1)
        except LOST_WORKER_ERRORS as e:
            if self.replicas == 1 or not getattr(self.strategy, "cluster_resolver", None):
                raise
            raise TrainingError(
                f"a worker of the cluster stopped at step {int(self.step.numpy())} ({e.message.splitlines()[0]}); "
                f"restart every worker with the same command to resume from "
                f"{tf.train.latest_checkpoint(self.checkpoint_dir) or 'the start (no checkpoint yet)'}") from None
        finally:
            bar.close()
            writer.flush()
        if int(self.step.numpy()) > start_step and int(self.step.numpy()) % config.checkpointEvery:
            self.save()   # a time-limited or interrupted call keeps what it did
        if self._worker_dir:   # a non-chief worker's own checkpoints, needed only for the collective save
            shutil.rmtree(self._worker_dir, ignore_errors=True)
        return {"steps": int(self.step.numpy()), "patches": int(self.step.numpy()) * config.trainBatchSize,
                "seconds": float(self.seconds.numpy()), "losses": losses,
                "dataWaitSeconds": wait, "dataStartSeconds": start_wait, "computeSeconds": compute}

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


# ================================================================================================
# Validation: per patch, then reduced (training logs it, reports.ship decides on it)
# ================================================================================================

# A patch's relMSE below this counts as this (a noise-free patch would make its ratio 0/0).
RATIO_FLOOR = 1e-6


def patch_errors(model, config: Config, batch: dict) -> tuple[dict[str, np.ndarray], dict]:
    """The errors of one batch of validation patches, one value per patch (arrays [B]), and the
    model's output (for images).

    "relMSE", "relMSENoisy": relMSE (format §5) of the final image (eq. 4) and of the noisy one, on
    the output region [B, P-k+1, P-k+1, 3]; "diffuse", "specular": each network's mean L1 in its own
    space (albedo-divided diffuse, log specular), "diffuseNoisy", "specularNoisy": the same of the
    noisy input, which is what an identity kernel gets."""
    c = config.outputChannels
    out = model(batch, training=False)
    reference = tf.cast(batch["finalGt"], tf.float32)
    errors = {}
    for key, image in (("relMSE", out["final"]), ("relMSENoisy", noisy_final(batch, config))):
        error = tf.square(tf.cast(image, tf.float32) - reference) / (tf.square(reference) + metrics.RELMSE_EPSILON)
        errors[key] = tf.reduce_mean(error, axis=[1, 2, 3]).numpy()
    for name, key in (("diffuse", "diff"), ("specular", "spec")):
        target = tf.cast(batch[f"{key}Gt"], tf.float32)
        errors[name] = tf.reduce_mean(tf.abs(tf.cast(out[name], tf.float32) - target), axis=[1, 2, 3]).numpy()
        noisy = crop_to_output(batch[f"{key}Input"][..., :c], config)
        errors[f"{name}Noisy"] = tf.reduce_mean(tf.abs(noisy - target), axis=[1, 2, 3]).numpy()
    return errors, out


def reduce_patch_errors(per_patch: dict[str, np.ndarray]) -> dict:
    """Means over the patches (equal sizes, so the mean over every pixel) of `patch_errors`' values,
    and "relMSERatio": the geometric mean over the patches of relMSE / relMSENoisy (each floored at
    RATIO_FLOOR), which no few bright or dark patches decide: the figure new weights must lower."""
    values = {name: float(np.mean(v)) if len(v) else float("nan") for name, v in per_patch.items()}
    ratio = np.maximum(per_patch["relMSE"], RATIO_FLOOR) / np.maximum(per_patch["relMSENoisy"], RATIO_FLOOR)
    values["relMSERatio"] = float(np.exp(np.mean(np.log(ratio)))) if len(ratio) else float("nan")
    values["patches"] = int(len(ratio))
    return values


def validate(model, config: Config, validation: tf.data.Dataset, writer=None, step: int = 0,
             per_patch: bool = False) -> dict:
    """Metrics over a validation set (reduce_patch_errors); with a writer, logs them and images of
    its first batch. per_patch: also return the per-patch arrays, under "perPatch".

    A network that does no better than its noisy input has stopped denoising (the first shipped
    specular network did, with a one-hot kernel): compare "diffuse" with "diffuseNoisy"."""
    collected: dict[str, list] = {}
    first = True
    for batch in validation:
        errors, out = patch_errors(model, config, batch)
        for name, v in errors.items():
            collected.setdefault(name, []).append(v)
        if first and writer is not None:
            with writer.as_default(step=step):
                tf.summary.image("validation/noisy", _ldr_batch(noisy_final(batch, config)), max_outputs=3)
                tf.summary.image("validation/denoised", _ldr_batch(out["final"]), max_outputs=3)
                tf.summary.image("validation/reference", _ldr_batch(tf.cast(batch["finalGt"], tf.float32)),
                                 max_outputs=3)
        first = False
    arrays = {name: np.concatenate(v) for name, v in collected.items()}
    if not arrays:
        raise TrainingError("the validation set has no patches")
    values = reduce_patch_errors(arrays)
    if writer is not None:
        with writer.as_default(step=step):
            tf.summary.scalar("validation/relMSE", values["relMSE"])
            tf.summary.scalar("validation/relMSE_ratio_to_noisy", values["relMSERatio"])
            for name in ("diffuse", "specular"):
                tf.summary.scalar(f"validation/{name}_L1", values[name])
                tf.summary.scalar(f"validation/{name}_L1_noisy_input", values[f"{name}Noisy"])
    return values | ({"perPatch": arrays} if per_patch else {})


def validate_weights(weights: str, validation_dir: str, per_patch: bool = False) -> dict:
    """validate() of a weights file (its config beside it) on a folder of validation records."""
    model, config = load_model(weights)
    dataset, _ = utilities.InputExr(validation_dir, config, training=False)
    return validate(model, config, dataset, per_patch=per_patch)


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
    if config.validationDir:
        validation, _ = utilities.InputExr(config.validationDir, config, training=False)
    if is_chief(strategy):   # before the Trainer: a run folder of another architecture is refused untouched
        prepare_run_folder(config)
    trainer = Trainer(config, strategy)
    resumed = trainer.restore()
    if not resumed and config.initWeights:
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
        files, _ = utilities.record_files(config.outputDir, config.dataName, config)
        utilities.check_record_files(files)   # raises RecordsError naming the corrupted file
        raise utilities.RecordsError(f"{config.outputDir}: corrupted TFRecords ({e.message.splitlines()[0]})") from e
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
# Whole-image evaluation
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
    denoiser = kpcn.Denoiser(config)
    try:
        denoiser.load_weights(weights)
    except Exception as e:  # h5py / Keras raise several types for a file of another architecture
        raise WeightsError(f"{weights}: cannot be loaded into the {config.model} of {config_path} "
                         f"({str(e).splitlines()[0]})") from e
    return denoiser, config


def reflect_index(index: np.ndarray, size: int) -> np.ndarray:
    """Symmetric (edge-repeating) reflection of any integer index into [0, size), as np.pad's
    'symmetric' mode, also for pads wider than the image (the reflection repeats)."""
    period = 2 * size
    index = np.mod(index, period)
    return np.where(index >= size, period - 1 - index, index)


def converged_pixels(layers: dict[str, np.ndarray]) -> np.ndarray:
    """H x W bool: pixels whose colour, diffuse and specular variances are all exactly zero while
    the colour is not (a directly seen constant emitter or background: every sample agreed). A
    black pixel with zero variance is not converged: at a few spp it is often a pixel that no path
    reached yet."""
    zero = lambda name: layers[name][..., 0] == 0 if name in layers else True  # noqa: E731
    lit = np.any(layers["default"] != 0, axis=-1) & np.all(np.isfinite(layers["default"]), axis=-1)
    return zero("defaultVariance") & zero("diffuseVariance") & zero("specularVariance") & lit


def passthrough_applies(requested: bool, spp: int) -> bool:
    """Whether the converged passthrough runs on a frame of `spp` samples: not at 1 spp, where a
    variance from second moments is 0 everywhere and nothing is known to be converged."""
    return requested and spp > 1


class ArraySource:
    """Whole-image layers (read_buffers) in the band interface of utilities.BufferBands."""

    def __init__(self, layers: dict[str, np.ndarray]):
        self.layers = layers
        self.shape = layers["diffuse"].shape[:2]

    def rows(self, y0: int, y1: int) -> dict[str, np.ndarray]:
        return {name: array[y0:y1] for name, array in self.layers.items()}

    def depth_scale(self) -> float:
        return utilities.depth_scale(self.layers["depth"])


class ExposedSource:
    """A band source with every emitter `factor` times brighter (utilities.expose)."""

    def __init__(self, source, factor: float):
        self.source, self.factor, self.shape = source, factor, source.shape

    def rows(self, y0: int, y1: int) -> dict[str, np.ndarray]:
        return utilities.expose(self.source.rows(y0, y1), self.factor)

    def depth_scale(self) -> float:
        return self.source.depth_scale()


EXPOSURES = ("auto", "none")
EXPOSURE_BAND = 256   # lines read at a time to measure a file's exposure


def exposure_of(source) -> float:
    """The exposure rule (utilities.exposure_for) on a source's noisy colour: whole arrays, or a
    file read band by band (one float32 luminance per pixel in memory)."""
    if isinstance(source, ArraySource):
        return utilities.exposure_for(source.layers["default"])
    height = source.shape[0]
    values = [utilities.luminance(source.rows(y, min(height, y + EXPOSURE_BAND), ("default",))["default"])
              .astype(np.float32) for y in range(0, height, EXPOSURE_BAND)]
    return utilities.exposure_from_luminance(np.concatenate(values))


class ArraySink:
    """Collects the bands of denoise_image's outputs into whole-image arrays."""

    KEYS = ("diffuse", "specular", "diffuseLinear", "specularLinear", "default")

    def __init__(self, height: int, width: int, channels: int):
        self.arrays = {key: np.zeros((height, width, channels), np.float32) for key in self.KEYS}

    def write(self, y: int, band: dict[str, np.ndarray]) -> None:
        for key in self.KEYS:
            self.arrays[key][y:y + band[key].shape[0]] = band[key]


def denoise_image(denoiser: kpcn.Denoiser, config: Config, layers, tile_size: int | None = None,
                  progress: bool = False, skip_empty: bool = True, converged_passthrough: bool = False,
                  sink=None, exposure: str | float = 1.0) -> dict:
    """Denoise a whole image of any size, tile by tile, a row of tiles at a time.

    layers: the noisy buffer file's layers (read_buffers), or a source of bands of them
    (utilities.BufferBands: read from the file as needed). The image is extended on every side by
    m = config.receptiveRadius pixels (28 by default) of symmetric reflection. Each output tile
    is computed from its input window grown by m, which holds every pixel the output depends on,
    so the tiled result equals the untiled one. The features of each window come from
    utilities.make_network_inputs on the window's buffers cut one pixel larger at the top and left
    (for the gradients, then dropped) with the whole image's depth scale: the same function and
    the same values as for training patches, and no whole-image feature arrays. All windows have
    one shape, so the network is traced once. Each row of tiles reads one band of tile + 2m + 1
    input lines and hands one band of `tile` output lines to `sink` (default: an ArraySink, whose
    arrays are returned), so with a band source and a file sink memory depends on the tile size
    and the width, not on the height.

    skip_empty (KPCN): a component whose transformed noisy colour is zero over the tile grown by
    the kernel radius k // 2 is not run on that tile: its output there is a kernel average of
    zeros, which is exactly zero. DPCN predicts the colour, so nothing proves its output zero, and
    it runs on every tile.
    converged_passthrough: pixels of converged_pixels keep their noisy value (both components and
    the final colour); a tile made only of them is not run.
    progress: a tqdm bar over the tiles (frames of more than one tile).
    exposure: the networks see the frame with every emitter this many times brighter (a power of
    two, utilities.expose), and the outputs are scaled back: "auto" chooses it by the datasets'
    rule from the noisy colour (exposure_of), so a frame reaches the networks at the brightness
    they were trained at; 1.0 or "none" leaves the frame as it is.
    Returns {"diffuse", "specular" (transformed spaces), "diffuseLinear", "specularLinear",
             "default" (linear), each H x W x 3 float32 (with the default sink); "exposure"; "skipped":
             components run on no tile, "tilesRun" / "tilesSkipped": per component,
             "convergedPixels", "tiles", "tileShape" (window h, w), "featureSeconds", "networkSeconds"}.
    """
    from tqdm import tqdm

    source = ArraySource(layers) if isinstance(layers, dict) else layers
    factor = exposure_of(source) if exposure == "auto" else 1.0 if exposure == "none" else float(exposure)
    if factor != 1.0:
        source = ExposedSource(source, factor)
    height, width = source.shape
    m, half, c = config.receptiveRadius, config.reconPatchSize // 2, config.outputChannels
    tile = tile_size or config.tileSize
    tile_h, tile_w = min(tile, height), min(tile, width)
    rows, cols = math.ceil(height / tile_h), math.ceil(width / tile_w)
    own_sink = sink is None
    sink = ArraySink(height, width, c) if own_sink else sink
    scale = source.depth_scale()
    networks = {"diffuse": ("diffInput", _component_function(denoiser, "diffuse", config)),
                "specular": ("specInput", _component_function(denoiser, "specular", config))}
    skip_empty = skip_empty and config.model == "KPCN"
    tiles_run = dict.fromkeys(networks, 0)
    converged_count = 0
    feature_seconds = network_seconds = 0.0
    f32 = lambda a: np.clip(a, -3.4e38, 3.4e38).astype(np.float32)  # noqa: E731
    bar = tqdm(total=rows * cols, desc="tiles", unit="tile", leave=False, disable=not progress or rows * cols < 2)
    for y in range(0, height, tile_h):
        start = time.perf_counter()
        h = min(tile_h, height - y)
        row_index = reflect_index(np.arange(y - m - 1, y + tile_h + m), height)
        top = int(row_index.min())
        band = source.rows(top, int(row_index.max()) + 1)
        local_rows = row_index - top
        output_rows = slice(y - top, y - top + h)
        converged = (converged_pixels({k: v[output_rows] for k, v in band.items()}) if converged_passthrough
                     else np.zeros((h, width), bool))
        converged_count += int(converged.sum())
        out = {name: np.zeros((h, width, c), np.float32) for name in networks}
        albedo = np.zeros((h, width, c), np.float32)
        feature_seconds += time.perf_counter() - start
        for x in range(0, width, tile_w):
            start = time.perf_counter()
            col_index = reflect_index(np.arange(x - m - 1, x + tile_w + m), width)
            window = {name: band[name][np.ix_(local_rows, col_index)] for name in utilities.REQUIRED_NOISY_LAYERS}
            features = utilities.make_network_inputs(window, config.specularVarianceMode, depth_scale=scale,
                                                         decomposition=config.decomposition)
            w = min(tile_w, width - x)
            inner = (slice(1 + m, 1 + m + h), slice(1 + m, 1 + m + w))   # the tile's output pixels in the window
            albedo[:, x:x + w] = features["albedo"][inner]
            tile_converged = converged[:, x:x + w]
            feature_seconds += time.perf_counter() - start
            start = time.perf_counter()
            for name, (key, component) in networks.items():
                colour = features[key][..., :c]
                # the colour every output pixel's kernel reads: the tile grown by k // 2
                support = colour[1 + m - half:1 + m + h + half, 1 + m - half:1 + m + w + half]
                if (skip_empty and not np.any(support)) or tile_converged.all():
                    result = np.zeros((h, w, c), np.float32)
                else:
                    valid = component(tf.constant(features[key][None, 1:, 1:])).numpy()[0]
                    result = valid[m - half:m - half + h, m - half:m - half + w]
                    tiles_run[name] += 1
                out[name][:, x:x + w] = np.where(tile_converged[..., None], colour[inner], result)
            network_seconds += time.perf_counter() - start
            bar.update(1)
        start = time.perf_counter()
        diffuse_linear = utilities.ApplyAlbedo(out["diffuse"].astype(np.float64), albedo.astype(np.float64))
        specular_linear = utilities.exp_transform(np.minimum(out["specular"].astype(np.float64), kpcn.MAX_LOG_SPECULAR))
        final = np.where(converged[..., None], band["default"][output_rows], diffuse_linear + specular_linear)
        if factor != 1.0:   # back to the frame's own brightness: exact for a power of two
            diffuse_linear, specular_linear, final = diffuse_linear / factor, specular_linear / factor, final / factor
            out = {"diffuse": out["diffuse"] / factor, "specular": utilities.log_transform(specular_linear)}
        sink.write(y, {"diffuse": f32(out["diffuse"]), "specular": f32(out["specular"]),
                       "diffuseLinear": f32(diffuse_linear), "specularLinear": f32(specular_linear),
                       "default": f32(final)})
        feature_seconds += time.perf_counter() - start
    bar.close()
    tiles = rows * cols
    result = {"exposure": factor, "skipped": [name for name in networks if not tiles_run[name]],
              "tilesRun": tiles_run, "tilesSkipped": {name: tiles - n for name, n in tiles_run.items()},
              "convergedPixels": converged_count, "tiles": tiles, "tileShape": (tile_h + 2 * m, tile_w + 2 * m),
              "featureSeconds": feature_seconds, "networkSeconds": network_seconds}
    return (sink.arrays | result) if own_sink else result


# network -> {settings: traced tile function}. Weak keys, and the functions hold the network only
# weakly, so a model that is no longer used is freed together with its traced functions.
_TILE_FUNCTIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _tile_function(network, config: Config):
    """One component on one tile: [1, h, w, 27] -> [1, h-k+1, w-k+1, 3] float32 (traced once per shape)."""
    settings = (config.model, config.reconPatchSize, config.outputChannels)
    functions = _TILE_FUNCTIONS.setdefault(network, {})
    if settings not in functions:
        network_ref = weakref.ref(network)

        @tf.function(reduce_retracing=True)
        def run(window):
            colour = window[..., :config.outputChannels]
            return kpcn.reconstruct_component(network_ref()(window, training=False), colour, config)
        functions[settings] = run
    return functions[settings]


def _component_function(denoiser, name: str, config: Config):
    """One component of a denoiser on one tile: [1, h, w, 27] -> [1, h-k+1, w-k+1, 3] float32."""
    if isinstance(denoiser, ExportedDenoiser):
        return denoiser.component(name)
    return _tile_function(getattr(denoiser, f"{name}Network"), config)


# ================================================================================================
# Export: a SavedModel that loads without this repository
# ================================================================================================

EXPORT_CONFIG = "kpcn.config.json"


def export_saved_model(model: kpcn.Denoiser, config: Config, path: str) -> str:
    """Write `model` as a TensorFlow SavedModel folder that TensorFlow alone can load and run
    (tf.saved_model.load; no code of this repository, no native op: kernel application is traced
    with the XLA implementation). Endpoints, all float32 NHWC, inputs as in docs/format.md §2:

      serve(diffInput [B, H, W, 27], specInput [B, H, W, 27], albedo [B, H, W, 3])
          -> {"diffuse", "specular" (transformed spaces), "final" (linear)}: [B, H-k+1, W-k+1, 3]
          (model.EvaluateNetwork and eq. 4; the outputs cover the central region)
      diffuse(window [B, H, W, 27]), specular(window [B, H, W, 27]) -> [B, H-k+1, W-k+1, 3]
          (one component network and its reconstruction, what denoise_image runs per tile)

    The folder also holds kpcn.config.json (the config, its precision resolved), which
    `--weights=FOLDER` rebuilds the tiling from. Written to a temporary folder, then renamed."""
    import keras
    from weighted_average import auto_implementation

    config = config.replace(precision=model.precision)
    # A fresh model with the weights, so the export does not depend on how the model was built
    # (e.g. under a training run's distribution strategy).
    weights = model.get_weights()
    model = kpcn.Denoiser(config)
    model.set_weights(weights)
    c = config.outputChannels
    features = lambda name, channels: tf.TensorSpec([None, None, None, channels], tf.float32, name=name)  # noqa: E731
    archive = keras.export.ExportArchive()
    archive.track(model)
    tmp = f"{path.rstrip(os.sep)}.tmp-export"
    shutil.rmtree(tmp, ignore_errors=True)
    with auto_implementation("xla"):
        archive.add_endpoint(
            "serve", lambda diffInput, specInput, albedo: model(
                {"diffInput": diffInput, "specInput": specInput, "albedo": albedo}, training=False),
            input_signature=[features("diffInput", config.inputChannels), features("specInput", config.inputChannels),
                             features("albedo", c)])
        def component(network):   # a closure: the endpoint's only argument is the window
            return lambda window: kpcn.reconstruct_component(network(window, training=False), window[..., :c], config)

        for name in ("diffuse", "specular"):
            archive.add_endpoint(name, component(getattr(model, f"{name}Network")),
                                 input_signature=[features("window", config.inputChannels)])
        try:
            # forward only: the hand-written gradients of weighted_average are not saved
            archive.write_out(tmp, options=tf.saved_model.SaveOptions(experimental_custom_gradients=False),
                              verbose=False)
        except OSError as e:
            raise utilities.OutputError(f"{path}: cannot write the SavedModel ({e})") from e
    config.save(os.path.join(tmp, EXPORT_CONFIG))
    if os.path.exists(path):
        shutil.rmtree(path)
    os.replace(tmp, path)
    return path


class ExportedDenoiser:
    """A model exported by export_saved_model, loaded with tf.saved_model.load, for denoise_image."""

    def __init__(self, path: str):
        config_path = os.path.join(path, EXPORT_CONFIG)
        if not os.path.exists(os.path.join(path, "saved_model.pb")):
            raise WeightsError(f"{path}: a folder, but not an exported model (no saved_model.pb)")
        if not os.path.exists(config_path):
            raise WeightsError(f"{path}: no {EXPORT_CONFIG} in the exported model")
        self.config = Config.load(config_path)
        self.precision = self.config.precision
        try:
            self.module = tf.saved_model.load(path)
        except Exception as e:  # TensorFlow raises several types for a damaged SavedModel
            raise WeightsError(f"{path}: cannot be loaded as a SavedModel ({str(e).splitlines()[0]})") from e

    def component(self, name: str):
        return getattr(self.module, name)

    def __call__(self, data: dict, training: bool = False) -> dict:
        return self.module.serve(diffInput=data["diffInput"], specInput=data["specInput"], albedo=data["albedo"])


def _write_png_atomic(path: str, image: np.ndarray) -> None:
    """The display image (format §5) as an 8-bit PNG (imageio: the denoiser needs no plotting library)."""
    import imageio.v3 as iio

    with atomic_output(path, ".tmp.png") as tmp:
        iio.imwrite(tmp, np.round(metrics.ldr(image[..., :3]) * 255).astype(np.uint8), extension=".png")


PREVIEW_PIXELS = 4_000_000   # OUT.png holds every f-th pixel of larger frames, f = ceil(sqrt(H W / this))


class FileSink:
    """denoise_image's output bands written to OUT.exr as they come (utilities.band_writer: layers
    default, diffuse, specular, linear), with a preview for OUT.png of at most PREVIEW_PIXELS."""

    def __init__(self, write, height: int, width: int):
        self._write = write
        self.step = max(1, math.ceil(math.sqrt(height * width / PREVIEW_PIXELS)))
        self.preview = np.zeros((math.ceil(height / self.step), math.ceil(width / self.step), 3), np.float32)

    def write(self, y: int, band: dict[str, np.ndarray]) -> None:
        self._write({"default": band["default"], "diffuse": band["diffuseLinear"], "specular": band["specularLinear"]})
        first = (-y) % self.step   # the first line of this band on the preview's grid
        rows = band["default"][first::self.step, ::self.step]
        self.preview[(y + first) // self.step:(y + first) // self.step + rows.shape[0]] = rows


def evaluate(input_path: str, output_path: str, weights: str, reference_path: str | None = None,
             tile_size: int | None = None, denoiser=None, config: Config | None = None,
             precision: str = "auto", progress: bool = False, weights_digest: str | None = None,
             converged_passthrough: bool = True, exposure: str = "auto") -> dict:
    """--mode=evaluate: denoise one buffer file; writes OUT.exr, OUT.png and OUT.json. Returns the JSON.

    The noisy file is read a band of lines at a time (utilities.BufferBands) and OUT.exr written
    band by band, so memory depends on the tile size and the width, not on the height; OUT.png is
    a preview (every f-th pixel beyond PREVIEW_PIXELS). With a reference, the metrics need the
    denoised, noisy and reference colours whole (36 bytes per pixel). precision: of a model loaded
    here (load_model); the JSON says which ran. The JSON also records what the output was made from
    (input, its size and time, the weights' SHA-256), which evaluate_frames compares to skip a frame
    already done."""
    total_start = time.perf_counter()
    if denoiser is None:
        denoiser, config = load_model(weights, precision)
    noisy = utilities.BufferBands(input_path)
    height, width = noisy.shape
    passthrough = passthrough_applies(converged_passthrough, noisy.attributes.get("kpcn.spp", 2))
    base = os.path.splitext(output_path)[0]
    attributes = {"kpcn.denoiser": f"{config.model} {os.path.basename(weights or '')}",
                  "kpcn.source": os.path.basename(input_path)}
    with utilities.band_writer(output_path, width, height, {"default": 3, "diffuse": 3, "specular": 3},
                               attributes) as write:
        sink = FileSink(write, height, width)
        result = denoise_image(denoiser, config, noisy, tile_size, progress, converged_passthrough=passthrough,
                               sink=sink, exposure=exposure)
    _write_png_atomic(base + ".png", sink.preview)
    report = {
        "input": input_path, "output": output_path, "weights": weights, "model": config.model,
        "precision": denoiser.precision,
        "madeFrom": _made_from(input_path, weights_digest or (file_digest(weights) if weights else None),
                               denoiser.precision, converged_passthrough,
                               reference_path, exposure),
        "size": [width, height],
        "tiling": {"tileSize": tile_size or config.tileSize, "overlap": config.receptiveRadius,
                   "tiles": result["tiles"], "tileInputShape": list(result["tileShape"])},
        "skippedComponents": result["skipped"],
        "tilesRun": result["tilesRun"], "tilesSkipped": result["tilesSkipped"],
        "convergedPassthrough": passthrough, "convergedPixels": result["convergedPixels"],
        "exposure": result["exposure"], "previewStep": sink.step,
        "nonFiniteInputValues": noisy.nonfinite,
        "seconds": {"featuresAndIO": result["featureSeconds"], "network": result["networkSeconds"]},
    }
    if reference_path:
        reference = utilities.read_buffers(reference_path, ("default",))
        if reference.shape != noisy.shape:
            raise utilities.BufferFileError(f"{reference_path}: {reference.shape[1]}x{reference.shape[0]}, "
                                            f"but {input_path} is {width}x{height}")
        ref = reference.layers["default"]
        denoised = utilities.read_buffers(output_path, ("default",)).layers["default"]
        noisy_colour = utilities.read_buffers(input_path, ("default",)).layers["default"]
        report["metrics"] = {"denoised": metrics.all_metrics(denoised, ref),
                             "noisy": metrics.all_metrics(noisy_colour, ref)}
        report["reference"] = reference_path
    report["seconds"]["total"] = time.perf_counter() - total_start
    # Written last: a JSON beside the EXR and PNG means the frame is complete (each write is atomic).
    write_text_atomic(base + ".json", json.dumps(report, indent=2) + "\n")
    return report


# ================================================================================================
# Batch evaluation: many frames, one model
# ================================================================================================

def file_digest(path: str) -> str:
    """SHA-256 of a file, or of every file of a folder with its relative name (the weights, or the
    exported model, an output was made with)."""
    digest = hashlib.sha256()
    files = [path] if not os.path.isdir(path) else sorted(
        os.path.join(folder, name) for folder, _, names in os.walk(path) for name in names)
    for file in files:
        if file != path:
            digest.update(os.path.relpath(file, path).encode() + b"\0")
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def _made_from(input_path: str, weights_digest: str | None, precision: str, converged_passthrough: bool,
               reference_path: str | None, exposure: str = "auto") -> dict:
    """What an output depends on: a frame whose recorded madeFrom equals this is already done."""
    status = os.stat(input_path)
    return {"input": os.path.abspath(input_path), "inputBytes": status.st_size, "inputMtimeNs": status.st_mtime_ns,
            "weightsSha256": weights_digest, "precision": precision, "convergedPassthrough": converged_passthrough,
            "exposure": exposure, "reference": os.path.abspath(reference_path) if reference_path else None}


def resolve_inputs(pattern: str) -> list[str]:
    """The noisy buffer files --input names: one file, every *.exr of a folder, or a glob; sorted."""
    if os.path.isdir(pattern):
        files = glob.glob(os.path.join(glob.escape(pattern), "*.exr"))
    elif glob.has_magic(pattern):
        files = [f for f in glob.glob(pattern) if os.path.isfile(f)]
    else:
        if not os.path.isfile(pattern):
            raise utilities.BufferFileError(f"{pattern}: no such file or folder")
        return [pattern]
    if not files:
        raise utilities.BufferFileError(f"{pattern}: no .exr file there" if os.path.isdir(pattern)
                                        else f"{pattern}: matches no file")
    return sorted(files)


def is_batch(pattern: str, output: str | None) -> bool:
    """Whether --input/--output ask for a folder of outputs (several frames, or a folder as --output)."""
    return (os.path.isdir(pattern) or glob.has_magic(pattern) or output is not None and
            (output.endswith(os.sep) or os.path.isdir(output)))


def output_for(noisy_path: str, output_dir: str) -> str:
    return os.path.join(output_dir, os.path.splitext(os.path.basename(noisy_path))[0] + ".exr")


def frame_is_done(output_path: str, made_from: dict) -> bool:
    """The outputs of a frame exist and were made from the same input, weights, precision and reference."""
    base = os.path.splitext(output_path)[0]
    if not all(os.path.exists(base + ext) for ext in (".exr", ".png", ".json")):
        return False
    try:
        with open(base + ".json") as f:
            return json.load(f).get("madeFrom") == made_from
    except (OSError, ValueError):
        return False   # unreadable: denoise again (the new JSON replaces it atomically)


def evaluate_frames(inputs: list[str], output_dir: str, weights: str, reference: str | None = None,
                    tile_size: int | None = None, precision: str = "auto", overwrite: bool = False,
                    progress: bool = True, converged_passthrough: bool = True, exposure: str = "auto") -> dict:
    """Denoise every frame of `inputs` into output_dir/<name>.exr (+ .png, .json) with one model.

    reference: a folder of references, paired with each input as for training data
    (utilities.reference_for). A frame whose outputs were made from the same input, weights,
    precision and reference is skipped (unless overwrite), so an interrupted batch resumes. A frame
    that cannot be read is reported and the others go on. Writes output_dir/summary.json after
    every frame: each frame's status (denoised, skipped, failed), seconds and relMSE, and the
    means over frames with a reference. Returns the summary."""
    from tqdm import tqdm

    utilities.make_folder(output_dir)
    denoiser, config = load_model(weights, precision)
    digest = file_digest(weights)
    summary_path = os.path.join(output_dir, "summary.json")
    frames = []
    bar = tqdm(inputs, desc="frames", unit="frame", disable=not progress or len(inputs) < 2)
    for noisy_path in bar:
        output_path = output_for(noisy_path, output_dir)
        entry = {"input": noisy_path, "output": output_path}
        try:
            reference_path = utilities.reference_for(noisy_path, reference) if reference else None
            done = not overwrite and frame_is_done(output_path, _made_from(
                noisy_path, digest, denoiser.precision, converged_passthrough, reference_path, exposure))
            if done:
                with open(os.path.splitext(output_path)[0] + ".json") as f:
                    report = json.load(f)
            else:
                report = evaluate(noisy_path, output_path, weights, reference_path, tile_size, denoiser, config,
                                  progress=progress, weights_digest=digest,
                                  converged_passthrough=converged_passthrough, exposure=exposure)
            entry |= {"status": "skipped" if done else "denoised", "seconds": report["seconds"]["total"]}
            if "metrics" in report:
                entry["relMSE"] = {k: report["metrics"][k]["relMSE"] for k in ("denoised", "noisy")}
        except KpcnError as e:
            entry |= {"status": "failed", "error": str(e)}
            tqdm.write(f"error: {e}", file=sys.stderr)
        frames.append(entry)
        write_text_atomic(summary_path, json.dumps(_summary(frames, weights, denoiser.precision), indent=2) + "\n")
    return _summary(frames, weights, denoiser.precision)


def _summary(frames: list[dict], weights: str, precision: str) -> dict:
    counts = {status: sum(f["status"] == status for f in frames) for status in ("denoised", "skipped", "failed")}
    summary = {"weights": weights, "precision": precision, "counts": counts,
               "seconds": sum(f.get("seconds", 0.0) for f in frames if f["status"] == "denoised")}
    measured = [f["relMSE"] for f in frames if "relMSE" in f]
    if measured:
        summary["meanRelMSE"] = {k: float(np.mean([m[k] for m in measured])) for k in ("denoised", "noisy")}
    return summary | {"frames": frames}


# ================================================================================================
# Command line
# ================================================================================================

def main(command, arguments) -> int:
    """The three modes of the release's denoiser.py (DENOISER's flags, initialize.py)."""
    if arguments:
        raise initialize.UsageError(f"unexpected arguments {arguments} (every option is a --flag)")
    config = Config.from_flags(command.flags)
    if command.mode == "data":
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
        model, model_config = load_model(weights, command.precision)
        if isinstance(model, ExportedDenoiser):
            raise initialize.UsageError(f"--weights={weights} is already an exported model")
        output = command.output or "out/kpcn.savedmodel"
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
    if not is_batch(command.input, command.output):
        output = command.output or "out/denoised.exr"
        if os.path.splitext(output)[1].lower() != ".exr":
            raise initialize.UsageError(f"--output={output}: an .exr file (or a folder, ending in {os.sep})")
        report = evaluate(command.input, output, weights, command.reference, command.tileSize,
                          precision=command.precision, progress=True,
                          converged_passthrough=command.convergedPassthrough, exposure=command.exposure)
        line = f"{output}: {report['size'][0]}x{report['size'][1]} in {report['seconds']['total']:.1f} s"
        if "metrics" in report:
            line += (f", relMSE {report['metrics']['denoised']['relMSE']:.5f} "
                     f"(noisy {report['metrics']['noisy']['relMSE']:.5f})")
        print(line)
        return 0
    output_dir = command.output or "out/denoised"
    if os.path.splitext(output_dir)[1].lower() == ".exr":
        raise initialize.UsageError(f"--input={command.input} names a folder or glob: --output must be a folder, "
                                    f"not {output_dir}")
    if command.reference and not os.path.isdir(command.reference):
        raise initialize.UsageError(f"--reference={command.reference}: for several frames, a folder of references")
    summary = evaluate_frames(resolve_inputs(command.input), output_dir, weights, command.reference,
                              command.tileSize, command.precision, command.overwrite,
                              converged_passthrough=command.convergedPassthrough, exposure=command.exposure)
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
    import denoiser  # one module object, so the exception classes are the ones the library raises
    sys.exit(DENOISER.run(denoiser.main, sys.argv))
