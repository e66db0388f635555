"""Buffer files and the network input (the release's `utilities.py`).

A buffer file is one multichannel OpenEXR per render (docs/format.md §1). This module
reads and writes it, validates it, and turns it into the 27-channel input of eq. 6 for each
component (format §2). `make_network_inputs` is the single preprocessing function: training
patches and whole-image evaluation both go through it, so the two cannot drift apart.

Arrays are H x W x C (NHWC without the batch axis), float32 unless stated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import secrets
import warnings

import numpy as np
import OpenEXR

# format §2.
EPSILON = 0.00316            # albedo offset of the diffuse demodulation (the diffuse demodulation, unnumbered in the paper)
SPECULAR_VARIANCE_EPS = 1e-5  # offset of the 'paper' specular variance (eq. 5)
SPECULAR_VARIANCE_MODES = ("paper", "delta")

COLOUR_LAYERS = ("default", "diffuse", "specular", "albedo", "normal")
FEATURE_LAYERS = COLOUR_LAYERS + ("depth",)
ALL_LAYERS = FEATURE_LAYERS + tuple(name + "Variance" for name in FEATURE_LAYERS)
# What the network input and the targets need; `defaultVariance` is written but not used.
REQUIRED_NOISY_LAYERS = tuple(name for name in ALL_LAYERS if name != "defaultVariance")
REQUIRED_REFERENCE_LAYERS = ("default", "diffuse", "specular", "albedo")

# Channel layout of diffInput / specInput (format §2 table): name -> (first, last + 1).
INPUT_CHANNEL_LAYOUT = {
    "colour": (0, 3),
    "gradNormal": (3, 9),
    "normalVariance": (9, 10),
    "gradDepth": (10, 12),
    "depthVariance": (12, 13),
    "gradAlbedo": (13, 19),
    "albedoVariance": (19, 20),
    "gradColour": (20, 26),
    "colourVariance": (26, 27),
}
INPUT_CHANNELS = 27

_FLOAT32_MAX = float(np.finfo(np.float32).max)


# ================================================================================================
# Errors, and writing files so that nothing already written is lost
# ================================================================================================

class KpcnError(Exception):
    """The base class of the project's errors: bad input or a failed write, never a bug.

    The message is one line that names the file or flag and what is wrong. Every command catches
    this class alone (initialize.Command.run), so a programming error still shows its traceback.
    """


class BufferFileError(KpcnError, ValueError):
    """A buffer file that cannot be used; the message names the file and what is wrong."""


class OutputError(KpcnError, OSError):
    """An output file could not be written; the message names it. Nothing partial is left."""


def _create_temporary(directory: str, prefix: str, suffix: str) -> str:
    """Create a new empty file in `directory` and return its path. Unlike mkstemp (always 0600) its
    mode is 0666 less the umask, so a finished output is as readable as one open() writes."""
    for _ in range(100):
        path = os.path.join(directory, prefix + secrets.token_hex(6) + suffix)
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory}: no free temporary name")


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
        tmp = _create_temporary(directory, "." + os.path.basename(path) + ".", suffix)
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


def make_folder(path: str) -> str:
    """os.makedirs(path, exist_ok=True), failing with an OutputError that names the folder."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot make this folder ({e.strerror or e})") from e
    return path


def write_text_atomic(path: str, text: str) -> None:
    """Write `text` to `path` so that `path` is either the old file or the complete new one."""
    with atomic_output(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)


class NonFiniteInputWarning(UserWarning):
    """Non-finite values in a buffer file were replaced by 0."""


# ================================================================================================
# Buffer files (format §1)
# ================================================================================================

@dataclasses.dataclass
class BufferFile:
    """The layers of one buffer file.

    layers: name -> float32 array, H x W x 3 for colour layers, H x W x 1 for `depth` and for
        every `<layer>Variance`.
    attributes: the header attributes whose names start with `kpcn.`.
    nonfinite: layer name -> number of non-finite values that were set to 0 on read.
    """

    path: str
    layers: dict[str, np.ndarray]
    attributes: dict[str, object]
    nonfinite: dict[str, int]

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.layers.values())).shape[:2]


# Channel names accepted for each kind of layer, in order of preference (format §1).
_COLOUR_CHANNELS = (("R", "G", "B"),)
_NORMAL_CHANNELS = (("R", "G", "B"), ("X", "Y", "Z"))
_DEPTH_CHANNELS = (("Y",), ("Z",), ("R",))
_VARIANCE_CHANNELS = (("Y",), ("R", "G", "B"), ("X", "Y", "Z"))


def _channel_candidates(layer: str) -> list[tuple[str, ...]]:
    """Full channel names that may hold `layer`, most preferred first."""
    if layer.endswith("Variance"):
        groups = _VARIANCE_CHANNELS
    elif layer == "depth":
        groups = _DEPTH_CHANNELS
    elif layer == "normal":
        groups = _NORMAL_CHANNELS
    else:
        groups = _COLOUR_CHANNELS
    # Complete triples first: an X/Y/Z variance also contains a `.Y` that must not be read alone.
    groups = sorted(groups, key=len, reverse=True)
    candidates = [tuple(f"{layer}.{c}" for c in group) for group in groups]
    if layer == "default":
        candidates.append(("R", "G", "B"))  # plain RGB when there is no `default` layer
    return candidates


def read_exr_channels(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, {full channel name: H x W array}) of an OpenEXR file, every part of a multi-part
    file included (their channels by their full names). Raises BufferFileError naming the file
    when it is missing or unreadable, or when channels differ in size (subsampled)."""
    if not os.path.isfile(path):   # before OpenEXR, which also prints its own message for it
        raise BufferFileError(f"{path}: no such file")
    try:
        exr = OpenEXR.File(path, separate_channels=True)
        header, channels = dict(exr.header()), {}
        for part in exr.parts:
            channels.update({name: channel.pixels for name, channel in part.channels.items()})
    except Exception as e:  # OpenEXR raises RuntimeError / OSError / others for bad files
        raise BufferFileError(f"{path}: cannot be read as OpenEXR ({e})") from e
    shapes = {np.shape(pixels) for pixels in channels.values()}
    if len(shapes) > 1:
        raise BufferFileError(f"{path}: channels have different sizes {sorted(shapes)} "
                              "(subsampled channels are not supported)")
    return header, channels


def _layer_channels(path: str, available, required: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    """layer -> the channel names that hold it (format §1 candidates), for every layer present;
    BufferFileError naming the file and the layer when a required one is missing."""
    found = {}
    for layer in ALL_LAYERS:
        names = next((c for c in _channel_candidates(layer) if all(n in available for n in c)), None)
        if names is None:
            if layer in required:
                raise BufferFileError(f"{path}: missing layer '{layer}' (looked for channels "
                                      f"{' or '.join('/'.join(c) for c in _channel_candidates(layer))})")
            continue
        found[layer] = names
    return found


def _assemble_layer(layer: str, planes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One layer from its channel planes: H x W x C float32 (a 3-channel variance averaged to one),
    non-finite values set to 0; returns (array, mask of the values that were not finite)."""
    array = np.stack([np.asarray(plane, dtype=np.float32) for plane in planes], axis=-1)
    if layer.endswith("Variance") and array.shape[-1] == 3:
        array = array.mean(axis=-1, keepdims=True)
    bad = ~np.isfinite(array)
    return (np.where(bad, np.float32(0), array) if bad.any() else array), bad


def _warn_nonfinite(path: str, layer: str, bad: np.ndarray, row_offset: int = 0, more: str = "") -> None:
    y, x = np.argwhere(bad)[0][:2]
    warnings.warn(f"{path}: layer '{layer}' has {int(bad.sum())} non-finite values (first at "
                  f"y={y + row_offset}, x={x}){more}; they were set to 0", NonFiniteInputWarning, stacklevel=3)


def read_buffers(path: str, required: tuple[str, ...] = REQUIRED_NOISY_LAYERS) -> BufferFile:
    """Read a buffer file; every layer in `required` must be there, others are read when present.

    Half-float channels are converted to float32, 3-channel variances are averaged to one channel,
    and non-finite values become 0 (counted in `nonfinite`, with a NonFiniteInputWarning).
    Raises BufferFileError naming the file for an unreadable file, a missing layer or channels of
    different sizes. BufferBands reads the same layers a band of scanlines at a time.
    """
    header, channels = read_exr_channels(path)
    layers: dict[str, np.ndarray] = {}
    nonfinite: dict[str, int] = {}
    for layer, names in _layer_channels(path, channels, required).items():
        layers[layer], bad = _assemble_layer(layer, [channels[n] for n in names])
        if bad.any():
            _warn_nonfinite(path, layer, bad)
            nonfinite[layer] = int(bad.sum())
    attributes = {k: v for k, v in header.items() if k.startswith("kpcn.")}
    return BufferFile(path=path, layers=layers, attributes=attributes, nonfinite=nonfinite)


# Lines per chunk of a scanline file, by OpenEXR compression id (NO, RLE, ZIPS, ZIP, PIZ, PXR24,
# B44, B44A, DWAA, DWAB), and the ids whose data check_scanline_chunks can decompress (zlib).
_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
_ZLIB_COMPRESSIONS = {2, 3}


def check_scanline_chunks(path: str) -> None:
    """Check the structure of a single-part scanline OpenEXR file chunk by chunk, reading one chunk
    at a time: the header, the offset table, each chunk's line number and size and, for
    uncompressed and ZIP/ZIPS files (the project writes ZIP), the chunk's data, which zlib's
    checksum proves intact and whose size must be what the channels need.

    OpenEXR's scanline-range reader (BufferBands) can crash the process on a damaged chunk (a
    segmentation fault, measured on a file with flipped bytes), so BufferBands runs this first.
    Other compressions are checked for structure only. Raises BufferFileError naming the file."""
    import struct
    import zlib

    def fail(reason):
        raise BufferFileError(f"{path}: damaged OpenEXR file ({reason})")

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(min(size, 1 << 20))
        if len(head) < 8 or head[:4] != b"\x76\x2f\x31\x01":
            fail("not an OpenEXR file")
        version = struct.unpack("<I", head[4:8])[0]
        if version & 0xff != 2 or version & (0x200 | 0x800 | 0x1000):
            fail("not a single-part scanline file") if version & 0xff == 2 else fail(f"unknown version {version & 0xff}")
        pos, attributes = 8, {}
        try:
            while True:
                end = head.index(b"\0", pos)
                name = head[pos:end].decode("utf-8")   # the scanline reader crashes on names that are not text
                pos = end + 1
                if not name:
                    break
                end = head.index(b"\0", pos)
                kind = head[pos:end].decode("utf-8")
                length = struct.unpack("<i", head[end + 1:end + 5])[0]
                pos = end + 5
                if length < 0 or pos + length > len(head):
                    fail(f"attribute '{name}' runs past the header")
                attributes[name] = (kind, head[pos:pos + length])
                if kind == "string":
                    head[pos:pos + length].decode("utf-8")
                pos += length
        except UnicodeDecodeError:
            fail("an attribute whose name or text is not UTF-8")
        except (ValueError, struct.error):
            fail("the header does not end")
        for required in ("channels", "compression", "dataWindow"):
            if required not in attributes:
                fail(f"no '{required}' in the header")
        compression = attributes["compression"][1][0] if attributes["compression"][1] else -1
        if compression not in _LINES_PER_CHUNK:
            fail(f"unknown compression {compression}")
        x0, y0, x1, y1 = struct.unpack("<iiii", attributes["dataWindow"][1][:16])
        width, height = x1 - x0 + 1, y1 - y0 + 1
        if width < 1 or height < 1:
            fail(f"data window of {width}x{height}")
        channel_list, bytes_per_pixel, at, names = attributes["channels"][1], 0, 0, []
        while at < len(channel_list) and channel_list[at:at + 1] != b"\0":
            end = channel_list.index(b"\0", at)
            try:
                names.append(channel_list[at:end].decode("utf-8"))
            except UnicodeDecodeError:
                fail("a channel name that is not text")
            pixel_type = struct.unpack("<i", channel_list[end + 1:end + 5])[0]
            sampling = struct.unpack("<ii", channel_list[end + 9:end + 17])
            if pixel_type not in (0, 1, 2):
                fail("a channel of unknown pixel type")
            if sampling != (1, 1):
                fail(f"a channel sampled {sampling} (subsampled channels are not supported)")
            bytes_per_pixel += 2 if pixel_type == 1 else 4
            at = end + 17
        if names != sorted(set(names), key=lambda n: n.encode()):   # the format keeps them sorted and unique
            fail("the channel list is not sorted or has a name twice")
        lines = _LINES_PER_CHUNK[compression]
        chunks = -(-height // lines)
        f.seek(pos)
        table = f.read(8 * chunks)
        if len(table) != 8 * chunks:
            fail("the offset table is cut short")
        for index, offset in enumerate(struct.unpack(f"<{chunks}Q", table)):
            if not pos + 8 * chunks <= offset <= size - 8:
                fail(f"chunk {index} lies outside the file (truncated?)")
            f.seek(offset)
            line, length = struct.unpack("<ii", f.read(8))
            expected_line = y0 + index * lines
            chunk_lines = min(lines, y1 + 1 - expected_line)
            if line != expected_line or length <= 0 or offset + 8 + length > size:
                fail(f"chunk {index} (lines {expected_line - y0}-{expected_line - y0 + chunk_lines - 1}) is damaged")
            if compression in _ZLIB_COMPRESSIONS or compression == 0:
                raw = bytes_per_pixel * width * chunk_lines
                data = f.read(length)
                if compression and length < raw:
                    try:
                        data = zlib.decompress(data)
                    except zlib.error:
                        fail(f"chunk {index} (lines {expected_line - y0}-{expected_line - y0 + chunk_lines - 1}) "
                             "does not decompress")
                if len(data) != raw:
                    fail(f"chunk {index} holds {len(data)} bytes, its lines need {raw}")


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
            self._file = OpenEXR.InputFile(path)
            header = self._file.header()
        except Exception as e:  # OpenEXR raises several types for bad files
            raise BufferFileError(f"{path}: cannot be read as OpenEXR ({e})") from e
        window = header["dataWindow"]
        self.path, self._y0 = path, window.min.y
        self.shape = (window.max.y - window.min.y + 1, window.max.x - window.min.x + 1)
        self._layers = _layer_channels(path, header["channels"], required)
        sampling = {(c.xSampling, c.ySampling) for c in header["channels"].values()}
        if sampling - {(1, 1)}:
            raise BufferFileError(f"{path}: subsampled channels are not supported")
        self.attributes = {k: v.decode() if isinstance(v, bytes) else v for k, v in header.items()
                           if k.startswith("kpcn.")}
        self.layers = tuple(self._layers)
        self.nonfinite: dict[str, int] = {}

    def rows(self, y0: int, y1: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        import Imath

        height, width = y1 - y0, self.shape[1]
        out = {}
        for layer in layers or self.layers:
            try:
                planes = [np.frombuffer(self._file.channel(name, Imath.PixelType(Imath.PixelType.FLOAT),
                                                           self._y0 + y0, self._y0 + y1 - 1),
                                        np.float32).reshape(height, width) for name in self._layers[layer]]
            except Exception as e:  # a truncated or damaged file fails here, band by band
                raise BufferFileError(f"{self.path}: cannot read lines {y0}-{y1 - 1} of '{layer}' ({e})") from e
            out[layer], bad = _assemble_layer(layer, planes)
            if bad.any():
                if layer not in self.nonfinite:
                    _warn_nonfinite(self.path, layer, bad, y0, " in this band, maybe more below")
                self.nonfinite[layer] = self.nonfinite.get(layer, 0) + int(bad.sum())
        return out

    def depth_scale(self, band: int = 256) -> float:
        """depth_scale of the whole image's depth, read band by band."""
        return max(depth_scale(self.rows(y, min(y + band, self.shape[0]), ("depth",))["depth"])
                   for y in range(0, self.shape[0], band))


@contextlib.contextmanager
def band_writer(path: str, width: int, height: int, layers: dict[str, int], attributes: dict | None = None):
    """Write a buffer file band by band: yields write(rows), rows = {layer: h x W x C}, called with
    consecutive bands from the top. layers: name -> channels (3 or 1). The file appears under its
    name only when every line was written (atomic_output); an incomplete one is removed."""
    import Imath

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


def write_buffers(path: str, layers: dict[str, np.ndarray], attributes: dict[str, object] | None = None,
                 half: bool = False) -> None:
    """Write a buffer file atomically (a temporary file in the same folder, then a rename).

    layers: name -> H x W x 3 (colour layers) or H x W x 1 / H x W (depth, variances).
    attributes: header attributes (int, float or str), e.g. {"kpcn.spp": 16}.
    half: store half floats instead of float32 (for tests of the reader; the project writes float32).
    """
    unknown = set(layers) - set(ALL_LAYERS)
    if unknown:
        raise ValueError(f"{path}: unknown layers {sorted(unknown)}")
    dtype = np.float16 if half else np.float32
    channels = {}
    shape = None
    for layer, array in layers.items():
        array = np.asarray(array)
        if array.ndim == 2:
            array = array[..., None]
        expected = 3 if layer in COLOUR_LAYERS else 1
        if array.ndim != 3 or array.shape[-1] != expected:
            raise ValueError(f"{path}: layer '{layer}' must be H x W x {expected}, got {array.shape}")
        if shape is not None and array.shape[:2] != shape:
            raise ValueError(f"{path}: layer '{layer}' is {array.shape[:2]}, other layers {shape}")
        shape = array.shape[:2]
        names = ("R", "G", "B") if expected == 3 else ("Y",)
        for i, name in enumerate(names):
            channels[f"{layer}.{name}"] = np.ascontiguousarray(array[..., i], dtype=dtype)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes or {})

    with atomic_output(path, ".tmp.exr") as tmp:
        OpenEXR.File(header, channels).write(tmp)


# ================================================================================================
# Feature transforms (format §2). Each forward transform sits beside its inverse.
# They use only operators or dispatch on the array type, so model.py applies the inverses to
# TensorFlow tensors with the same code.
# ================================================================================================

def _is_numpy(x) -> bool:
    return isinstance(x, (np.ndarray, np.generic, float, int))


def CalcGrad(image: np.ndarray) -> np.ndarray:
    """Finite differences of an H x W x C image -> H x W x 2C: [Gx (C), Gy (C)].

    Gx[:, x] = I[:, x] - I[:, x-1], Gy[y, :] = I[y, :] - I[y-1, :]; first column of Gx and first
    row of Gy are 0 (format §2).
    """
    gx = np.zeros_like(image)
    gy = np.zeros_like(image)
    gx[:, 1:] = image[:, 1:] - image[:, :-1]
    gy[1:] = image[1:] - image[:-1]
    return np.concatenate([gx, gy], axis=-1)


def demodulate_albedo(diffuse, albedo):
    """Diffuse colour divided by albedo (the diffuse demodulation, unnumbered in the paper): c~ = diffuse / (albedo + eps). H x W x 3."""
    return diffuse / (albedo + EPSILON)


def ApplyAlbedo(irradiance, albedo):
    """Inverse of demodulate_albedo (the diffuse term of eq. 4): (albedo + eps) * c~."""
    return irradiance * (albedo + EPSILON)


def log_transform(specular):
    """Specular colour to log space (the specular log transform, unnumbered in the paper): c~ = log(1 + max(specular, 0))."""
    if _is_numpy(specular):
        return np.log1p(np.maximum(specular, 0))
    import tensorflow as tf
    return tf.math.log1p(tf.maximum(specular, 0))


def exp_transform(log_specular):
    """Inverse of log_transform (the specular term of eq. 4): exp(c~) - 1."""
    if _is_numpy(log_specular):
        return np.expm1(log_specular)
    import tensorflow as tf
    return tf.math.expm1(log_specular)


def demodulated_diffuse_variance(diffuse_variance: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Variance of the demodulated diffuse colour (eq. 5): var * mean_c((albedo + eps)^-2). H x W x 1."""
    return diffuse_variance * np.mean((albedo + EPSILON) ** -2.0, axis=-1, keepdims=True)


def log_specular_variance(specular_variance: np.ndarray, specular: np.ndarray, mode: str = "paper") -> np.ndarray:
    """Variance of the log specular colour (eq. 5), H x W x 1.

    mode 'paper': var / (mean_c(log(1 + specular)) + 1e-5)^2 (the paper's approximation).
    mode 'delta': var / (1 + mean_c(max(specular, 0)))^2 (first-order exact: d log(1+x)/dx = 1/(1+x)).
    """
    if mode == "paper":
        scale = np.mean(log_transform(specular), axis=-1, keepdims=True) + SPECULAR_VARIANCE_EPS
    elif mode == "delta":
        scale = 1.0 + np.mean(np.maximum(specular, 0), axis=-1, keepdims=True)
    else:
        raise ValueError(f"unknown specularVarianceMode '{mode}' (expected one of {SPECULAR_VARIANCE_MODES})")
    return specular_variance / scale ** 2


def depth_scale(depth: np.ndarray) -> float:
    """max_image(max(depth, 0)), ignoring non-finite values (the depth normalisation's scale)."""
    depth = _finite_float64(depth)
    return float(np.maximum(depth, 0).max()) if depth.size else 0.0


def normalize_depth(depth: np.ndarray, depth_variance: np.ndarray,
                   scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth divided by the image's maximum depth, and its variance by the maximum squared.

    d = max(depth, 0) / max_image(depth), 0 where the maximum is 0. Both H x W x 1.
    scale: the whole image's maximum (depth_scale) when `depth` is a tile of it.
    """
    depth = np.maximum(depth, 0)
    if scale is None:
        scale = float(depth.max()) if depth.size else 0.0
    if scale <= 0:
        return np.zeros_like(depth), np.zeros_like(depth_variance)
    return depth / scale, depth_variance / scale ** 2


# Exposure (format §1 kpcn.exposure): a power of two that brings a frame's 90th-percentile luminance
# to about 0.8. Light transport is linear in the emitters, so scaling the radiance layers by s (their
# variances by s^2) is the render of the scene with every emitter s times brighter, and a power of
# two scales floats exactly. The datasets choose it from the reference (renderer/dataset.py);
# evaluation from the noisy colour (denoiser.denoise_image), so a frame reaches the networks at the
# brightness they were trained at, and the output is scaled back.
EXPOSURE_PERCENTILE = 90
EXPOSURE_TARGET = 0.8
EXPOSURE_LIMIT = 8   # |log2 s| at most
RADIANCE_LAYERS = ("default", "diffuse", "specular")
RADIANCE_VARIANCES = ("defaultVariance", "diffuseVariance", "specularVariance")
LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)   # Rec. 709


def luminance(colour) -> np.ndarray:
    """Rec. 709 luminance of an [..., 3] colour, float64, non-finite values as 0."""
    return _finite_float64(colour) @ np.array(LUMINANCE_WEIGHTS)


def exposure_from_luminance(values) -> float:
    """The exposure factor for a frame of these luminances (any shape): a power of two, 1 for a
    black frame."""
    level = float(np.percentile(values, EXPOSURE_PERCENTILE)) if np.size(values) else 0.0
    if not level > 0 or not np.isfinite(level):
        return 1.0   # a black frame: nothing to choose from
    return float(2.0 ** np.clip(np.round(np.log2(EXPOSURE_TARGET / level)), -EXPOSURE_LIMIT, EXPOSURE_LIMIT))


def exposure_for(default) -> float:
    """The exposure factor of a frame from its colour `default` (H x W x 3)."""
    return exposure_from_luminance(luminance(default))


def expose(layers: dict, factor: float) -> dict:
    """The layers with every emitter `factor` times brighter (radiance x factor, its variances x
    factor^2, float32 arrays clamped to float32's range so nothing becomes Inf); albedo, normal and
    depth do not depend on the emitters. The inverse is expose(layers, 1 / factor), exact for a
    power of two (and values that did not reach the clamp)."""
    out = dict(layers)
    for names, scale in ((RADIANCE_LAYERS, factor), (RADIANCE_VARIANCES, factor ** 2)):
        for name in names:
            if name in out:
                scaled = out[name] * scale
                if isinstance(scaled, np.ndarray) and scaled.dtype == np.float32:
                    scaled = np.clip(scaled, -_FLOAT32_MAX, _FLOAT32_MAX)
                out[name] = scaled
    return out


def _finite_float64(array) -> np.ndarray:
    """float64 copy with non-finite values set to 0 (as read_buffers does for files)."""
    return np.nan_to_num(np.asarray(array, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)


def _to_float32(array: np.ndarray) -> np.ndarray:
    """Cast to float32, clamping to its range so that an overflow never becomes Inf."""
    return np.clip(array, -_FLOAT32_MAX, _FLOAT32_MAX).astype(np.float32)


DECOMPOSITIONS = ("diffuse-specular", "none")


def merge_components(layers: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The layers of a frame without the diffuse/specular split (the ablation --decomposition=none).

    The whole colour becomes the specular component (so it goes through the log transform and the
    specular network) and the diffuse component is zero (its tiles are skipped in evaluation). The
    inverse is eq. 4 itself: albedo * 0 + exp(log(1 + default)) - 1 = default. The colour variance
    is defaultVariance where the file has it, else diffuseVariance + specularVariance (the
    covariance of the two components is not in the files). Works on noisy and reference layers.
    """
    merged = dict(layers)
    merged["specular"] = layers["default"]
    merged["diffuse"] = np.zeros_like(layers["default"])
    if "specularVariance" in layers:
        merged["specularVariance"] = (layers["defaultVariance"] if "defaultVariance" in layers
                                      else _finite_float64(layers["diffuseVariance"])
                                      + _finite_float64(layers["specularVariance"]))
        merged["diffuseVariance"] = np.zeros_like(layers["diffuseVariance"])
    return merged


def _decompose(layers: dict[str, np.ndarray], decomposition: str) -> dict[str, np.ndarray]:
    if decomposition == "diffuse-specular":
        return layers
    if decomposition == "none":
        return merge_components(layers)
    raise ValueError(f"unknown decomposition '{decomposition}' (expected one of {DECOMPOSITIONS})")


def make_network_inputs(layers: dict[str, np.ndarray], specular_variance_mode: str = "paper",
                      depth_scale: float | None = None,
                      decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """The network inputs of eq. 6 from the layers of a noisy buffer file.

    Every channel is per pixel except the gradients (CalcGrad: the pixel above and to the left)
    and the depth scale (the image's maximum depth). A tile of an image therefore gets the
    image's features when it is cut one pixel larger at the top and left (that row and column
    are then dropped) and `depth_scale` is the image's depth_scale; whole-image evaluation does that.

    Returns float32 arrays:
      diffInput, specInput: H x W x 27 in the format §2 order (INPUT_CHANNEL_LAYOUT);
      finalInput: the noisy `default`, H x W x 3;
      albedo: the noisy albedo (used by eq. 4 to remodulate), H x W x 3.
    Computed in float64 so the divisions by small albedo or variance scales do not lose precision.
    decomposition: 'none' denoises the whole colour as one component (merge_components).
    """
    layers = _decompose(layers, decomposition)
    # read_buffers has already zeroed non-finite values of files; arrays from elsewhere get the same.
    f64 = {name: _finite_float64(layers[name]) for name in REQUIRED_NOISY_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)  # a negative albedo is not physical; it could cancel eps
    depth, depth_variance = normalize_depth(f64["depth"], f64["depthVariance"], depth_scale)
    shared = [
        CalcGrad(f64["normal"]), f64["normalVariance"],
        CalcGrad(depth), depth_variance,
        CalcGrad(albedo), f64["albedoVariance"],
    ]

    def component(colour, variance):
        return _to_float32(np.concatenate([colour] + shared + [CalcGrad(colour), variance], axis=-1))

    diffuse = demodulate_albedo(f64["diffuse"], albedo)
    specular = log_transform(f64["specular"])
    return {
        "diffInput": component(diffuse, demodulated_diffuse_variance(f64["diffuseVariance"], albedo)),
        "specInput": component(specular, log_specular_variance(f64["specularVariance"], f64["specular"],
                                                          specular_variance_mode)),
        "finalInput": _to_float32(f64["default"]),
        "albedo": _to_float32(albedo),
    }


def make_targets(layers: dict[str, np.ndarray], decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """Training targets from a reference buffer file (format §2), float32 H x W x 3.

    diffGt: reference diffuse / (reference albedo + eps); specGt: log(1 + reference specular);
    finalGt: reference `default`. decomposition: as make_network_inputs.
    """
    layers = _decompose(layers, decomposition)
    f64 = {name: _finite_float64(layers[name]) for name in REQUIRED_REFERENCE_LAYERS}
    albedo = np.maximum(f64["albedo"], 0)
    return {
        "diffGt": _to_float32(demodulate_albedo(f64["diffuse"], albedo)),
        "specGt": _to_float32(log_transform(f64["specular"])),
        "finalGt": _to_float32(f64["default"]),
    }


def ConvertExrToTensor(noisyPath: str, referencePath: str | None = None,
                       specularVarianceMode: str = "paper",
                       decomposition: str = "diffuse-specular") -> dict[str, np.ndarray]:
    """Network inputs (and targets, when a reference is given) of one frame, from buffer files.

    Returns float32 arrays keyed diffInput, specInput [H, W, 27]; finalInput, albedo [H, W, 3];
    and with a reference also diffGt, specGt, finalGt [H, W, 3].
    """
    return _read_frame(noisyPath, referencePath, specularVarianceMode, decomposition)[0]


def _read_frame(noisy_path: str, reference_path: str | None, specular_variance_mode: str,
                decomposition: str = "diffuse-specular") -> tuple[dict, dict]:
    """ConvertExrToTensor's arrays and the noisy file's layers (patch sampling needs both; one read)."""
    noisy = read_buffers(noisy_path, REQUIRED_NOISY_LAYERS)
    data = make_network_inputs(noisy.layers, specular_variance_mode, decomposition=decomposition)
    if reference_path is not None:
        reference = read_buffers(reference_path, REQUIRED_REFERENCE_LAYERS)
        if reference.shape != noisy.shape:
            raise BufferFileError(f"{reference_path}: reference is {reference.shape[1]}x{reference.shape[0]} "
                                  f"but {noisy_path} is {noisy.shape[1]}x{noisy.shape[0]}")
        data.update(make_targets(reference.layers, decomposition))
    return data, noisy.layers


# ================================================================================================
# Frames of a dataset: which reference belongs to which noisy file
# ================================================================================================

_SPP_SUFFIX = re.compile(r"_\d+spp$")


def reference_for(noisy_path: str, gt_dir: str) -> str:
    """The reference of a noisy buffer file: gt_dir/<same name>, else gt_dir/<name without _<N>spp>.

    The release paired files by name; make_dataset.py renders one reference per scene variant
    for noisy renders at several sample counts, hence the fallback. Raises BufferFileError.
    """
    name = os.path.basename(noisy_path)
    same = os.path.join(gt_dir, name)
    if os.path.exists(same):
        return same
    stem, extension = os.path.splitext(name)
    shared = os.path.join(gt_dir, _SPP_SUFFIX.sub("", stem) + extension)
    if shared != same and os.path.exists(shared):
        return shared
    raise BufferFileError(f"{noisy_path}: no reference in {gt_dir} (looked for {name}"
                          + (f" and {os.path.basename(shared)})" if shared != same else ")"))


def list_frames(input_dir: str, gt_dir: str | None) -> list[tuple[str, str | None]]:
    """(noisy, reference) paths of every .exr in input_dir, sorted by name (reference None without gt_dir)."""
    if not os.path.isdir(input_dir):
        raise BufferFileError(f"{input_dir}: no such folder of noisy buffer files")
    names = sorted(n for n in os.listdir(input_dir) if n.lower().endswith(".exr") and not n.startswith("."))
    if not names:
        raise BufferFileError(f"{input_dir}: no .exr buffer files")
    return [(os.path.join(input_dir, n), reference_for(os.path.join(input_dir, n), gt_dir) if gt_dir else None)
            for n in names]


# ================================================================================================
# Patches (format §6)
# ================================================================================================

# Channels of specInput that differ from diffInput; the others (normal, depth, albedo and their
# gradients and variances) are the same in both and are stored once per patch.
_COMPONENT_CHANNELS = ("colour", "gradColour", "colourVariance")
SPECULAR_ONLY_CHANNELS = sum(INPUT_CHANNEL_LAYOUT[n][1] - INPUT_CHANNEL_LAYOUT[n][0] for n in _COMPONENT_CHANNELS)
MAX_PATCH_OVERLAP = 4          # at most this many patches per pixel on average
UNIFORM_SAMPLING_SHARE = 0.2   # share of the patch pdf that is uniform, so easy regions are seen too


def _specular_only(spec_input: np.ndarray) -> np.ndarray:
    return np.concatenate([spec_input[..., slice(*INPUT_CHANNEL_LAYOUT[n])] for n in _COMPONENT_CHANNELS], axis=-1)


def _specular_input(diff_input, specular_only):
    """Rebuild specInput from diffInput's shared channels and the specular-only channels.

    Works on NumPy arrays and tensors (tf.concat) alike; the inverse of _specular_only."""
    concat = np.concatenate if _is_numpy(diff_input) else _tf().concat
    parts, offset = [], 0
    for name, (first, last) in INPUT_CHANNEL_LAYOUT.items():
        if name in _COMPONENT_CHANNELS:
            parts.append(specular_only[..., offset:offset + last - first])
            offset += last - first
        else:
            parts.append(diff_input[..., first:last])
    return concat(parts, axis=-1)


PATCH_SAMPLINGS = ("sample-variance", "patch-variance", "uniform")


def _window_sums(image: np.ndarray, p: int) -> np.ndarray:
    """Sum of image (H x W) over every p x p window, (H-p+1) x (W-p+1), by an integral image."""
    integral = np.pad(image.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    return integral[p:, p:] - integral[:-p, p:] - integral[p:, :-p] + integral[:-p, :-p]


def _spatial_variance(image: np.ndarray, p: int) -> np.ndarray:
    """Variance over each p x p window of an H x W x C image, summed over channels: (H-p+1) x (W-p+1)."""
    total = 0.0
    for channel in np.moveaxis(image, -1, 0):
        channel = channel - channel.mean()   # centred: E[x^2] - E[x]^2 cancels less, and 0 for a flat image
        mean = _window_sums(channel, p) / p ** 2
        total = total + np.maximum(_window_sums(channel ** 2, p) / p ** 2 - mean ** 2, 0)
    return total


def patch_sampling_pdf(layers: dict[str, np.ndarray], patch_size: int,
                       mode: str = "sample-variance") -> np.ndarray:
    """Probability of each patch position (its top-left pixel), favouring hard regions.

    The paper (section 5.1) samples 400 patches per 1080p frame, not uniformly, "so the network sees
    the hard cases", following Gharbi et al. 2016; it does not give a formula. The modes:
      'sample-variance': a pixel's difficulty is h = relative colour sample variance / its image mean
        + normal sample variance / its image mean, with the relative colour variance
        (diffuseVariance + specularVariance) / (mean_c(default)^2 + 0.01); a patch scores the sum of h.
      'patch-variance': a patch scores the spatial variance over it of the noisy colour
        (log(1 + default), so one emitter does not decide) and of the normals, each divided by its
        mean over the frame's patches and added (variation of colour and geometry over the patch).
      'uniform': every position alike.
    The scores are normalised and mixed with a uniform share (UNIFORM_SAMPLING_SHARE), so easy regions
    are seen too. Returns (H-P+1) x (W-P+1) float64 summing to 1.
    """
    if mode not in PATCH_SAMPLINGS:
        raise ValueError(f"unknown patchSampling '{mode}' (expected one of {PATCH_SAMPLINGS})")
    p = patch_size
    height, width = layers["default"].shape[:2]
    uniform = np.full((height - p + 1, width - p + 1), 1.0 / ((height - p + 1) * (width - p + 1)))
    if mode == "uniform":
        return uniform
    if mode == "sample-variance":
        f64 = {k: _finite_float64(layers[k]) for k in ("default", "diffuseVariance", "specularVariance",
                                                       "normalVariance")}
        brightness = np.mean(f64["default"], axis=-1) ** 2 + 0.01
        colour = np.maximum(f64["diffuseVariance"][..., 0] + f64["specularVariance"][..., 0], 0) / brightness
        normal = np.maximum(f64["normalVariance"][..., 0], 0)
        terms = [_window_sums(term / term.mean(), p) for term in (colour, normal) if term.mean() > 0]
    else:
        colour = np.log1p(np.maximum(_finite_float64(layers["default"]), 0))
        terms = [_spatial_variance(colour, p), _spatial_variance(_finite_float64(layers["normal"]), p)]
        terms = [term / term.mean() for term in terms if term.mean() > 0]
    scores = np.maximum(sum(terms, np.zeros(uniform.shape)), 0)
    if scores.sum() <= 0:
        return uniform
    return (1 - UNIFORM_SAMPLING_SHARE) * scores / scores.sum() + UNIFORM_SAMPLING_SHARE * uniform


def patch_count(height: int, width: int, patch_size: int, num_patch_samples: int) -> int:
    """Patches drawn from a frame: num_patch_samples, fewer where the frame cannot hold that many
    without each pixel being in more than MAX_PATCH_OVERLAP patches on average (format §6)."""
    if height < patch_size or width < patch_size:
        return 0
    positions = (height - patch_size + 1) * (width - patch_size + 1)
    return int(min(num_patch_samples, positions, max(1, MAX_PATCH_OVERLAP * height * width // patch_size ** 2)))


def sample_patches(data: dict[str, np.ndarray], noisy_layers: dict[str, np.ndarray], config,
                  rng: np.random.Generator) -> tuple[list[dict[str, np.ndarray]], dict[str, int]]:
    """Patches of one frame: patch_count positions drawn without replacement from patch_sampling_pdf
    (config.patchSampling).

    data: ConvertExrToTensor output with targets. Returns (patches, counts): each patch holds
    diffInput [P, P, 27], specOnly [P, P, 10], albedo [P, P, 3], diffGt/specGt/finalGt [c, c, 3]
    (c = config.cropSize, the region the network's output covers) and position (y, x);
    counts: drawn, black (dropped by discardBlackPatches), kept.
    """
    height, width = data["diffInput"].shape[:2]
    p, k = config.patchSize, config.reconPatchSize
    count = patch_count(height, width, p, config.numPatchSamples)
    if count == 0:
        return [], {"drawn": 0, "black": 0, "kept": 0}
    pdf = patch_sampling_pdf(noisy_layers, p, config.patchSampling)
    chosen = rng.choice(pdf.size, size=count, replace=False, p=pdf.ravel())
    margin = (k - 1) // 2
    patches, black = [], 0
    # In the generator's order, not raster order: neighbouring records are not neighbouring patches.
    for index in chosen:
        y, x = divmod(int(index), pdf.shape[1])
        window = (slice(y, y + p), slice(x, x + p))
        inner = (slice(y + margin, y + p - margin), slice(x + margin, x + p - margin))
        if config.discardBlackPatches and not np.any(data["finalInput"][window]):
            black += 1
            continue
        patches.append({
            "diffInput": data["diffInput"][window],
            "specOnly": _specular_only(data["specInput"][window]),
            "albedo": data["albedo"][window],
            "diffGt": data["diffGt"][inner], "specGt": data["specGt"][inner], "finalGt": data["finalGt"][inner],
            "position": np.array([y, x], np.int64),
        })
    return patches, {"drawn": count, "black": black, "kept": len(patches)}


# ================================================================================================
# TFRecords of patches: writer, feature description and parser side by side
# ================================================================================================

RECORDS_FORMAT = "kpcn-patches/1"
RECORDS_SUFFIX = ".tfrecord.gz"
# Config values a record file depends on: a reader or a resumed writer refuses other values.
RECORD_CONFIG_KEYS = ("patchSize", "reconPatchSize", "inputChannels", "outputChannels", "specularVarianceMode",
                      "decomposition")
WRITER_CONFIG_KEYS = RECORD_CONFIG_KEYS + ("numPatchSamples", "discardBlackPatches", "shuffleFiles", "seed",
                                           "patchSampling")
# What records made before a key existed were made with (the only behaviour there was then).
LEGACY_RECORD_CONFIG = {"decomposition": "diffuse-specular", "patchSampling": "sample-variance"}


class RecordsError(KpcnError, ValueError):
    """TFRecords that cannot be used (missing, corrupted, made with other settings); names the file."""


def _tf():
    import tensorflow as tf  # imported here so the renderer and EXR tools do not load TensorFlow
    return tf


def patch_shapes(config) -> dict[str, tuple[int, ...]]:
    """Shape of each float32 feature of a patch record."""
    p, c = config.patchSize, config.cropSize
    return {"diffInput": (p, p, config.inputChannels), "specOnly": (p, p, SPECULAR_ONLY_CHANNELS),
            "albedo": (p, p, config.outputChannels), "diffGt": (c, c, config.outputChannels),
            "specGt": (c, c, config.outputChannels), "finalGt": (c, c, config.outputChannels)}


def serialize_patch(patch: dict[str, np.ndarray], frame: int) -> bytes:
    """One tf.train.Example: each float32 array as raw bytes, plus the frame index and position."""
    tf = _tf()
    feature = {name: tf.train.Feature(bytes_list=tf.train.BytesList(value=[np.ascontiguousarray(
        value, dtype=np.float32).tobytes()])) for name, value in patch.items() if name != "position"}
    feature["frame"] = tf.train.Feature(int64_list=tf.train.Int64List(value=[frame]))
    feature["position"] = tf.train.Feature(int64_list=tf.train.Int64List(value=list(patch["position"])))
    return tf.train.Example(features=tf.train.Features(feature=feature)).SerializeToString()


def patch_feature_description(config) -> dict:
    tf = _tf()
    description = {name: tf.io.FixedLenFeature([], tf.string) for name in patch_shapes(config)}
    description["frame"] = tf.io.FixedLenFeature([], tf.int64)
    description["position"] = tf.io.FixedLenFeature([2], tf.int64)
    return description


def AddDataExr(serialized, config) -> dict:
    """Parse one record into the network's data dict (the release's AddDataExr):
    diffInput, specInput [P, P, 27], albedo [P, P, 3], diffGt, specGt, finalGt [c, c, 3]; frame, position."""
    tf = _tf()
    parsed = tf.io.parse_single_example(serialized, patch_feature_description(config))
    data = {name: tf.reshape(tf.io.decode_raw(parsed[name], tf.float32), shape)
            for name, shape in patch_shapes(config).items()}
    data["specInput"] = _specular_input(data["diffInput"], data.pop("specOnly"))
    data["frame"], data["position"] = parsed["frame"], parsed["position"]
    return data


def _write_records_atomic(path: str, records: list[bytes]) -> int:
    tf = _tf()
    with atomic_output(path) as tmp:
        with tf.io.TFRecordWriter(tmp, options=tf.io.TFRecordOptions(compression_type="GZIP")) as writer:
            for record in records:
                writer.write(record)
    return os.path.getsize(path)


def sidecar_path(records_dir: str, data_name: str) -> str:
    return os.path.join(records_dir, data_name + ".json")


def _record_config(config, keys) -> dict:
    return {k: getattr(config, k) for k in keys}


def load_sidecar(records_dir: str, data_name: str, config, keys=RECORD_CONFIG_KEYS) -> dict:
    """Read the JSON sidecar of a TFRecord set; refuses one made with other values of `keys`
    or another channel layout (RecordsError naming the file and the differences)."""
    path = sidecar_path(records_dir, data_name)
    try:
        with open(path) as f:
            sidecar = json.load(f)
    except FileNotFoundError as e:
        raise RecordsError(f"{path}: no TFRecord sidecar (make the records with --mode=data first)") from e
    except (OSError, json.JSONDecodeError) as e:
        raise RecordsError(f"{path}: unreadable TFRecord sidecar ({e})") from e
    if sidecar.get("format") != RECORDS_FORMAT:
        raise RecordsError(f"{path}: format {sidecar.get('format')!r}, expected {RECORDS_FORMAT!r}")
    made_with = LEGACY_RECORD_CONFIG | sidecar["config"]
    different = {k: (made_with.get(k), getattr(config, k)) for k in keys if made_with.get(k) != getattr(config, k)}
    layout = {k: list(v) for k, v in INPUT_CHANNEL_LAYOUT.items()}
    if sidecar.get("channelLayout") != layout:
        different["channelLayout"] = (sidecar.get("channelLayout"), layout)
    if different:
        raise RecordsError(f"{path}: the records were made with other settings (records, now): "
                           + ", ".join(f"{k}={a!r} vs {b!r}" for k, (a, b) in different.items()))
    return sidecar


@contextlib.contextmanager
def _sole_writer(records_dir: str, data_name: str, wait: bool):
    """Hold an exclusive lock on a record folder while writing it: two writers would each resume
    from the same sidecar and write the same shard names. wait=False refuses at once."""
    import fcntl

    path = os.path.join(records_dir, f".{data_name}.lock")
    with open(path, "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError as e:
            raise RecordsError(f"{records_dir}: another process is writing these records; "
                               "run again when it has finished (it resumes where that one stopped)") from e
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def GenerateTrainingData(config, framesPerShard: int = 8, progress: bool = True, wait: bool = False) -> dict:
    """Patches of every frame in config.inputDir / config.gtDir as sharded GZIP TFRecords.

    Writes config.outputDir/<dataName>_<shard>.tfrecord.gz and the sidecar <dataName>.json (the
    config, channel layout, feature shapes, per shard its frames and counts). Each shard and the
    sidecar appear atomically under their final names; the sidecar is rewritten after every shard,
    so a killed run resumes with the frames not yet in a shard (same config required). Frames are
    shuffled with config.seed when config.shuffleFiles; each frame's patches are drawn with its
    own generator, so resuming gives the records an uninterrupted run would have written.
    One writer per folder at a time: another one is refused, or with wait=True waited for.
    Returns the sidecar.
    """
    make_folder(config.outputDir)
    with _sole_writer(config.outputDir, config.dataName, wait):
        return _generate_training_data(config, framesPerShard, progress)


def _generate_training_data(config, framesPerShard: int, progress: bool) -> dict:
    from tqdm import tqdm

    frames = list_frames(config.inputDir, config.gtDir)
    if config.shuffleFiles:
        order = np.random.default_rng(config.seed).permutation(len(frames))
        frames = [frames[i] for i in order]
    make_folder(config.outputDir)
    sidecar_file = sidecar_path(config.outputDir, config.dataName)
    if os.path.exists(sidecar_file):
        sidecar = load_sidecar(config.outputDir, config.dataName, config, WRITER_CONFIG_KEYS)
    else:
        sidecar = {"format": RECORDS_FORMAT, "config": _record_config(config, WRITER_CONFIG_KEYS),
                   "cropSize": config.cropSize,
                   "channelLayout": {k: list(v) for k, v in INPUT_CHANNEL_LAYOUT.items()},
                   "features": {k: list(v) for k, v in patch_shapes(config).items()},
                   "inputDir": os.path.abspath(config.inputDir), "gtDir": os.path.abspath(config.gtDir),
                   "shards": [], "skippedFrames": []}
    done = {f["noisy"] for shard in sidecar["shards"] for f in shard["frames"]}
    done |= {f["noisy"] for f in sidecar["skippedFrames"]}

    def save():
        shards = sidecar["shards"]
        sidecar["counts"] = {"frames": sum(len(s["frames"]) for s in shards),
                             "patches": sum(s["patches"] for s in shards),
                             "blackPatchesDropped": sum(f["black"] for s in shards for f in s["frames"]),
                             "skippedFrames": len(sidecar["skippedFrames"])}
        write_text_atomic(sidecar_file, json.dumps(sidecar, indent=1, sort_keys=True) + "\n")

    pending = [(i, noisy, ref) for i, (noisy, ref) in enumerate(frames) if os.path.basename(noisy) not in done]
    records, shard_frames = [], []

    def flush():
        index = len(sidecar["shards"])
        name = f"{config.dataName}_{index:05d}{RECORDS_SUFFIX}"
        size = _write_records_atomic(os.path.join(config.outputDir, name), records)
        sidecar["shards"].append({"file": name, "bytes": size, "patches": len(records), "frames": list(shard_frames)})
        save()
        records.clear()
        shard_frames.clear()

    for i, noisy, reference in tqdm(pending, desc="patches", unit="frame", disable=not progress):
        data, noisy_layers = _read_frame(noisy, reference, config.specularVarianceMode, config.decomposition)
        height, width = data["diffInput"].shape[:2]
        if patch_count(height, width, config.patchSize, config.numPatchSamples) == 0:
            sidecar["skippedFrames"].append({"noisy": os.path.basename(noisy),
                                             "reason": f"{width}x{height} is smaller than a patch"})
            continue
        rng = np.random.default_rng([config.seed, i])
        patches, counts = sample_patches(data, noisy_layers, config, rng)
        records += [serialize_patch(patch, i) for patch in patches]
        shard_frames.append({"noisy": os.path.basename(noisy), "reference": os.path.basename(reference),
                             "size": [width, height], "id": i, **counts})
        if len(shard_frames) >= framesPerShard:
            flush()
    if shard_frames:
        flush()
    save()
    return sidecar


def record_files(records_dir: str, data_name: str, config) -> tuple[list[str], dict]:
    """The shard files of a record set, checked against the sidecar (config, existence, size)."""
    sidecar = load_sidecar(records_dir, data_name, config)
    files = []
    for shard in sidecar["shards"]:
        path = os.path.join(records_dir, shard["file"])
        if not os.path.exists(path):
            raise RecordsError(f"{path}: listed in {sidecar_path(records_dir, data_name)} but missing")
        if os.path.getsize(path) != shard["bytes"]:
            raise RecordsError(f"{path}: {os.path.getsize(path)} bytes, the sidecar says {shard['bytes']} "
                               "(truncated or rewritten)")
        files.append(path)
    if not files:
        raise RecordsError(f"{sidecar_path(records_dir, data_name)}: the record set has no patches")
    return files, sidecar


def check_record_files(files: list[str]) -> None:
    """Read every record of every file; raises RecordsError naming the first corrupted file.

    tf.data reports a corrupted record without the file's name; the training loop calls this
    when that happens, to say which file it is."""
    tf = _tf()
    for path in files:
        try:
            for _ in tf.data.TFRecordDataset(path, compression_type="GZIP"):
                pass
        except (tf.errors.DataLossError, tf.errors.InvalidArgumentError, tf.errors.OutOfRangeError) as e:
            raise RecordsError(f"{path}: corrupted TFRecord file ({e.message.splitlines()[0]})") from e


def InputExr(recordsDir: str, config, dataName: str | None = None, training: bool = True,
             batchSize: int | None = None, shuffleBuffer: int = 1000, interleaveShards: int | None = None):
    """tf.data pipeline of patch batches (the release's InputExr).

    Training: shard files in a new random order every epoch -> interleaved record by record over
    `interleaveShards` shards at a time (0: all; default config.interleaveShards) -> parse
    (AddDataExr) -> shuffle buffer -> batch -> prefetch, repeating forever. Shards hold whole
    frames (framesPerShard), so reading them one after another gave batches from a handful of
    frames that drifted through the data set once per epoch; interleaving all of them makes the
    shuffle buffer hold patches of as many frames as there are shards. Every random choice is
    seeded from config.seed, so the sequence of batches is a function of the seed alone (a
    resumed run skips the batches it has seen). Validation: the shards in order, once.
    Returns (dataset, sidecar).
    """
    tf = _tf()
    files, sidecar = record_files(recordsDir, dataName or config.dataName, config)
    if training:
        cycle = interleaveShards if interleaveShards is not None else config.interleaveShards
        cycle = min(cycle or len(files), len(files))
        order = tf.data.Dataset.from_tensor_slices(files)
        order = order.shuffle(len(files), seed=config.seed, reshuffle_each_iteration=True).repeat()
        dataset = order.interleave(lambda f: tf.data.TFRecordDataset(f, compression_type="GZIP"),
                                   cycle_length=cycle, block_length=1, num_parallel_calls=tf.data.AUTOTUNE,
                                   deterministic=True)
    else:
        dataset = tf.data.TFRecordDataset(files, compression_type="GZIP", num_parallel_reads=1)
    dataset = dataset.map(lambda r: AddDataExr(r, config), num_parallel_calls=tf.data.AUTOTUNE,
                          deterministic=True)
    if training:
        dataset = dataset.shuffle(shuffleBuffer, seed=config.seed + 1)
    dataset = dataset.batch(batchSize or config.trainBatchSize, drop_remainder=training)
    return dataset.prefetch(tf.data.AUTOTUNE), sidecar
