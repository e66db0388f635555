"""Flags and defaults (the release's `initialize.py`), and the resolved run configuration.

Every command-line option is an absl flag, named as in the original KPCN release where the release
had one. `Config` is the resolved, validated set of values a run uses: it is built from the flags
(`Config.from_flags`) or from the JSON a run wrote beside its outputs (`Config.load`), and it is
the one place where values that follow from others are derived (`finalLayerSize`, `layers`, ...).
Library code takes a `Config` (or plain arguments), never the global FLAGS, so it can be used and
tested without parsing a command line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import tempfile
from typing import Any

from absl import flags

FLAGS = flags.FLAGS

# --- Data (release names) ----------------------------------------------------------------------
flags.DEFINE_string("inputDir", "data/train/input", "Folder of noisy buffer files (EXR).")
flags.DEFINE_string("gtDir", "data/train/gt", "Folder of reference buffer files, same names as inputDir.")
flags.DEFINE_string("outputDir", "data/tfrecords", "Folder the TFRecord patches are written to.")
flags.DEFINE_string("dataName", "TrainData", "Base name of the TFRecord files.")
flags.DEFINE_integer("numPatchSamples", 400, "Patches sampled per frame.")
flags.DEFINE_boolean("shuffleFiles", True, "Shuffle the frames before sampling patches.")
flags.DEFINE_boolean("discardBlackPatches", True, "Drop patches whose noisy colour is all zero.")
flags.DEFINE_boolean("saveImages", False, "Save debug images of the sampled patches.")
flags.DEFINE_string("debugDir", "data/debug", "Folder for debug images.")
flags.DEFINE_integer("patchSize", 65, "Side of a training patch in pixels.")
flags.DEFINE_integer("reconPatchSize", 21, "Side k of the predicted reconstruction kernel (KPCN).")
flags.DEFINE_integer("inputChannels", 27, "Network input channels per component (eq. 6).")
flags.DEFINE_integer("outputChannels", 3, "Colour channels of each component.")
flags.DEFINE_enum("specularVarianceMode", "paper", ["paper", "delta"],
                  "Specular variance after the log transform: 'paper' (eq. 5, divide by the mean "
                  "log colour squared) or 'delta' (first-order exact, divide by (1 + colour)^2).")

# --- Network (SPEC section 4) ------------------------------------------------------------------
flags.DEFINE_enum("model", "KPCN", ["KPCN", "DPCN"],
                  "KPCN predicts a kernel per pixel (eq. 2-3); DPCN predicts the colour (eq. 1).")
flags.DEFINE_integer("numLayers", 9, "Convolution layers per network (L).")
flags.DEFINE_integer("numKernels", 100, "Width (channels) of the hidden layers.")
flags.DEFINE_integer("kernelSize", 5, "Side of every convolution kernel.")
flags.DEFINE_enum("precision", "mixed_bfloat16", ["float32", "mixed_bfloat16"],
                  "Keras dtype policy of the convolutions; softmax and kernel application stay float32.")

# --- Training ----------------------------------------------------------------------------------
flags.DEFINE_enum("errorFunc", "L1", ["L1", "L2", "relL2"], "Loss function.")
flags.DEFINE_float("learningRate", 1e-5, "Adam learning rate of the component networks.")
flags.DEFINE_float("fineTuneLearningRate", 1e-6, "Adam learning rate of the joint fine-tuning.")
flags.DEFINE_integer("trainBatchSize", 5, "Patches per training step.")
flags.DEFINE_integer("seed", 0, "Seed of patch sampling, shuffling and weight initialisation.")

flags.DEFINE_integer("framesPerShard", 8, "Frames per TFRecord shard (a killed --mode=data run "
                     "resumes after the last complete shard).")
flags.DEFINE_string("validationDir", None, "Folder of validation TFRecords (made like outputDir's); "
                    "none: no validation.")
flags.DEFINE_string("checkpointDir", "runs/kpcn", "Training run folder: checkpoints, TensorBoard logs, "
                    "the resolved config, the exported weights.")
flags.DEFINE_integer("numIterations", 20000, "Steps of the first phase (each network on its own loss).")
flags.DEFINE_integer("fineTuneIterations", 2000, "Steps of the second phase (both networks on the final loss).")
flags.DEFINE_integer("shuffleBuffer", 1000, "Patches in the tf.data shuffle buffer.")
flags.DEFINE_integer("summaryEvery", 50, "Steps between TensorBoard scalars.")
flags.DEFINE_integer("checkpointEvery", 500, "Steps between checkpoints.")
flags.DEFINE_integer("validationEvery", 1000, "Steps between validation passes (with --validationDir).")
flags.DEFINE_string("initWeights", None, "Start a new run from these weights (e.g. the shipped "
                    "weights/kpcn.weights.h5) instead of a random initialisation; ignored when the run "
                    "folder has a checkpoint to resume.")
flags.DEFINE_enum("initNetworks", "both", ["both", "diffuse", "specular"],
                  "Which networks --initWeights loads; the other starts from a fresh (seeded) "
                  "initialisation, e.g. to retrain one network that has stopped learning.")
flags.DEFINE_integer("maxTrainSeconds", 0, "Stop (with a checkpoint) after this many seconds; 0: no limit.")

# --- Evaluation ------------------------------------------------------------------------------
flags.DEFINE_enum("mode", "evaluate", ["data", "train", "evaluate"],
                  "data: buffer files -> TFRecords; train: TFRecords -> model; evaluate: denoise one image.")
flags.DEFINE_string("input", None, "Evaluate: the noisy buffer file.")
flags.DEFINE_string("reference", None, "Evaluate: the reference buffer file (for metrics).")
flags.DEFINE_string("output", "out/denoised.exr", "Evaluate: the denoised EXR; .png and .json go beside it.")
flags.DEFINE_string("weights", None, "Evaluate: a Keras weights file with its <name>.config.json beside it "
                    "(default: <checkpointDir>/model.weights.h5).")
flags.DEFINE_integer("tileSize", 256, "Output pixels per tile side in whole-image evaluation.")

FINAL_LAYER_SIZE_DPCN = 3  # DPCN predicts RGB directly.


@dataclasses.dataclass(frozen=True)
class Config:
    """The resolved values of one run. Field names are the flag names; defaults are the flags'."""

    inputDir: str
    gtDir: str
    outputDir: str
    dataName: str
    numPatchSamples: int
    shuffleFiles: bool
    discardBlackPatches: bool
    saveImages: bool
    debugDir: str
    patchSize: int
    reconPatchSize: int
    inputChannels: int
    outputChannels: int
    specularVarianceMode: str
    model: str
    numLayers: int
    numKernels: int
    kernelSize: int
    precision: str
    errorFunc: str
    learningRate: float
    fineTuneLearningRate: float
    trainBatchSize: int
    seed: int
    framesPerShard: int
    validationDir: str | None
    checkpointDir: str
    numIterations: int
    fineTuneIterations: int
    shuffleBuffer: int
    summaryEvery: int
    checkpointEvery: int
    validationEvery: int
    initWeights: str | None
    initNetworks: str
    maxTrainSeconds: int
    tileSize: int

    def __post_init__(self):
        problems = []
        for name in ("numPatchSamples", "patchSize", "reconPatchSize", "inputChannels",
                     "outputChannels", "numLayers", "numKernels", "kernelSize", "trainBatchSize",
                     "framesPerShard", "shuffleBuffer", "summaryEvery", "checkpointEvery",
                     "validationEvery", "tileSize"):
            if getattr(self, name) < 1:
                problems.append(f"--{name} must be at least 1 (got {getattr(self, name)})")
        if self.reconPatchSize % 2 == 0:
            problems.append(f"--reconPatchSize must be odd (got {self.reconPatchSize})")
        if self.kernelSize % 2 == 0:
            problems.append(f"--kernelSize must be odd (got {self.kernelSize})")
        if self.model == "KPCN" and self.patchSize < self.reconPatchSize:
            problems.append(f"--patchSize ({self.patchSize}) must be at least "
                            f"--reconPatchSize ({self.reconPatchSize})")
        if self.numLayers < 2:
            problems.append(f"--numLayers must be at least 2 (got {self.numLayers})")
        if self.numIterations < 0 or self.fineTuneIterations < 0 or self.maxTrainSeconds < 0:
            problems.append("--numIterations, --fineTuneIterations and --maxTrainSeconds must not be negative")
        if self.learningRate <= 0 or self.fineTuneLearningRate <= 0:
            problems.append("learning rates must be positive")
        if problems:
            raise ValueError("; ".join(problems))

    # --- derived values: the only place they are computed ---------------------------------------
    @property
    def finalLayerSize(self) -> int:
        """Output channels of the last layer: k*k kernel logits (KPCN) or RGB (DPCN)."""
        return self.reconPatchSize ** 2 if self.model == "KPCN" else FINAL_LAYER_SIZE_DPCN

    @property
    def layers(self) -> list[int]:
        """Channel widths [in, hidden x (L-1), out] (the release's `layersDiffuse`)."""
        return [self.inputChannels] + [self.numKernels] * (self.numLayers - 1) + [self.finalLayerSize]

    @property
    def receptiveRadius(self) -> int:
        """Pixels on each side that an output pixel depends on: numLayers * (kernelSize // 2) through
        the convolutions, plus reconPatchSize // 2 of kernel for KPCN (9 * 2 + 10 = 28 by default).
        The overlap of evaluation tiles."""
        kernel = self.reconPatchSize // 2 if self.model == "KPCN" else 0
        return self.numLayers * (self.kernelSize // 2) + kernel

    @property
    def cropSize(self) -> int:
        """Side of the valid output region of a patch: patch - k + 1 for both KPCN and DPCN."""
        return self.patchSize - self.reconPatchSize + 1

    def derived(self) -> dict[str, Any]:
        return {"finalLayerSize": self.finalLayerSize, "layers": self.layers, "cropSize": self.cropSize}

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_flags(cls, flag_values: flags.FlagValues = FLAGS) -> "Config":
        """The values of parsed flags (unparsed flags give their defaults)."""
        values = {}
        for field in dataclasses.fields(cls):
            flag = flag_values[field.name]
            values[field.name] = flag.value if flag_values.is_parsed() else flag.default
        return cls(**values)

    @classmethod
    def defaults(cls, **overrides) -> "Config":
        """The flag defaults, with `overrides` (for tests and library use)."""
        values = {f.name: FLAGS[f.name].default for f in dataclasses.fields(cls)}
        unknown = set(overrides) - set(values)
        if unknown:
            raise ValueError(f"unknown config values: {sorted(unknown)}")
        values.update(overrides)
        return cls(**values)

    def replace(self, **changes) -> "Config":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {"flags": dataclasses.asdict(self), "derived": self.derived()}

    def save(self, path: str) -> None:
        """Write the resolved config as JSON (atomically: a temporary file, then a rename)."""
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str) -> "Config":
        """Rebuild the config a run saved; refuses a file whose derived values disagree.

        Values the file lacks (flags added after it was written) take their defaults; values the
        code does not know are refused."""
        try:
            with open(path) as f:
                data = json.load(f)
            config = cls.defaults(**data["flags"])
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: not a valid run config ({e})") from e
        if "derived" in data and data["derived"] != config.derived():
            raise ValueError(f"{path}: derived values {data['derived']} disagree with the flags "
                             f"(expected {config.derived()})")
        return config


class OutputError(OSError):
    """An output file could not be written; the message names it. Nothing partial is left."""


@contextlib.contextmanager
def atomic_output(path: str, suffix: str = ".tmp"):
    """Yield a temporary path in `path`'s folder; on success rename it to `path`, else remove it.

    So `path` is always either the old file or the complete new one, whatever stops the writer
    (an exception, a full disk, a kill: a killed writer leaves only a dot-prefixed temporary).
    Failures to write become OutputError naming `path`.
    """
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=directory)
        os.close(fd)
    except OSError as e:
        raise OutputError(f"{path}: cannot write here ({e.strerror or e})") from e
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, (OSError, RuntimeError)) and not isinstance(e, OutputError):
            raise OutputError(f"{path}: cannot write ({e})") from e
        raise


def parse_flags(flag_values: flags.FlagValues, argv: list[str]) -> list[str] | None:
    """Parse a command line into flag_values. Returns the arguments that are not flags, or None
    after printing one line `program: what is wrong` to stderr (the caller exits with status 2)."""
    try:
        return flag_values(argv)
    except flags.Error as e:
        print(f"{os.path.basename(argv[0]) if argv else 'kpcn'}: {e}", file=sys.stderr)
        return None


def write_text_atomic(path: str, text: str) -> None:
    """Write `text` to `path` so that `path` is either the old file or the complete new one."""
    with atomic_output(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
