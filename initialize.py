"""Flags and defaults (the release's `initialize.py`), the resolved run configuration, and the
one way every command of the project declares and parses its flags.

`Command` is that way: a command's own absl flag set, with `--help` (a usage line and every flag's
meaning, default and allowed values), the one-line `program: what is wrong` of a bad flag (exit
status 2), and `Command.run`, which turns the project's errors (kpcnlib.errors.KpcnError) into one
line and exit status 1 while a programming error keeps its traceback.

The denoiser's flags are defined here, named as in the original KPCN release where the release
had one (`DENOISER`, its values `FLAGS`). `Config` is the resolved, validated set of values a run
uses: it is built from the flags (`Config.from_flags`) or from the JSON a run wrote beside its
outputs (`Config.load`), and it is the one place where values that follow from others are derived
(`finalLayerSize`, `layers`, ...). Library code takes a `Config` (or plain arguments), never the
flags, so it can be used and tested without parsing a command line.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import os
import platform
import sys
import textwrap
from typing import Any, Callable

from absl import flags

from kpcnlib.errors import KpcnError
from kpcnlib.files import write_text_atomic


class UsageError(KpcnError, ValueError):
    """A command line that cannot be run as given: flag values that do not go together (exit 2)."""


class ConfigError(KpcnError, ValueError):
    """Config values that are invalid together, or a run config file that cannot be used."""


class Command:
    """One command line program: its own absl flag set, --help, and the one-line errors.

    Each command builds one at import time and defines its flags on it:

        COMMAND = Command("python -m renderer render", __doc__)
        COMMAND.flag("integer", "spp", 16, "Samples per pixel.", lower_bound=1)
        sys.exit(COMMAND.run(main, sys.argv))   # main(command, arguments) -> exit status

    A flag set of its own per command (not absl's global FLAGS) keeps the flags of one command out of
    another's --help and lets two commands use one name for different things (--outputDir).
    Arguments that are not flags are refused (exit 2) unless `takes_arguments` (the files of
    `converters.convert` and `renderer contact-sheet`): a word left over, as in `--halfBuffers false`
    (a boolean is --name or --noname), would otherwise be dropped silently. `--verbose` (TensorFlow's
    start-up lines) exists where the command loads TensorFlow (`tensorflow`, the default; its script
    then calls `start` or `quiet_start` before its imports); the renderer's and the converters'
    commands pass tensorflow=False and have no such flag.
    """

    def __init__(self, program: str, usage: str, takes_arguments: bool = False, tensorflow: bool = True):
        self.program = program
        self.usage = textwrap.dedent(usage).strip()
        self.takes_arguments = takes_arguments
        self.flags = flags.FlagValues()
        self.flag("boolean", "help", False, "Show this help (usage and every flag) and exit.", short_name="?")
        if tensorflow:
            self.flag("boolean", "verbose", False, "Show TensorFlow's start-up lines (hidden otherwise).")

    def flag(self, kind: str, name: str, default, *arguments, **options) -> None:
        """Define a flag with absl's DEFINE_<kind> (string, integer, float, boolean, enum, list, ...):
        the arguments after the default are absl's (the help text; for an enum, its values first),
        and so are the options (lower_bound, upper_bound, short_name, ...)."""
        getattr(flags, f"DEFINE_{kind}")(name, default, *arguments, flag_values=self.flags, **options)

    def __getattr__(self, name: str):
        # The parsed value of a flag: COMMAND.spp (only names that are not attributes get here).
        if name.startswith("_") or name in ("program", "usage", "flags", "takes_arguments"):
            raise AttributeError(name)
        try:
            return self.flags[name].value
        except KeyError:
            raise AttributeError(f"{self.program} has no flag --{name}") from None

    def help_text(self) -> str:
        """The usage text and every flag with its meaning, default and allowed values (absl's text)."""
        text = self.flags.get_help(include_special_flags=False)
        # absl groups flags under the name of the module that defined them; one command, one group.
        lines = [line for line in text.splitlines() if line.startswith(" ")]
        return f"{self.usage}\n\nflags:\n" + "\n".join(lines) + "\n"

    def parse(self, argv: list[str]) -> list[str]:
        """Parse argv (argv[0] is the program); returns the arguments that are not flags.
        Raises UsageError with absl's one-line description of a bad flag. Every parse starts from
        the defaults: a command run twice in one process does not keep the first run's flags."""
        self.flags.unparse_flags()
        try:
            return self.flags(argv)[1:]
        except flags.Error as e:
            raise UsageError(str(e)) from e

    def start(self, argv: list[str]) -> int | None:
        """The prologue of a command run as a script, before its heavy imports: a bad flag (2) or
        --help (0) is answered at once, without loading TensorFlow, and returns the exit status;
        otherwise TensorFlow is loaded with its start-up lines hidden (unless --verbose) and None is
        returned. `run` parses argv again."""
        interrupted_in_one_line(self.program)
        try:
            self.parse(argv)
        except UsageError as e:
            print(f"{self.program}: {e}", file=sys.stderr)
            return 2
        if self.flags["help"].value:
            print(self.help_text(), end="")
            return 0
        if "verbose" not in self.flags or not self.flags["verbose"].value:
            load_tensorflow_quietly()
        return None

    def run(self, main: Callable[["Command", list[str]], int | None], argv: list[str]) -> int:
        """Parse argv and run main(self, arguments); returns the exit status.

        0: done (or --help printed); 2: a bad flag or UsageError, one line on stderr; 1: any other
        KpcnError (bad input, a failed write), one line on stderr. Anything else is a bug and
        propagates with its traceback."""
        try:
            arguments = self.parse(argv)
            if self.flags["help"].value:
                print(self.help_text(), end="")
                return 0
            if arguments and not self.takes_arguments:
                raise UsageError(f"unexpected arguments {arguments} (every option is a --flag; a boolean is "
                                 "--name or --noname)")
            return main(self, arguments) or 0
        except UsageError as e:
            print(f"{self.program}: {e}", file=sys.stderr)
            return 2
        except KpcnError as e:
            print(f"{self.program}: {e}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:   # Ctrl-C: every output is atomic, so nothing partial is left
            print(f"{self.program}: interrupted", file=sys.stderr)
            return 130


def interrupted_in_one_line(program: str) -> None:
    """A Ctrl-C before Command.run can catch it (while TensorFlow and the imports load) ends as one
    in run does: the line "<program>: interrupted" on stderr instead of a traceback (the process
    then ends by SIGINT, which a shell reports as status 130)."""
    previous = sys.excepthook

    def hook(kind, value, traceback):
        if issubclass(kind, KeyboardInterrupt):
            print(f"{program}: interrupted", file=sys.stderr)
        else:
            previous(kind, value, traceback)

    sys.excepthook = hook


def quiet_start(argv: list[str]) -> None:
    """The prologue of a command that loads TensorFlow, run as a script before its imports:
    TensorFlow loaded with its start-up lines hidden, unless --verbose is among the arguments; a
    Ctrl-C meanwhile is one line (interrupted_in_one_line)."""
    interrupted_in_one_line(f"python {os.path.basename(argv[0])}")
    if not verbose_requested(argv):
        load_tensorflow_quietly()


def verbose_requested(argv: list[str]) -> bool:
    """Whether argv turns --verbose on, read before the flags are parsed as absl reads a boolean:
    --verbose, --verbose=true/t/1 (any case), -verbose; --noverbose and --verbose=false/f/0 turn it
    off; the last one counts."""
    verbose = False
    for arg in argv[1:]:
        if arg == "--":
            break
        name, has_value, value = arg.lstrip("-").partition("=")
        if not arg.startswith("-"):
            continue
        if name == "verbose":
            verbose = not has_value or value.lower() in ("true", "t", "1")
        elif name == "noverbose" and not has_value:
            verbose = False
    return verbose


def load_tensorflow_quietly() -> None:
    """Import TensorFlow and find its devices with the process's stderr (file descriptor 2) sent to
    /dev/null: its start-up lines (CUDA not found, CPU instructions, cuInit) come from native code
    before its log level is read, so neither TF_CPP_MIN_LOG_LEVEL nor Python logging hides them.
    Later warnings of TensorFlow's Python side are limited to errors. A Python exception in the
    import still propagates (its message printed after stderr is back)."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            import tensorflow as tf   # here: the point of this function is to load it quietly

            tf.config.list_physical_devices()   # the device search prints too (cuInit)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    tf.get_logger().setLevel("ERROR")


PRECISIONS = ("auto", "float32", "mixed_bfloat16")


def cpuinfo() -> dict[str, str]:
    """The first processor's fields of Linux /proc/cpuinfo ({} elsewhere)."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if not key.strip():   # the first processor's block ends at its blank line
                    break
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields


def cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux /proc/cpuinfo; empty elsewhere)."""
    return set(cpuinfo().get("flags", "").split())


def cpu_description() -> str:
    """The CPU model and whether it has AMX / AVX512-BF16 (what decides bfloat16's speed). A model
    name without a number (a virtual machine's "AMD EPYC") gets its family and model numbers:
    two such CPUs here trained the same float32 claims step in 4.3 s and in 1.3 s (family 26)."""
    fields = cpuinfo()
    model = fields.get("model name") or platform.processor() or "unknown CPU"
    if not any(c.isdigit() for c in model) and "cpu family" in fields and "model" in fields:
        model += f" (family {fields['cpu family']}, model {fields['model']})"
    flags = set(fields.get("flags", "").split())
    extras = [name for name, flag in (("AMX-BF16", "amx_bf16"), ("AVX512-BF16", "avx512_bf16")) if flag in flags]
    return f"{model}, {os.cpu_count()} cores" + (f", {' and '.join(extras)}" if extras else ", no AMX")


def resolve_precision(precision: str, flags_of_cpu: set[str] | None = None, gpu: bool | None = None) -> str:
    """The dtype policy `precision` stands for: 'auto' is mixed_bfloat16 where bfloat16 is fast (a GPU,
    or a CPU with AMX-BF16 or AVX512-BF16) and float32 elsewhere: on an AVX2-only CPU bfloat16 was
    measured no faster than float32 and moves output pixels by up to 0.15, and the gradient of a 5x5
    100->100 convolution took 17-22x float32's (AMD EPYC, TensorFlow 2.21)."""
    if precision != "auto":
        return precision
    if gpu is None:
        import tensorflow as tf   # only here: the flags must not import TensorFlow
        gpu = bool(tf.config.list_physical_devices("GPU"))
    flags_of_cpu = cpu_flags() if flags_of_cpu is None else flags_of_cpu
    return "mixed_bfloat16" if gpu or {"amx_bf16", "avx512_bf16"} & flags_of_cpu else "float32"


DENOISER = Command("python denoiser.py", """
    The KPCN denoiser (the release's denoiser.py): buffer files -> TFRecord patches, training,
    whole-image evaluation.

        python denoiser.py --mode=data --inputDir=NOISY_DIR --gtDir=REFERENCE_DIR --outputDir=RECORDS_DIR
        python denoiser.py --mode=train --outputDir=RECORDS_DIR [--validationDir=DIR] --checkpointDir=RUN_DIR
        python denoiser.py --input=NOISY.exr --output=OUT.exr [--reference=REF.exr] [--weights=W]
        python denoiser.py --input=FOLDER_OR_GLOB --output=OUT_DIR [--reference=REFERENCE_DIR]
        python denoiser.py --mode=export [--weights=W] --output=kpcn.savedmodel [--precision=float32]

    --mode=evaluate is the default, and the shipped model (weights/kpcn.weights.h5) the default weights.
    A folder or glob of frames is denoised in one process (the model is loaded once); frames whose
    outputs exist for the same input, weights and precision are skipped, so a batch resumes.
    --weights also takes an exported SavedModel folder.
    """)
FLAGS = DENOISER.flags


_define = DENOISER.flag

# The channels of format §2: the release's flags --inputChannels / --outputChannels accept these alone.
INPUT_CHANNELS = 27    # eq. 6, utilities.INPUT_CHANNEL_LAYOUT
OUTPUT_CHANNELS = 3    # RGB
# Config keys of earlier versions, ignored (with one line) when an old run config is loaded.
RETIRED_KEYS = {"saveImages": "never read", "debugDir": "never read"}


# --- Data (release names) ----------------------------------------------------------------------
_define("string", "inputDir", "data/train/input", "Folder of noisy buffer files (EXR).")
_define("string", "gtDir", "data/train/gt", "Folder of reference buffer files, same names as inputDir.")
_define("string", "outputDir", "data/tfrecords", "Folder of the TFRecord patches: --mode=data writes them, "
        "--mode=train reads them.")
_define("string", "dataName", "TrainData", "Base name of the TFRecord files.")
_define("integer", "numPatchSamples", 400, "Patches sampled per frame, at most (a frame gives no more than "
        "4 H W / patchSize^2, about four patches per pixel: 62 for a 256x256 frame; format §6).")
_define("boolean", "shuffleFiles", True, "Shuffle the frames before sampling patches.")
_define("boolean", "discardBlackPatches", True, "Drop patches whose noisy colour is all zero.")
_define("integer", "patchSize", 65, "Side of a training patch in pixels.")
_define("integer", "reconPatchSize", 21, "Side k of the predicted reconstruction kernel (KPCN).")
_define("integer", "inputChannels", INPUT_CHANNELS, f"Network input channels per component (eq. 6): "
        f"{INPUT_CHANNELS}, the only value the features give (the release's flag).")
_define("integer", "outputChannels", OUTPUT_CHANNELS, f"Colour channels of each component: {OUTPUT_CHANNELS} "
        f"(RGB), the only value the buffer files give (the release's flag).")
_define("enum", "specularVarianceMode", "paper", ["paper", "delta"],
                  "Specular variance after the log transform: 'paper' (eq. 5, divide by the mean "
                  "log colour squared) or 'delta' (first-order exact, divide by (1 + colour)^2).")

_define("enum", "decomposition", "diffuse-specular", ["diffuse-specular", "none"],
                  "Components the networks denoise: 'diffuse-specular' (the paper: albedo-divided diffuse "
                  "and log specular, each by its own network) or 'none' (an ablation: the whole colour in the "
                  "specular network's log space, the diffuse component zero and skipped; merge_components).")
_define("enum", "patchSampling", "sample-variance", ["sample-variance", "patch-variance", "uniform"],
                  "Where training patches are drawn (patch_sampling_pdf): 'sample-variance' (per-pixel "
                  "colour and normal sample variance), 'patch-variance' (the spatial variance of the noisy "
                  "colour and normals over the patch), 'uniform'.")

# --- Network (format §4) ------------------------------------------------------------------
_define("enum", "model", "KPCN", ["KPCN", "DPCN"],
                  "KPCN predicts a kernel per pixel (eq. 2-3); DPCN predicts the colour (direct prediction, unnumbered).")
_define("integer", "numLayers", 9, "Convolution layers per network (L).")
_define("integer", "numKernels", 100, "Width (channels) of the hidden layers.")
_define("integer", "kernelSize", 5, "Side of every convolution kernel.")
_define("enum", "precision", "auto", list(PRECISIONS),
        "Keras dtype policy of the convolutions (softmax and kernel application stay float32); auto: "
        "mixed_bfloat16 on a GPU or a CPU with AMX or AVX512-BF16, float32 elsewhere (resolve_precision).")
_define("enum", "logitsPrecision", "compute", ["compute", "float32"],
        "dtype of the last layer (the kernel logits or DPCN colour): the compute dtype of --precision, "
        "or float32 also under mixed_bfloat16.")
_define("enum", "networkInputs", "paper", ["paper", "log-variance", "log-radiance"],
        "How the networks see their input (model.compress_network_input): 'paper', eq. 6 as it is; not in "
        "the paper: 'log-variance', the colour variance v~ as log(1 + v~): a firefly's v~, "
        "up to 1e8-1e10, otherwise drives the kernel logits to +-1e5, a one-hot kernel (docs/experiments/"
        "findings.md, twelfth session); 'log-radiance', also the colour c~ and its gradients in signed "
        "log, sign(x) log(1 + |x|) (a diffuse firefly's c~ reaches 1e5). The kernels still apply to c~ as it is.")

# --- Training ----------------------------------------------------------------------------------
_define("enum", "errorFunc", "L1", ["L1", "L2", "relL2"], "Loss function.")
_define("float", "learningRate", 1e-5, "Adam learning rate of the diffuse network (and of the specular one "
        "unless --specularLearningRate is set).")
_define("float", "specularLearningRate", 0.0, "Adam learning rate of the specular network; 0: --learningRate.")
_define("float", "fineTuneLearningRate", 1e-6, "Adam learning rate of the joint fine-tuning.")
_define("enum", "learningRateSchedule", "constant", ["constant", "cosine"], "Learning rate over each phase: "
        "constant (the paper's), or cosine: after the warm-up, from the phase's rate down to 0 at its last step "
        "(denoiser.learning_rate).")
_define("integer", "warmupSteps", 0, "Phase 1: the learning rates rise linearly from 0 over this many steps.")
_define("float", "clipGradientNorm", 0.0, "Clip each optimiser's gradient to this global norm (phase 1: each "
        "network's, phase 2: both networks' together); 0: no clipping.")
_define("integer", "trainBatchSize", 5, "Patches per training step.")
_define("integer", "seed", 0, "Seed of patch sampling, shuffling and weight initialisation.", lower_bound=0)

_define("integer", "framesPerShard", 8, "Frames per TFRecord shard (a killed --mode=data run "
                     "resumes after the last complete shard).")
_define("string", "validationDir", None, "Folder of validation TFRecords (made like outputDir's); "
                    "none: no validation.")
_define("string", "checkpointDir", "runs/kpcn", "Training run folder: checkpoints, TensorBoard logs, "
                    "the resolved config, the exported weights.")
_define("integer", "numIterations", 20000, "Steps of the first phase (each network on its own loss).")
_define("integer", "fineTuneIterations", 2000, "Steps of the second phase (both networks on the final loss).")
_define("integer", "shuffleBuffer", 1000, "Patches in the tf.data shuffle buffer.")
_define("integer", "exposureAugmentation", 4, "Training: each patch seen 2^k times brighter, k an integer "
        "drawn uniformly from [-N, N] (exact: light transport is linear; utilities.expose_patch); 0: as "
        "rendered.", lower_bound=0, upper_bound=8)
_define("string", "validationExposures", "0", "Validation: every patch seen 2^k times brighter for each k "
        "of this comma-separated list of stops (e.g. -4,0,4), scored after scaling back; relMSERatio is the "
        "geometric mean over every patch and stop (kpcnlib.validation).")
_define("boolean", "exposureNormalizedLoss", False, "Training with --exposureAugmentation: divide each "
        "patch's diffuse and final loss by its exposure (squared for L2), so a patch counts alike at every "
        "exposure (model.exposure_loss_weights); off: a patch at +4 stops counts 16x.")
_define("enum", "specularLoss", "log", ["log", "linear"], "Phase 1's loss of the specular network: log, "
        "the paper's (--errorFunc on log(1 + specular), which a firefly barely moves: one of 3,300 against a "
        "reference of 10 costs its patch ~2% of its L1, docs/experiments/findings.md), or linear: on the "
        "specular colour itself, exp(output) - 1 against the reference, weighed like the diffuse loss "
        "(--exposureNormalizedLoss).")
_define("integer", "interleaveShards", 0, "Shards read at once, record by record (0: all of them); "
        "1 reads them one after another, the order of the first pipeline.", lower_bound=0)
_define("integer", "summaryEvery", 50, "Steps between TensorBoard scalars.")
_define("integer", "checkpointEvery", 500, "Steps between checkpoints.")
_define("integer", "validationEvery", 1000, "Steps between validation passes (with --validationDir).")
_define("string", "initWeights", None, "Start a new run from these weights (e.g. the shipped "
                    "weights/kpcn.weights.h5) instead of a random initialisation; ignored when the run "
                    "folder has a checkpoint to resume.")
_define("enum", "initNetworks", "both", ["both", "diffuse", "specular"],
                  "Which networks --initWeights loads; the other starts from a fresh (seeded) "
                  "initialisation, e.g. to retrain one network that has stopped learning.")
_define("integer", "maxTrainSeconds", 0, "Stop (with a checkpoint) after this many seconds; 0: no limit.")

# --- Evaluation ------------------------------------------------------------------------------
_define("enum", "mode", "evaluate", ["data", "train", "evaluate", "export"],
                  "data: buffer files -> TFRecords; train: TFRecords -> model; evaluate: denoise images; "
                  "export: --weights -> a TensorFlow SavedModel folder (--output) that loads without this code.")
_define("string", "input", None, "Evaluate: a noisy buffer file, a folder of them (*.exr) or a glob "
        "('renders/*_16spp.exr').")
_define("string", "reference", None, "Evaluate: the reference buffer file (for metrics); for several "
        "frames a folder, paired by name as --gtDir is.")
_define("string", "output", None, "Evaluate: the denoised EXR (.png and .json go beside it); for several "
        "frames, or when it is a folder, the folder of <input name>.exr outputs and summary.json "
        "(default: out/denoised.exr, or out/denoised/ for several frames). Export: the SavedModel folder "
        "(default: out/kpcn.savedmodel).")
_define("boolean", "overwrite", False, "Evaluate: replace an existing --output (one frame), or denoise frames "
        "again even when their outputs exist (a folder); an output never replaces an input. Export: replace "
        "an existing SavedModel folder (never a folder of anything else).")
_define("boolean", "convergedPassthrough", True, "Evaluate: pixels whose colour, diffuse and specular "
        "variances are all zero while the colour is not (a noise-free emitter or background) keep their "
        "noisy value, and tiles of only such pixels are not run (kpcnlib.tiling.converged_pixels); off for a "
        "file of kpcn.spp 1, whose variance is 0 everywhere, and for kpcn.variance = spatial (one render: "
        "a variance estimated from the image itself). Measured: README.")
_define("enum", "exposure", "auto", ["auto", "none"], "Evaluate: auto: the networks see the frame scaled "
        "by the power of two that brings its 90th-percentile luminance to about 0.8 (the rule the "
        "training data was exposed by, kpcnlib.exposure.exposure_for), and the output is scaled back "
        "exactly; none: the frame as it is.")
_define("string", "weights", None, "Evaluate, export: a Keras weights file with its <name>.config.json beside "
        "it (default: the shipped model, weights/kpcn.weights.h5 in the repository); to evaluate, also an "
        "exported SavedModel folder (--mode=export), whose precision is fixed (--precision is not used).")
_define("integer", "tileSize", 256, "Output pixels per tile side in whole-image evaluation: with the width, "
        "what evaluation's memory depends on (the frame's height does not).")
_define("enum", "evaluation", "auto", ["auto", "rows", "tiles"], "Evaluate: rows: each network streams down "
        "the frame a strip of rows at a time at its full width, every convolution computed once "
        "(kpcnlib.streaming); tiles: tiles of --tileSize, each computed with its margin of the receptive "
        "radius (28 px) that its neighbours compute too; auto: rows for a frame larger than one tile "
        "(an exported model, --weights=FOLDER, evaluates by tiles only). The same output either way (tested); "
        "rows is faster (README).")
_define("integer", "maxMemoryMB", 0, "Evaluate: the largest tile (at most --tileSize) whose evaluation is "
        "estimated to fit in this many MB for the whole process (kpcnlib.tiling.tile_for_memory); 0: --tileSize.",
        lower_bound=0)
_define("integer", "threads", 0, "CPU threads TensorFlow uses within an operation (and between them); 0: "
        "TensorFlow's default, every core.", lower_bound=0)

FINAL_LAYER_SIZE_DPCN = 3  # DPCN predicts RGB directly.
# The shipped model (its config beside it), the default of every command that denoises.
SHIPPED_WEIGHTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights", "kpcn.weights.h5")


# What Config.__post_init__ says a field of each annotated type must be
FIELD_KINDS = {"int": "a whole number", "float": "a number", "bool": "true or false", "str": "a string",
               "str | None": "a string"}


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
    patchSize: int
    reconPatchSize: int
    inputChannels: int
    outputChannels: int
    specularVarianceMode: str
    decomposition: str
    patchSampling: str
    model: str
    numLayers: int
    numKernels: int
    kernelSize: int
    precision: str
    logitsPrecision: str
    networkInputs: str
    errorFunc: str
    learningRate: float
    specularLearningRate: float
    fineTuneLearningRate: float
    learningRateSchedule: str
    warmupSteps: int
    clipGradientNorm: float
    trainBatchSize: int
    seed: int
    framesPerShard: int
    validationDir: str | None
    checkpointDir: str
    numIterations: int
    fineTuneIterations: int
    shuffleBuffer: int
    exposureAugmentation: int
    exposureNormalizedLoss: bool
    specularLoss: str
    validationExposures: str
    interleaveShards: int
    summaryEvery: int
    checkpointEvery: int
    validationEvery: int
    initWeights: str | None
    initNetworks: str
    maxTrainSeconds: int
    tileSize: int

    def __post_init__(self):
        problems = []
        # a Config built in code or loaded is checked as a flag is: a loaded config's "numLayers": 9.0
        # fails here, not deep inside, and so does a --model it was not given through the flag's parser
        for field in dataclasses.fields(self):
            value, kind = getattr(self, field.name), str(field.type)
            boolean = type(value).__name__ in ("bool", "bool_")   # Python's and NumPy's
            allowed = {"int": numbers.Integral, "float": numbers.Real, "str": str, "str | None": (str, type(None))}.get(kind)
            choices = getattr(FLAGS[field.name].parser, "enum_values", None) if field.name in FLAGS else None
            if (not boolean if kind == "bool" else allowed and (boolean or not isinstance(value, allowed))):
                problems.append(f"--{field.name} must be {FIELD_KINDS[kind]} (got {value!r})")
            elif choices and value not in choices:
                problems.append(f"--{field.name} must be one of {', '.join(choices)} (got {value!r})")
        if problems:   # the comparisons below need the types right
            raise ConfigError("; ".join(problems))
        for name in ("numPatchSamples", "patchSize", "reconPatchSize", "inputChannels",
                     "outputChannels", "numLayers", "numKernels", "kernelSize", "trainBatchSize",
                     "framesPerShard", "shuffleBuffer", "summaryEvery", "checkpointEvery",
                     "validationEvery", "tileSize"):
            if getattr(self, name) < 1 and name != "numLayers":   # numLayers: at least 2, below
                problems.append(f"--{name} must be at least 1 (got {getattr(self, name)})")
        if self.seed < 0:
            problems.append(f"--seed must not be negative (got {self.seed})")
        for name, allowed in (("inputChannels", INPUT_CHANNELS), ("outputChannels", OUTPUT_CHANNELS)):
            if getattr(self, name) != allowed:
                problems.append(f"--{name} must be {allowed}, the channels of format §2 (got {getattr(self, name)})")
        if self.reconPatchSize % 2 == 0:
            problems.append(f"--reconPatchSize must be odd (got {self.reconPatchSize})")
        if self.kernelSize % 2 == 0:
            problems.append(f"--kernelSize must be odd (got {self.kernelSize})")
        if self.patchSize < self.reconPatchSize:   # the loss region, patch - k + 1, for DPCN as for KPCN
            problems.append(f"--patchSize ({self.patchSize}) must be at least "
                            f"--reconPatchSize ({self.reconPatchSize})")
        try:
            stops_valid = all(-8 <= k <= 8 for k in self.validation_stops())
        except ValueError:
            stops_valid = False
        if not stops_valid:
            problems.append(f"--validationExposures must be distinct integer stops from -8 to 8, comma-separated "
                            f"(got '{self.validationExposures}')")
        if not 0 <= self.exposureAugmentation <= 8:
            problems.append(f"--exposureAugmentation must be 0 to 8 stops (got {self.exposureAugmentation})")
        if self.numLayers < 2:
            problems.append(f"--numLayers must be at least 2 (got {self.numLayers})")
        if self.numIterations < 0 or self.fineTuneIterations < 0 or self.maxTrainSeconds < 0:
            problems.append("--numIterations, --fineTuneIterations and --maxTrainSeconds must not be negative")
        if self.learningRate <= 0 or self.fineTuneLearningRate <= 0 or self.specularLearningRate < 0:
            problems.append("learning rates must be positive (--specularLearningRate 0: --learningRate)")
        if self.warmupSteps < 0 or self.clipGradientNorm < 0:
            problems.append("--warmupSteps and --clipGradientNorm must not be negative")
        if problems:
            raise ConfigError("; ".join(problems))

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
    def validLayers(self) -> int:
        """The last convolutions of each network computed VALID rather than SAME (format §4): as many
        as the kernel's margin reconPatchSize // 2 holds whole, each taking kernelSize // 2 off each
        side (5 by default). Their SAME border is of outputs the crop to the kernel's region drops,
        so the outputs kept are the same and ~30% of a 65^2 patch's convolutions are not computed."""
        halo = self.kernelSize // 2
        return min(self.numLayers, (self.reconPatchSize // 2) // halo) if halo else 0

    @property
    def outputTrim(self) -> int:
        """Pixels on each side that a network's output lacks against its input: validLayers *
        (kernelSize // 2), at most reconPatchSize // 2 (10 by default: the output is the kernel's region)."""
        return self.validLayers * (self.kernelSize // 2)

    @property
    def cropSize(self) -> int:
        """Side of the valid output region of a patch: patch - k + 1 for both KPCN and DPCN."""
        return self.patchSize - self.reconPatchSize + 1

    def validation_stops(self) -> tuple[int, ...]:
        """--validationExposures as integer stops: "-4,0,4" -> (-4, 0, 4). ValueError when not."""
        stops = tuple(int(part) for part in str(self.validationExposures).split(","))
        if len(set(stops)) != len(stops):
            raise ValueError(f"repeated stops in '{self.validationExposures}'")
        return stops

    def derived(self) -> dict[str, Any]:
        return {"finalLayerSize": self.finalLayerSize, "layers": self.layers, "cropSize": self.cropSize}

    # --- construction -------------------------------------------------------------------------
    @classmethod
    def from_flags(cls, flag_values: flags.FlagValues = FLAGS) -> "Config":
        """The values of parsed flags (unparsed flags give their defaults). Values that do not go
        together are a UsageError (exit status 2), as a bad flag is."""
        values = {}
        for field in dataclasses.fields(cls):
            flag = flag_values[field.name]
            values[field.name] = flag.value if flag_values.is_parsed() else flag.default
        try:
            return cls(**values)
        except ConfigError as e:
            raise UsageError(str(e)) from e

    @classmethod
    def defaults(cls, **overrides) -> "Config":
        """The flag defaults, with `overrides` (for tests and library use)."""
        values = {f.name: FLAGS[f.name].default for f in dataclasses.fields(cls)}
        unknown = set(overrides) - set(values)
        if unknown:
            raise ConfigError(f"unknown config values: {sorted(unknown)}")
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

        Values the file lacks (flags added after it was written) take their defaults; retired values
        (RETIRED_KEYS) are ignored with one line on stderr; other values the code does not know are
        refused."""
        try:
            with open(path) as f:
                data = json.load(f)
            values = dict(data["flags"])
            retired = sorted(set(values) & set(RETIRED_KEYS))
            if retired:
                print(f"{path}: ignored retired settings " + ", ".join(f"{k} ({RETIRED_KEYS[k]})" for k in retired),
                      file=sys.stderr)
            config = cls.defaults(**{k: v for k, v in values.items() if k not in RETIRED_KEYS})
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{path}: not a valid run config ({e})") from e
        if "derived" in data and data["derived"] != config.derived():
            raise ConfigError(f"{path}: derived values {data['derived']} disagree with the flags "
                             f"(expected {config.derived()})")
        return config
