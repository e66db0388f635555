"""Buffer files a band of scanlines at a time, so that memory depends on the band and the width,
not on the height.

A band source is anything with `shape` (H, W) and `rows(y0, y1, layers=None)` (the `BandSource`
protocol): a file (`BufferBands`), whole arrays (`ArraySource`), or a source seen at another
exposure (`kpcnlib.exposure.ExposedSource`). `band_writer` writes a buffer file band by band.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import Protocol

import Imath
import numpy as np
import OpenEXR

from kpcnlib.errors import BufferFileError, OutputError
from kpcnlib.exr import (ALL_LAYERS, REQUIRED_NOISY_LAYERS, assemble_layer, check_scanline_chunks, kpcn_attributes,
                         layer_channels, warn_nonfinite)
from kpcnlib.files import atomic_output

__all__ = ["BandSource", "interrupts_deferred", "layer_bands", "BufferBands", "ArraySource", "band_writer"]


class BandSource(Protocol):
    """The layers of a buffer file, a band of lines at a time.

    shape: (H, W). rows(y0, y1, layers) -> {layer: (y1 - y0) x W x C float32} for the named layers
    (None: every layer the source has)."""

    shape: tuple[int, int]

    def rows(self, y0: int, y1: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]: ...


LAYER_BAND = 256   # lines read at a time by layer_bands


@contextlib.contextmanager
def interrupts_deferred():
    """Hold a Ctrl-C (SIGINT) that arrives inside the block until the block ends, then deliver it.

    OpenEXR 3.5's legacy reader builds its header() from Python objects (Imath's classes) without
    checking their calls for an exception, so a KeyboardInterrupt raised inside one crashes the process
    (a segmentation fault in 7 of 80 tries of a loop of InputFile + header() interrupted at random,
    none of 80 with this guard). Python runs signal handlers in the main thread only, so elsewhere
    there is nothing to hold."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: held.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held:
            signal.raise_signal(signal.SIGINT)   # now, to the handler it had (KeyboardInterrupt, or none)


def layer_bands(source: BandSource, layer: str, band: int = LAYER_BAND):
    """One layer of a source, `band` lines at a time from the top: (<= band) x W x C float32 arrays.
    What a statistic of a whole frame (its exposure, its depth scale) reads without holding it."""
    height = source.shape[0]
    for y in range(0, height, band):
        yield source.rows(y, min(height, y + band), (layer,))[layer]


class BufferBands:
    """A buffer file read a band of scanlines at a time (OpenEXR reads only the lines asked for), so
    that memory depends on the band and the width, not on the height.

    shape (H, W); attributes (kpcn.*); rows(y0, y1) -> {layer: (y1 - y0) x W x C float32}, the
    layers of read_buffers for those lines; nonfinite: layer -> values set to 0 so far (one
    NonFiniteInputWarning per layer, at its first band with any)."""

    def __init__(self, path: str, required: tuple[str, ...] = REQUIRED_NOISY_LAYERS):
        if not os.path.isfile(path):
            raise BufferFileError(f"{path}: no such file")
        check_scanline_chunks(path)   # before the scanline reader, which a damaged chunk can crash
        try:
            # the scanline-range reader of OpenEXR's Python binding (its legacy API)
            with interrupts_deferred():
                self._file = OpenEXR.InputFile(path)
                header = self._file.header()
        except Exception as e:  # OpenEXR raises several types for bad files
            raise BufferFileError(f"{path}: cannot be read as OpenEXR ({e})") from e
        window = header["dataWindow"]
        self.path, self._y0 = path, window.min.y
        self.shape = (window.max.y - window.min.y + 1, window.max.x - window.min.x + 1)
        self._layers = layer_channels(path, header["channels"], required)
        sampling = {(c.xSampling, c.ySampling) for c in header["channels"].values()}
        if sampling - {(1, 1)}:
            raise BufferFileError(f"{path}: subsampled channels are not supported")
        self.attributes = kpcn_attributes(path, header)
        self.layers = tuple(self._layers)
        self.nonfinite: dict[str, int] = {}

    def rows(self, y0: int, y1: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        height, width = y1 - y0, self.shape[1]
        wanted = layers or self.layers
        names = [name for layer in wanted for name in self._layers[layer]]
        try:
            # every channel in one call: OpenEXR decompresses each chunk of lines once for all of
            # them (one call per channel decompressed it once per channel: 22x the time, measured)
            with interrupts_deferred():
                data = self._file.channels(names, Imath.PixelType(Imath.PixelType.FLOAT),
                                           self._y0 + y0, self._y0 + y1 - 1)
        except Exception as e:  # a truncated or damaged file fails here, band by band
            raise BufferFileError(f"{self.path}: cannot read lines {y0}-{y1 - 1} of "
                                  f"{', '.join(repr(layer) for layer in wanted)} ({e})") from e
        planes_of = dict(zip(names, (np.frombuffer(d, np.float32).reshape(height, width) for d in data)))
        out = {}
        for layer in wanted:
            out[layer], bad = assemble_layer(layer, [planes_of[name] for name in self._layers[layer]])
            if bad.any():
                if layer not in self.nonfinite:
                    warn_nonfinite(self.path, layer, bad, y0, " in this band, maybe more below")
                self.nonfinite[layer] = self.nonfinite.get(layer, 0) + int(bad.sum())
        return out


class ArraySource:
    """Whole-image layers (read_buffers) as a band source."""

    def __init__(self, layers: dict[str, np.ndarray]):
        self.layers = layers
        self.shape = next(iter(layers.values())).shape[:2]

    def rows(self, y0: int, y1: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        return {name: self.layers[name][y0:y1] for name in layers or self.layers}


@contextlib.contextmanager
def band_writer(path: str, width: int, height: int, layers: dict[str, int], attributes: dict | None = None):
    """Write a buffer file band by band: yields write(rows), rows = {layer: h x W x C}, called with
    consecutive bands from the top. layers: name -> channels (3 or 1). The file appears under its
    name only when every line was written (atomic_output); an incomplete one is removed."""
    unknown = set(layers) - set(ALL_LAYERS)
    if unknown:
        raise ValueError(f"{path}: unknown layers {sorted(unknown)}")
    names = {layer: ("R", "G", "B") if n == 3 else ("Y",) for layer, n in layers.items()}
    header = OpenEXR.Header(width, height)
    header["channels"] = {f"{layer}.{c}": Imath.Channel(Imath.PixelType(Imath.PixelType.FLOAT))
                          for layer, cs in names.items() for c in cs}
    header["compression"] = Imath.Compression(Imath.Compression.ZIP_COMPRESSION)
    for key, value in (attributes or {}).items():
        header[key] = value.encode() if isinstance(value, str) else value
    written = [0]
    with atomic_output(path, ".tmp.exr") as tmp:
        out = OpenEXR.OutputFile(tmp, header)

        def write(rows: dict[str, np.ndarray]) -> None:
            lines = next(iter(rows.values())).shape[0]
            out.writePixels({f"{layer}.{c}": np.ascontiguousarray(rows[layer][..., i], np.float32).tobytes()
                             for layer, cs in names.items() for i, c in enumerate(cs)}, lines)
            written[0] += lines

        try:
            yield write
        finally:
            out.close()
        if written[0] != height:
            raise OutputError(f"{path}: {written[0]} of {height} lines written")
