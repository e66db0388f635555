"""Validation: the errors of each validation patch, then reduced to the figures training logs and
shipping decides on (reports/ship.py: new weights must lower "relMSERatio")."""

from __future__ import annotations

import weakref

import numpy as np
import tensorflow as tf

import metrics
import model as kpcn
from initialize import Config
from kpcnlib.errors import TrainingError
from kpcnlib.streaming import TracedFromTheSecondCall

__all__ = ["RATIO_FLOOR", "patch_errors", "patch_ratios", "geometric_mean_ratio", "median_ratio", "reduce_patch_errors", "validate"]

# A patch's relMSE below this counts as this (a noise-free patch would make its ratio 0/0).
RATIO_FLOOR = 1e-6

FORWARDS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def forward(model):
    """model(batch, training=False), traced from its second call on (the last, smaller batch of a
    validation shares the trace: reduce_retracing). Eager, the two networks' 18 convolutions and the
    kernel application run op by op: at batches of 5 patches of 65^2 the forward took 1.6x as long
    as traced; with the larger batches of utilities.VALIDATION_BATCH_SIZE a validation is 1.7x as
    fast as before (benchmarks/benchmark_training.py prints both)."""
    if model not in FORWARDS:
        model_ref = weakref.ref(model)
        FORWARDS[model] = TracedFromTheSecondCall(lambda batch: model_ref()(batch, training=False),
                                                  reduce_retracing=True)
    return FORWARDS[model]


def patch_errors(model, config: Config, batch: dict) -> tuple[dict[str, np.ndarray], dict]:
    """The errors of one batch of validation patches, one value per patch (arrays [B]), and the
    model's output (for images).

    "relMSE", "relMSENoisy": relMSE (format §5) of the final image (eq. 4) and of the noisy one, on
    the output region [B, P-k+1, P-k+1, 3], of a patch seen s times brighter after dividing by s
    ("exposure": s, 1 without augmentation); "diffuse", "specular": each network's mean L1 in its own
    space (albedo-divided diffuse, log specular), "diffuseNoisy", "specularNoisy": the same of the
    noisy input, which is what an identity kernel gets."""
    c = config.outputChannels
    out = forward(model)(batch)
    # a patch seen s times brighter (utilities.AddDataExr; 1 as rendered) is scored after scaling
    # back: the relMSE of output / s against the rendered reference, the diffuse L1 / s
    exposure = (tf.cast(batch["exposure"], tf.float32) if "exposure" in batch
                else tf.ones(tf.shape(batch["finalGt"])[:1], tf.float32))
    back = 1 / exposure[:, None, None, None]
    reference = tf.cast(batch["finalGt"], tf.float32) * back
    errors = {"exposure": exposure.numpy()}
    for key, image in (("relMSE", out["final"]), ("relMSENoisy", kpcn.noisy_final(batch, config))):
        # in float64, as metrics.relmse: a finite float32 output above 1.8e19 (a DPCN prediction
        # near the MAX_LOG_SPECULAR clamp) has an infinite float32 square, and one Inf made a
        # whole validation Inf, which every run then "beat"
        error = metrics.relative_squared_error(tf.cast(tf.cast(image, tf.float32) * back, tf.float64),
                                               tf.cast(reference, tf.float64))
        errors[key] = tf.reduce_mean(error, axis=[1, 2, 3]).numpy()
    for name, key, scale in (("diffuse", "diff", back), ("specular", "spec", 1.0)):   # specular: log colour
        target = tf.cast(batch[f"{key}Gt"], tf.float32)
        errors[name] = tf.reduce_mean(tf.abs(tf.cast(out[name], tf.float32) - target) * scale, axis=[1, 2, 3]).numpy()
        noisy = kpcn.crop_to_output(batch[f"{key}Input"][..., :c], config)
        errors[f"{name}Noisy"] = tf.reduce_mean(tf.abs(noisy - target) * scale, axis=[1, 2, 3]).numpy()
    return errors, out


def patch_ratios(errors, noisy) -> np.ndarray:
    """Each patch's error over the noisy input's, both floored at RATIO_FLOOR (a noise-free patch,
    or a component a patch does not have, is 0/0: ratio 1)."""
    return np.maximum(np.asarray(errors, np.float64), RATIO_FLOOR) / np.maximum(np.asarray(noisy, np.float64),
                                                                                  RATIO_FLOOR)


def geometric_mean_ratio(errors, noisy) -> float:
    """The geometric mean over patches of patch_ratios: the figure no few bright or dark patches
    decide (NaN for no patches)."""
    return _geometric_mean(patch_ratios(errors, noisy))


def median_ratio(errors, noisy) -> float:
    """The median over patches of patch_ratios: the typical patch, which a few patches off by orders
    of magnitude cannot move (they can move the geometric mean; NaN for no patches)."""
    ratio = patch_ratios(errors, noisy)
    return float(np.median(ratio)) if len(ratio) else float("nan")


def worse_share(errors, noisy) -> float:
    """The share of patches whose patch_ratios is above 1, worse than their noisy input (NaN for no
    patches): the tail the geometric mean and the median weigh differently, counted."""
    ratio = patch_ratios(errors, noisy)
    return float(np.mean(ratio > 1)) if len(ratio) else float("nan")


def _geometric_mean(ratio: np.ndarray) -> float:
    return float(np.exp(np.mean(np.log(ratio)))) if len(ratio) else float("nan")


def reduce_patch_errors(per_patch: dict[str, np.ndarray]) -> dict:
    """Means over the patches (equal sizes, so the mean over every pixel) of `patch_errors`' values,
    and "relMSERatio": the geometric mean over the patches of relMSE / relMSENoisy (each floored at
    RATIO_FLOOR), which no few bright or dark patches decide: the figure new weights must lower;
    "relMSERatioMedian": the median of that ratio, which a few patches off by orders of magnitude
    cannot move either (they can move the geometric mean); "relMSEWorseShare": the share of patches
    whose ratio is above 1 (worse_share).
    Patches seen at several exposures count once per exposure in it; "relMSERatioByStop" then gives
    the ratio at each stop ({"-4": ..., "+0": ..., "+4": ...}) and "patches" the patches per stop."""
    values = {name: float(np.mean(v)) if len(v) else float("nan") for name, v in per_patch.items()
              if name != "exposure"}
    ratio = patch_ratios(per_patch["relMSE"], per_patch["relMSENoisy"])
    values["relMSERatio"] = _geometric_mean(ratio)
    # the typical patch: a few patches whose firefly a one-hot kernel copies onto a neighbour reach
    # ratios of 1e7 and moved the geometric mean 2.5x between checkpoints 300 steps apart, the median 8%
    values["relMSERatioMedian"] = median_ratio(per_patch["relMSE"], per_patch["relMSENoisy"])
    values["relMSEWorseShare"] = worse_share(per_patch["relMSE"], per_patch["relMSENoisy"])
    values["patches"] = int(len(ratio))
    exposure = per_patch.get("exposure")
    stop_of = np.log2(exposure).round().astype(int) if exposure is not None else np.zeros(0, int)
    stops = sorted(set(stop_of))
    if len(stops) > 1:   # patches seen at several exposures (--validationExposures): the ratio at each
        values["relMSERatioByStop"] = {f"{k:+d}": _geometric_mean(ratio[stop_of == k]) for k in stops}
        values["patches"] = int(len(ratio) // len(stops))
    return values


def log_validation(values: dict, writer, step: int) -> None:
    """reduce_patch_errors' figures as TensorBoard scalars under validation/. Each is passed as a
    float64: a Python float beyond float32's range (an untrained DPCN's exp(log colour) gives mean
    relMSEs of 1e39) is refused by TensorFlow's conversion, while a float64 is cast by the summary
    to float32 and logged as inf."""
    def scalar(name, value):
        tf.summary.scalar(f"validation/{name}", np.float64(value))

    with writer.as_default(step=step):
        scalar("relMSE", values["relMSE"])
        scalar("relMSE_ratio_to_noisy", values["relMSERatio"])
        scalar("relMSE_ratio_to_noisy_median", values["relMSERatioMedian"])
        scalar("share_worse_than_noisy", values["relMSEWorseShare"])
        for stop, ratio in values.get("relMSERatioByStop", {}).items():
            scalar(f"relMSE_ratio_to_noisy_at_{stop}_stops", ratio)
        for name in ("diffuse", "specular"):
            scalar(f"{name}_L1", values[name])
            scalar(f"{name}_L1_noisy_input", values[f"{name}Noisy"])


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
                for name, images in (("noisy", kpcn.noisy_final(batch, config)), ("denoised", out["final"]),
                                      ("reference", batch["finalGt"])):
                    shown = metrics.ldr(tf.cast(images[:3], tf.float32).numpy())   # the display image of format §5
                    tf.summary.image(f"validation/{name}", shown, max_outputs=3)
        first = False
    arrays = {name: np.concatenate(v) for name, v in collected.items()}
    if not arrays:
        raise TrainingError("the validation set has no patches")
    values = reduce_patch_errors(arrays)
    if writer is not None:
        log_validation(values, writer, step)
    return values | ({"perPatch": arrays} if per_patch else {})
