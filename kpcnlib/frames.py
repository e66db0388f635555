"""Frames on the command line: which files --input names, where each output goes, what an output
was made from (so a batch skips frames already done), and the files written beside OUT.exr."""

from __future__ import annotations

import glob
import json
import os

import numpy as np
from PIL import Image

import metrics
from initialize import UsageError
from kpcnlib.errors import BufferFileError
from kpcnlib.files import atomic_output

__all__ = ["write_png_atomic", "made_from", "resolve_inputs", "is_batch", "output_for", "outputs_of",
           "refuse_replacing_inputs", "frame_is_done", "summarise"]


def write_png_atomic(path: str, image: np.ndarray) -> None:
    """The display image (format §5) as an 8-bit PNG (Pillow: the denoiser needs no plotting library;
    imageio's plugin lookup cost ~0.2 s a process, more than the write)."""
    with atomic_output(path, ".tmp.png") as tmp:
        Image.fromarray(np.round(metrics.ldr(image[..., :3]) * 255).astype(np.uint8)).save(tmp, format="PNG")


def made_from(input_path: str, weights_digest: str | None, precision: str, converged_passthrough: bool,
               reference_path: str | None, exposure: str = "auto") -> dict:
    """What an output depends on: a frame whose recorded madeFrom equals this is already done."""
    status = os.stat(input_path)
    return {"input": os.path.abspath(input_path), "inputBytes": status.st_size, "inputMtimeNs": status.st_mtime_ns,
            "weightsSha256": weights_digest, "precision": precision, "convergedPassthrough": converged_passthrough,
            "exposure": exposure, "reference": os.path.abspath(reference_path) if reference_path else None}


def resolve_inputs(pattern: str) -> list[str]:
    """The noisy buffer files --input names: one file, every *.exr of a folder, or a glob; sorted."""
    if os.path.isdir(pattern):
        files = [f for f in glob.glob(os.path.join(glob.escape(pattern), "*.exr")) if os.path.isfile(f)]
    elif glob.has_magic(pattern):
        files = [f for f in glob.glob(pattern) if os.path.isfile(f)]
    else:
        if not os.path.isfile(pattern):
            raise BufferFileError(f"{pattern}: no such file or folder")
        return [pattern]
    if not files:
        raise BufferFileError(f"{pattern}: no .exr file there" if os.path.isdir(pattern)
                                        else f"{pattern}: matches no file")
    return sorted(files)


def is_batch(pattern: str, output: str | None) -> bool:
    """Whether --input/--output ask for a folder of outputs (several frames, or a folder as --output)."""
    return (os.path.isdir(pattern) or glob.has_magic(pattern) or output is not None and
            (output.endswith(os.sep) or os.path.isdir(output)))


def output_for(noisy_path: str, output_dir: str) -> str:
    return os.path.join(output_dir, os.path.splitext(os.path.basename(noisy_path))[0] + ".exr")


def outputs_of(output_path: str) -> list[str]:
    """The files one evaluated frame writes: OUT.exr, OUT.png and OUT.json."""
    base = os.path.splitext(output_path)[0]
    return [output_path, base + ".png", base + ".json"]


def _same_file(a: str, b: str) -> bool:
    return os.path.abspath(a) == os.path.abspath(b) or (os.path.exists(a) and os.path.exists(b)
                                                        and os.path.samefile(a, b))


def refuse_replacing_inputs(pairs: list[tuple[str, str]], reference: str | None = None) -> None:
    """UsageError (exit 2, nothing written) when any output of the (input, output) pairs would be
    an input or the reference: an output never replaces what it is made from. `reference` is a file
    or a folder of references (paired by name: any .exr in it counts)."""
    protected = [path for path, _ in pairs]
    if reference:
        protected += (glob.glob(os.path.join(glob.escape(reference), "*.exr")) if os.path.isdir(reference)
                      else [reference])
    for _, output in pairs:
        for written in outputs_of(output):
            clash = next((p for p in protected if _same_file(written, p)), None)
            if clash is not None:
                raise UsageError(f"--output: {written} would replace the input {clash}; choose another output")


def refuse_shared_outputs(pairs: list[tuple[str, str]]) -> None:
    """UsageError (exit 2, nothing written) when two inputs of the (input, output) pairs would write
    one output (frames of one name in different folders, a glob like shots/*/beauty.exr): each would
    replace the one before, and none would count as done on a resume."""
    seen = {}
    for path, output in pairs:
        key = os.path.abspath(output)
        if key in seen:
            raise UsageError(f"--input: {seen[key]} and {path} would both be written to {output}; denoise them "
                             "into different --output folders")
        seen[key] = path


def frame_is_done(output_path: str, made_from: dict) -> bool:
    """The outputs of a frame exist and were made from the same input, weights, precision and reference."""
    base = os.path.splitext(output_path)[0]
    if not all(os.path.exists(base + ext) for ext in (".exr", ".png", ".json")):
        return False
    try:
        with open(base + ".json") as f:
            written = json.load(f)
    except (OSError, ValueError):
        return False   # unreadable: denoise again (the new JSON replaces it atomically)
    return isinstance(written, dict) and written.get("madeFrom") == made_from


def summarise(frames: list[dict], weights: str, precision: str) -> dict:
    counts = {status: sum(f["status"] == status for f in frames) for status in ("denoised", "skipped", "failed")}
    summary = {"weights": weights, "precision": precision, "counts": counts,
               "seconds": sum(f.get("seconds", 0.0) for f in frames if f["status"] == "denoised")}
    measured = [f["relMSE"] for f in frames if "relMSE" in f]
    if measured:
        summary["meanRelMSE"] = {k: float(np.mean([m[k] for m in measured])) for k in ("denoised", "noisy")}
    return summary | {"frames": frames}
