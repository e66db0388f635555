"""Whole-image evaluation tile by tile, exact for any image size (the networks are fully convolutional).

`denoise_image` cuts a frame of any size into tiles, runs both component networks on each tile's
input window and recombines the components (eq. 4), a row of tiles at a time, so that memory
depends on the tile size and the width, not on the height. Every output pixel depends on the
input within config.receptiveRadius (m) pixels, so a tile computed from its window grown by m
equals the untiled result. Arrays are H x W x C float32; the networks see [1, h, w, 27] (NHWC).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import weakref
from typing import Protocol

import numpy as np
import tensorflow as tf
from tqdm import tqdm

import model as kpcn
import utilities
from initialize import Config
from kpcnlib.bands import ArraySource, BandSource, layer_bands
from kpcnlib.export import ExportedDenoiser
from kpcnlib.exposure import ExposedSource, exposure_of
from kpcnlib.exr import REQUIRED_NOISY_LAYERS
from kpcnlib.numeric import to_float32
from kpcnlib.streaming import ComponentStream, TracedFromTheSecondCall

__all__ = ["EXPOSURES", "WINDOW_BYTES_PER_PIXEL", "TILE_OVERHEAD_BYTES", "resident_bytes", "tile_for_memory",
           "EvaluationOptions", "BandSink", "ArraySink", "FileSink", "PREVIEW_PIXELS", "reflect_index",
           "converged_pixels", "passthrough_applies", "image_depth_scale", "exposure_factor", "denoise_image",
           "STRATEGIES", "choose_strategy", "strip_rows", "TracedFromTheSecondCall"]

EXPOSURES = ("auto", "none")
STRATEGIES = ("auto", "rows", "tiles")


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvaluationOptions:
    """How a frame is evaluated from the command line (`--tileSize`, `--precision`,
    `--convergedPassthrough`, `--exposure`), the settings every evaluation entry point takes.

    tile_size: output pixels per tile side (None: the model's config.tileSize). max_memory_mb:
        instead, the largest tile whose evaluation fits in this many MB for the whole process
        (tile_for_memory). precision: the dtype policy of a model loaded for the evaluation.
    converged_passthrough: converged pixels keep their noisy value (converged_pixels); off at 1 spp.
    exposure: 'auto', 'none' or a factor (exposure_factor). progress: a tqdm bar over the tiles.
    strategy: 'rows', 'tiles' or 'auto' (denoise_image, choose_strategy; `--evaluation`)."""

    tile_size: int | None = None
    max_memory_mb: int | None = None
    precision: str = "auto"
    converged_passthrough: bool = True
    exposure: str | float = "auto"
    progress: bool = False
    strategy: str = "auto"

    def __post_init__(self):
        if self.tile_size is not None and self.tile_size < 1:
            raise ValueError(f"tile_size must be at least 1 (got {self.tile_size})")
        if self.max_memory_mb is not None and self.max_memory_mb < 1:
            raise ValueError(f"max_memory_mb must be at least 1 (got {self.max_memory_mb})")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES} (got {self.strategy!r})")
        if isinstance(self.exposure, str) and self.exposure not in EXPOSURES:
            raise ValueError(f"exposure must be one of {EXPOSURES} or a number (got {self.exposure!r})")


# Evaluation memory beyond the process with the model loaded, measured (peak RSS, one tile of side t,
# the shipped model in float32, Intel Xeon @ 2.00GHz with AVX-512, no AMX): 68, 130 and 256 MB for
# t = 32, 64, 128, i.e. about 6.5 KB per pixel of the tile's input window (t + 2m)^2 -- the 5x5
# convolutions' im2col buffers of 25 x 100 float32 values per pixel dominate -- and tens of MB more.
WINDOW_BYTES_PER_PIXEL = 7 * 1024
TILE_OVERHEAD_BYTES = 64 * 2 ** 20
BAND_BYTES_PER_PIXEL = (31 + 15) * 4   # the input band's layers and the output band's, float32
MIN_TILE = 16


def resident_bytes() -> int:
    """This process's resident memory now (Linux /proc; 0 where it cannot be read)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def tile_for_memory(config: Config, width: int, budget_bytes: int, used_bytes: int) -> int:
    """The largest tile side (a multiple of 16, at most config.tileSize) whose evaluation fits in
    `budget_bytes` for a process already using `used_bytes`: the estimate is
    TILE_OVERHEAD_BYTES + WINDOW_BYTES_PER_PIXEL (t + 2m)^2 + the bands of (t + 2m + 1) input lines.
    ValueError when even a tile of MIN_TILE does not fit."""
    m = config.receptiveRadius

    def estimate(t):
        return (TILE_OVERHEAD_BYTES + WINDOW_BYTES_PER_PIXEL * (t + 2 * m) ** 2
                + BAND_BYTES_PER_PIXEL * (t + 2 * m + 1) * width)

    fitting = [t for t in range(MIN_TILE, config.tileSize + 1, 16) if used_bytes + estimate(t) <= budget_bytes]
    if not fitting:
        raise ValueError(f"{(used_bytes + estimate(MIN_TILE)) / 2**20:.0f} MB at least (the model and TensorFlow "
                         f"take {used_bytes / 2**20:.0f} MB, a {MIN_TILE}-pixel tile of a {width}-pixel-wide frame "
                         f"{estimate(MIN_TILE) / 2**20:.0f} MB more)")
    return max(fitting)


class BandSink(Protocol):
    """Where denoise_image hands its output: write(y, band) with the bands of output lines from the
    top, band = {"diffuse", "specular" (transformed spaces), "diffuseLinear", "specularLinear",
    "default" (linear)}: h x W x 3 float32 each."""

    def write(self, y: int, band: dict[str, np.ndarray]) -> None: ...


class ArraySink:
    """Collects the bands of denoise_image's outputs into whole-image arrays."""

    KEYS = ("diffuse", "specular", "diffuseLinear", "specularLinear", "default")

    def __init__(self, height: int, width: int, channels: int):
        self.arrays = {key: np.zeros((height, width, channels), np.float32) for key in self.KEYS}

    def write(self, y: int, band: dict[str, np.ndarray]) -> None:
        for key in self.KEYS:
            self.arrays[key][y:y + band[key].shape[0]] = band[key]


PREVIEW_PIXELS = 4_000_000   # OUT.png holds every f-th pixel of larger frames, f = ceil(sqrt(H W / this))


class FileSink:
    """denoise_image's output bands written to OUT.exr as they come (kpcnlib.bands.band_writer:
    layers default, diffuse, specular, linear), with a preview for OUT.png of at most PREVIEW_PIXELS."""

    def __init__(self, write, height: int, width: int):
        self._write = write
        self.step = max(1, math.ceil(math.sqrt(height * width / PREVIEW_PIXELS)))
        self.preview = np.zeros((math.ceil(height / self.step), math.ceil(width / self.step), 3), np.float32)

    def write(self, y: int, band: dict[str, np.ndarray]) -> None:
        self._write({"default": band["default"], "diffuse": band["diffuseLinear"], "specular": band["specularLinear"]})
        first = (-y) % self.step   # the first line of this band on the preview's grid
        rows = band["default"][first::self.step, ::self.step]
        self.preview[(y + first) // self.step:(y + first) // self.step + rows.shape[0]] = rows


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


def passthrough_applies(requested: bool, spp) -> bool:
    """Whether the converged passthrough runs on a frame: `spp` its samples per pixel, or its
    header attributes (BufferFile.attributes: kpcn.spp, 2 when absent, and kpcn.variance). Not at
    1 spp, and not where the variances are estimated from the image itself (kpcn.variance =
    spatial: one render, kpcnlib.variance): there a variance of 0 does not say that the samples
    agreed, and nothing is known to be converged."""
    if isinstance(spp, dict):
        if spp.get("kpcn.variance") == "spatial":
            return False
        spp = spp.get("kpcn.spp", 2)
    return bool(requested) and spp > 1


def image_depth_scale(source: BandSource) -> float:
    """utilities.depth_scale of the whole image's depth, read band by band."""
    return max(utilities.depth_scale(band) for band in layer_bands(source, "depth"))


def exposure_factor(source: BandSource, exposure: str | float) -> float:
    """The factor the networks see the frame brightened by: 'auto' chooses it by the datasets' rule
    from the noisy colour (kpcnlib.exposure.exposure_of), 'none' is 1, a number is itself."""
    if exposure == "auto":
        return exposure_of(source)
    return 1.0 if exposure == "none" else float(exposure)


@dataclasses.dataclass(frozen=True)
class _Grid:
    """The tiles of an H x W frame: tile_h x tile_w outputs each (the last row and column smaller),
    each read from its window grown by the margin m and one more line and column at the top and
    left (the gradients of eq. 6 need the pixel above and to the left)."""

    height: int
    width: int
    tile_h: int
    tile_w: int
    margin: int

    @classmethod
    def of(cls, shape: tuple[int, int], tile: int, margin: int) -> "_Grid":
        height, width = shape
        return cls(height, width, min(tile, height), min(tile, width), margin)

    @property
    def tiles(self) -> int:
        return math.ceil(self.height / self.tile_h) * math.ceil(self.width / self.tile_w)

    @property
    def window_shape(self) -> tuple[int, int]:
        return self.tile_h + 2 * self.margin, self.tile_w + 2 * self.margin

    def window_rows(self, y: int) -> np.ndarray:
        return reflect_index(np.arange(y - self.margin - 1, y + self.tile_h + self.margin), self.height)

    def window_cols(self, x: int) -> np.ndarray:
        return reflect_index(np.arange(x - self.margin - 1, x + self.tile_w + self.margin), self.width)


def _tile_features(band: dict[str, np.ndarray], local_rows: np.ndarray, cols: np.ndarray, depth_scale: float,
                   config: Config) -> dict[str, np.ndarray]:
    """eq. 6 on one tile's input window (utilities.make_network_inputs, the function training uses),
    with the whole image's depth scale."""
    # defaultVariance too where the file has it: without the split (--decomposition=none) it is the
    # colour variance, as in training (utilities.merge_components)
    names = REQUIRED_NOISY_LAYERS + (("defaultVariance",) if "defaultVariance" in band else ())
    window = {name: band[name][np.ix_(local_rows, cols)] for name in names}
    return utilities.make_network_inputs(window, config.specularVarianceMode, depth_scale=depth_scale,
                                         decomposition=config.decomposition)


def _recombine(out: dict[str, np.ndarray], albedo: np.ndarray, noisy: np.ndarray, converged: np.ndarray,
               factor: float) -> dict[str, np.ndarray]:
    """A band of outputs from the two components: eq. 4 in float64, converged pixels' noisy colour
    kept, and the exposure undone (exact for a power of two)."""
    diffuse_linear = utilities.ApplyAlbedo(out["diffuse"].astype(np.float64), albedo.astype(np.float64))
    specular_linear = utilities.exp_transform(np.minimum(out["specular"].astype(np.float64), kpcn.MAX_LOG_SPECULAR))
    final = np.where(converged[..., None], noisy, diffuse_linear + specular_linear)
    if factor != 1.0:
        diffuse_linear, specular_linear, final = diffuse_linear / factor, specular_linear / factor, final / factor
        out = {"diffuse": out["diffuse"] / factor, "specular": utilities.log_transform(specular_linear)}
    return {"diffuse": to_float32(out["diffuse"]), "specular": to_float32(out["specular"]),
            "diffuseLinear": to_float32(diffuse_linear), "specularLinear": to_float32(specular_linear),
            "default": to_float32(final)}


def denoise_image(denoiser, config: Config, layers, tile_size: int | None = None, progress: bool = False,
                  skip_empty: bool = True, converged_passthrough: bool = False, sink: BandSink | None = None,
                  exposure: str | float = 1.0, strategy: str = "tiles") -> dict:
    """Denoise a whole image of any size, tile by tile, a row of tiles at a time (strategy 'tiles'),
    or down its rows as a stream with no overlap (strategy 'rows': _denoise_rows; 'auto': rows
    where they apply, see choose_strategy).

    layers: the noisy buffer file's layers (read_buffers), or a band source of them
    (kpcnlib.bands.BufferBands: read from the file as needed). The image is extended on every side
    by m = config.receptiveRadius pixels (28 by default) of symmetric reflection. Each output tile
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
    exposure: the networks see the frame with every emitter this many times brighter
    (exposure_factor: "auto", "none" or a factor, kpcnlib.exposure.expose), and the outputs are
    scaled back.
    Returns {"diffuse", "specular" (transformed spaces), "diffuseLinear", "specularLinear",
             "default" (linear), each H x W x 3 float32 (with the default sink); "exposure"; "skipped":
             components run on no tile, "tilesRun" / "tilesSkipped": per component,
             "convergedPixels", "tiles", "tileShape" (window h, w), "featureSeconds", "networkSeconds"}.
    """
    source = ArraySource(layers) if isinstance(layers, dict) else layers
    factor = exposure_factor(source, exposure)
    if factor != 1.0:
        source = ExposedSource(source, factor)
    tile_size = tile_size or config.tileSize
    if choose_strategy(strategy, denoiser, source.shape, tile_size) == "rows":
        return _denoise_rows(denoiser, config, source, factor, tile_size, progress, skip_empty,
                             converged_passthrough, sink)
    grid = _Grid.of(source.shape, tile_size, config.receptiveRadius)
    m, half, c = config.receptiveRadius, config.reconPatchSize // 2, config.outputChannels
    own_sink = sink is None
    sink = ArraySink(grid.height, grid.width, c) if own_sink else sink
    depth_scale = image_depth_scale(source)
    networks = {"diffuse": ("diffInput", _component_function(denoiser, "diffuse", config)),
                "specular": ("specInput", _component_function(denoiser, "specular", config))}
    skip_empty = skip_empty and config.model == "KPCN"
    tiles_run = dict.fromkeys(networks, 0)
    converged_count = 0
    feature_seconds = network_seconds = 0.0
    with tqdm(total=grid.tiles, desc="tiles", unit="tile", leave=False,
              disable=not progress or grid.tiles < 2) as bar:   # closed on an error too (Ctrl-C)
        for y in range(0, grid.height, grid.tile_h):
            # one band of input lines for the row of tiles
            start = time.perf_counter()
            h = min(grid.tile_h, grid.height - y)
            row_index = grid.window_rows(y)
            top = int(row_index.min())
            band = source.rows(top, int(row_index.max()) + 1)
            local_rows = row_index - top
            output_rows = slice(y - top, y - top + h)
            converged = (converged_pixels({k: v[output_rows] for k, v in band.items()}) if converged_passthrough
                         else np.zeros((h, grid.width), bool))
            converged_count += int(converged.sum())
            out = {name: np.zeros((h, grid.width, c), np.float32) for name in networks}
            albedo = np.zeros((h, grid.width, c), np.float32)
            feature_seconds += time.perf_counter() - start
            for x in range(0, grid.width, grid.tile_w):
                # eq. 6 on the tile's window
                start = time.perf_counter()
                features = _tile_features(band, local_rows, grid.window_cols(x), depth_scale, config)
                w = min(grid.tile_w, grid.width - x)
                inner = (slice(1 + m, 1 + m + h), slice(1 + m, 1 + m + w))   # the tile's output pixels in the window
                albedo[:, x:x + w] = features["albedo"][inner]
                tile_converged = converged[:, x:x + w]
                feature_seconds += time.perf_counter() - start
                # each component's network on the window, unless its output is known without it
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
            # eq. 4 on the band, back to the frame's own brightness
            start = time.perf_counter()
            sink.write(y, _recombine(out, albedo, band["default"][output_rows], converged, factor))
            feature_seconds += time.perf_counter() - start
    result = {"exposure": factor, "strategy": "tiles", "skipped": [name for name in networks if not tiles_run[name]],
              "tilesRun": tiles_run, "tilesSkipped": {name: grid.tiles - n for name, n in tiles_run.items()},
              "convergedPixels": converged_count, "tiles": grid.tiles, "tileShape": grid.window_shape,
              "featureSeconds": feature_seconds, "networkSeconds": network_seconds}
    return (sink.arrays | result) if own_sink else result



def choose_strategy(strategy: str, denoiser, shape: tuple[int, int], tile_size: int) -> str:
    """'rows' or 'tiles' for a frame of `shape` (H, W). 'auto' streams the rows of a frame larger
    than one tile through a keras model; a frame that fits in one tile is one window either way
    (a stream would compute its m rows of lag again), and an exported model is a traced function
    of whole windows, so it takes tiles."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES} (got {strategy!r})")
    if isinstance(denoiser, ExportedDenoiser):
        if strategy == "rows":
            raise ValueError("an exported model evaluates by tiles only (strategy 'tiles' or 'auto')")
        return "tiles"
    if strategy == "auto":
        return "rows" if max(shape) > tile_size else "tiles"
    return strategy


def strip_rows(config: Config, shape: tuple[int, int], tile_size: int) -> int:
    """The rows of a stream's strip for a frame of `shape` (H, W): at most the strip of the extended
    width whose convolution input (strip + 2 halo rows) is about the window of a tile of
    `tile_size` ((t + 2m)^2 pixels), so --tileSize and --maxMemoryMB bound its memory alike, and at
    least 8; of those, the one that needs the fewest steps for the H + 2m rows a stream computes
    and, for that many steps, the fewest rows past them (the last step's rows beyond are waste)."""
    height, width = shape
    m, halo = config.receptiveRadius, config.kernelSize // 2
    largest = max(8, (tile_size + 2 * m) ** 2 // (width + 2 * m) - 2 * halo)
    steps = math.ceil((height + 2 * m) / largest)
    return max(8, math.ceil((height + 2 * m) / steps))


class _ExtendedRows:
    """The network inputs of a frame extended by m on every side (reflect_index), computed once per
    strip of `strip` extended rows at the full extended width We = W + 2m, and kept while needed.
    Extended row e is frame row e - m, extended column c frame column c - m. Each strip's features
    come from utilities.make_network_inputs on its rows and columns cut one larger at the top and
    left (the gradients), with the whole frame's depth scale: the values tiles get."""

    def __init__(self, source: BandSource, config: Config, strip: int, depth_scale: float,
                 converged_passthrough: bool):
        self.source, self.config, self.strip = source, config, strip
        self.height, self.width = source.shape
        self.m = config.receptiveRadius
        self.depth_scale, self.converged_passthrough = depth_scale, converged_passthrough
        self.cols = reflect_index(np.arange(-self.m - 1, self.width + self.m), self.width)
        self.strips: dict[int, dict[str, np.ndarray]] = {}

    def _compute(self, k: int) -> dict[str, np.ndarray]:
        e0 = k * self.strip
        rows = reflect_index(np.arange(e0 - self.m - 1, e0 + self.strip - self.m), self.height)
        top = int(rows.min())
        band = self.source.rows(top, int(rows.max()) + 1)
        local = rows - top
        features = _tile_features(band, local, self.cols, self.depth_scale, self.config)
        out = {key: features[key][1:, 1:] for key in ("diffInput", "specInput", "albedo", "finalInput")}
        out["converged"] = (converged_pixels({k_: v[local[1:]] for k_, v in band.items()})[:, self.cols[1:]]
                            if self.converged_passthrough else np.zeros(out["albedo"].shape[:2], bool))
        return out

    def rows(self, e0: int, e1: int, key: str) -> np.ndarray:
        """Extended rows [e0, e1) of one input ('diffInput', 'specInput', 'albedo', 'finalInput',
        'converged'), We wide."""
        first, last = e0 // self.strip, (e1 - 1) // self.strip
        for k in range(first, last + 1):
            if k not in self.strips:
                self.strips[k] = self._compute(k)
        joined = np.concatenate([self.strips[k][key] for k in range(first, last + 1)])
        return joined[e0 - first * self.strip:e1 - first * self.strip]

    def release_before(self, e: int) -> None:
        for k in [k for k in self.strips if (k + 1) * self.strip <= e]:
            del self.strips[k]


def _denoise_rows(denoiser, config: Config, source: BandSource, factor: float, tile_size: int, progress: bool,
                  skip_empty: bool, converged_passthrough: bool, sink: BandSink | None) -> dict:
    """denoise_image's 'rows' strategy: each component network streams down the extended frame
    (kpcnlib.streaming.ComponentStream), a strip of s rows at a time, at the full width, so every
    convolution is computed once; the frame's output comes a strip of s lines at a time.

    What a frame does not need is still not computed, a strip at a time: a component whose
    transformed colour is zero over the strip grown by k // 2 (KPCN, skip_empty) or whose strip is
    all converged pixels (converged_passthrough) does not run there; its stream starts again m rows
    above its next strip that runs (the m rows a new stream needs, as a tile's margin)."""
    height, width = source.shape
    m, half, c = config.receptiveRadius, config.reconPatchSize // 2, config.outputChannels
    strip = strip_rows(config, (height, width), tile_size)
    own_sink = sink is None
    sink = ArraySink(height, width, c) if own_sink else sink
    extended = _ExtendedRows(source, config, strip, image_depth_scale(source), converged_passthrough)
    keys = {"diffuse": "diffInput", "specular": "specInput"}
    streams = {name: _stream(getattr(denoiser, f"{name}Network"), config, strip, width + 2 * m) for name in keys}
    skip_empty = skip_empty and config.model == "KPCN"
    # per component: the extended row its stream reads next (None: no stream running) and its
    # outputs so far, {first frame row: strip x W x c}
    position: dict[str, int | None] = dict.fromkeys(keys)
    outputs: dict[str, dict[int, np.ndarray]] = {name: {} for name in keys}
    strips = math.ceil(height / strip)
    strips_run = dict.fromkeys(keys, 0)
    converged_count = 0
    feature_seconds = network_seconds = 0.0
    with tqdm(total=strips, desc="strips", unit="strip", leave=False, disable=not progress or strips < 2) as bar:
        for y in range(0, height, strip):
            h = min(strip, height - y)
            start = time.perf_counter()
            converged = extended.rows(y + m, y + m + h, "converged")[:, m:m + width]
            converged_count += int(converged.sum())
            out = {name: np.zeros((h, width, c), np.float32) for name in keys}
            feature_seconds += time.perf_counter() - start
            for name, key in keys.items():
                start = time.perf_counter()
                # the colour every output pixel's kernel reads: the strip grown by k // 2
                support = extended.rows(y + m - half, y + m + h + half, key)[:, m - half:m + width + half, :c]
                colour = support[half:half + h, half:half + width]
                runs = not ((skip_empty and not np.any(support)) or converged.all())
                feature_seconds += time.perf_counter() - start
                if not runs:
                    position[name] = None
                    out[name] = np.where(converged[..., None], colour, 0).astype(np.float32)
                    continue
                start, network_before = time.perf_counter(), network_seconds
                if position[name] is None:          # a new stream: its inputs from m rows above the strip's
                    streams[name].reset()
                    position[name], outputs[name] = y, {}
                done = outputs[name]
                while position[name] - 2 * m < y + h:   # its outputs so far end at frame row position - 2m
                    e = position[name]
                    rows = extended.rows(e, e + strip, key)
                    network_start = time.perf_counter()
                    step = streams[name].step(tf.constant(rows[None])).numpy()[0]
                    network_seconds += time.perf_counter() - network_start
                    done[e - 2 * m] = step[:, m - half:m - half + width]   # frame rows [e - 2m, e - 2m + strip)
                    position[name] = e + strip
                firsts = sorted(f for f in done if y - strip < f < y + h)
                joined = np.concatenate([done[f] for f in firsts])[y - firsts[0]:y - firsts[0] + h]
                for f in [f for f in done if f + strip <= y + strip]:   # no later strip reads them
                    del done[f]
                out[name] = np.where(converged[..., None], colour, joined)
                strips_run[name] += 1
                feature_seconds += time.perf_counter() - start - (network_seconds - network_before)
            start = time.perf_counter()
            albedo = extended.rows(y + m, y + m + h, "albedo")[:, m:m + width]
            noisy = extended.rows(y + m, y + m + h, "finalInput")[:, m:m + width]
            sink.write(y, _recombine(out, albedo, noisy, converged, factor))
            extended.release_before(min([p for p in position.values() if p is not None] + [y + strip]))
            feature_seconds += time.perf_counter() - start
            bar.update(1)
    result = {"exposure": factor, "strategy": "rows", "skipped": [name for name in keys if not strips_run[name]],
              "tilesRun": strips_run, "tilesSkipped": {name: strips - n for name, n in strips_run.items()},
              "convergedPixels": converged_count, "tiles": strips, "tileShape": (strip, width + 2 * m),
              "featureSeconds": feature_seconds, "networkSeconds": network_seconds}
    return (sink.arrays | result) if own_sink else result


# network -> {settings: traced tile function}. Weak keys, and the functions hold the network only
# weakly, so a model that is no longer used is freed together with its traced functions.
TILE_FUNCTIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _tile_function(network, config: Config):
    """One component on one tile: [1, h, w, 27] -> [1, h-k+1, w-k+1, 3] float32 (traced once per shape)."""
    settings = (config.model, config.reconPatchSize, config.outputChannels)
    functions = TILE_FUNCTIONS.setdefault(network, {})
    if settings not in functions:
        network_ref = weakref.ref(network)

        def run(window):
            colour = window[..., :config.outputChannels]
            return kpcn.reconstruct_component(network_ref()(window, training=False), colour, config)
        functions[settings] = TracedFromTheSecondCall(run, reduce_retracing=True)
    return functions[settings]


def _stream(network, config: Config, strip: int, width: int) -> ComponentStream:
    """The network's ComponentStream for strips of `strip` x `width` (kept with the traced tile
    functions, so a batch of frames of one size traces its step once)."""
    settings = ("stream", config.model, config.reconPatchSize, config.outputChannels, strip, width)
    functions = TILE_FUNCTIONS.setdefault(network, {})
    if settings not in functions:
        functions[settings] = ComponentStream(network, config, strip, width)
    return functions[settings]


def _component_function(denoiser, name: str, config: Config):
    """One component of a denoiser on one tile: [1, h, w, 27] -> [1, h-k+1, w-k+1, 3] float32."""
    if isinstance(denoiser, ExportedDenoiser):
        return denoiser.component(name)
    return _tile_function(getattr(denoiser, f"{name}Network"), config)
