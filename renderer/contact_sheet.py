"""A PNG contact sheet of every layer of some buffer files (one row per file).

    python -m renderer contact-sheet --output=out/contact_sheet.png data/train/input/*.exr
    python -m renderer contact-sheet --layers=default,albedo,normal --output=out/sheet.png FILES...

Colour layers are shown as the LDR image of format §5 (clip to [0, 1], gamma 1/2.2), normals
as 0.5 n + 0.5, depth divided by its maximum, and variances as log10, spread over the file's range.
"""

from __future__ import annotations

import os

import matplotlib.pyplot as plt
import numpy as np

from initialize import Command, UsageError
from kpcnlib import exr
from kpcnlib.errors import BufferFileError
from kpcnlib.files import atomic_output
from kpcnlib.numeric import ldr

SHOWN_LAYERS = exr.ALL_LAYERS


def layer_image(name: str, array: np.ndarray) -> np.ndarray:
    """One layer (H x W x C) as displayable RGB in [0, 1]."""
    if name.endswith("Variance"):
        values = np.log10(np.maximum(array[..., 0], 1e-12))
        finite = values[array[..., 0] > 0]
        low, high = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
        grey = (values - low) / max(high - low, 1e-6)
        return np.repeat(np.clip(grey, 0, 1)[..., None], 3, axis=-1)
    if name == "normal":
        return np.clip(0.5 * array + 0.5, 0, 1)
    if name == "depth":
        peak = array.max()
        return np.repeat(array / peak if peak > 0 else array, 3, axis=-1)
    return ldr(array)


def contact_sheet(paths: list[str], output: str, layers: list[str] | None = None) -> None:
    """One row per file, one column per layer (SHOWN_LAYERS, or `layers` in their order)."""
    buffers = [exr.read_buffers(p, required=()) for p in paths]
    for path, buffer in zip(paths, buffers):
        if not buffer.layers:   # e.g. a Cycles render: its passes are converters.convert's to read
            raise BufferFileError(f"{path}: none of the buffer file's layers (format §1; for another "
                                  "renderer's file, python -m converters.convert first)")
    columns = [name for name in (layers or SHOWN_LAYERS) if any(name in b.layers for b in buffers)]
    height, width = buffers[0].shape
    scale = 1.6 / max(height, width) * max(width, height)
    figure, axes = plt.subplots(len(buffers), len(columns), squeeze=False,
                                figsize=(len(columns) * scale * width / max(height, width) + 0.2,
                                         len(buffers) * scale * height / max(height, width) + 0.6))
    for row, buffer in enumerate(buffers):
        for column, name in enumerate(columns):
            ax = axes[row, column]
            ax.set_xticks([])
            ax.set_yticks([])
            if name in buffer.layers:
                ax.imshow(layer_image(name, buffer.layers[name]), interpolation="nearest")
            if row == 0:
                ax.set_title(name, fontsize=7)
            if column == 0:
                label = buffer.attributes.get("kpcn.scene", os.path.basename(buffer.path))
                ax.set_ylabel(f"{label}\n{buffer.attributes.get('kpcn.spp', '?')} spp", fontsize=6)
    figure.tight_layout(pad=0.2)
    with atomic_output(output, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=100)
    plt.close(figure)


COMMAND = Command("python -m renderer contact-sheet", __doc__, takes_arguments=True, tensorflow=False)
COMMAND.flag("string", "output", "out/contact_sheet.png", "PNG to write.")
COMMAND.flag("list", "layers", None, "Layers to show, in this order (default: every layer of format §1).")


def main(command: Command, paths: list[str]) -> int:
    if not paths:
        raise UsageError("give one or more buffer files")
    unknown = [name for name in command.layers or () if name not in SHOWN_LAYERS]
    if unknown:
        raise UsageError(f"--layers: unknown layer(s) {', '.join(unknown)} (one of {', '.join(SHOWN_LAYERS)})")
    contact_sheet(paths, command.output, command.layers)
    print(f"wrote {command.output} ({len(paths)} files)")
    return 0
