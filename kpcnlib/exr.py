"""Buffer files (format §1): one multichannel OpenEXR per render, read, checked and written whole.

`read_buffers` reads every layer of a file at once; `kpcnlib.bands` reads the same layers a band
of scanlines at a time. Arrays are H x W x C float32: colour layers 3 channels, `depth` and every
`<layer>Variance` one.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import warnings
import zlib

import numpy as np
import OpenEXR

from kpcnlib.errors import BufferFileError, NonFiniteInputWarning
from kpcnlib.files import atomic_output

__all__ = ["COLOUR_LAYERS", "FEATURE_LAYERS", "ALL_LAYERS", "REQUIRED_NOISY_LAYERS", "REQUIRED_REFERENCE_LAYERS",
           "HALF_BUFFER_BASES", "HALF_BUFFER_LAYERS",
           "BufferFile", "check_is_openexr", "read_exr_channels", "layer_channels", "assemble_layer", "warn_nonfinite", "read_buffers", "kpcn_attributes",
           "check_same_size", "check_scanline_chunks", "write_buffers"]

COLOUR_LAYERS = ("default", "diffuse", "specular", "albedo", "normal")
FEATURE_LAYERS = COLOUR_LAYERS + ("depth",)
ALL_LAYERS = FEATURE_LAYERS + tuple(name + "Variance" for name in FEATURE_LAYERS)
# What the network input and the targets need; `defaultVariance` is optional (read by the converged
# test, by --decomposition=none and by NFOR, format §1; the sum of the split's variances otherwise).
REQUIRED_NOISY_LAYERS = tuple(name for name in ALL_LAYERS if name != "defaultVariance")
REQUIRED_REFERENCE_LAYERS = ("default", "diffuse", "specular", "albedo")
# Optional (format §1): the two half buffers, each the mean of half of the passes, with their
# variances, which baselines.nfor filters against each other; read only when asked for.
HALF_BUFFER_BASES = ("default", "defaultVariance", "albedo", "albedoVariance", "normal", "normalVariance",
                     "depth", "depthVariance")
HALF_BUFFER_LAYERS = tuple(f"{name}{half}" for half in "AB" for name in HALF_BUFFER_BASES)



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
    """Full channel names that may hold `layer`, most preferred first (a half buffer's as its base's)."""
    kind = layer[:-1] if layer in HALF_BUFFER_LAYERS else layer
    if kind.endswith("Variance"):
        groups = _VARIANCE_CHANNELS
    elif kind == "depth":
        groups = _DEPTH_CHANNELS
    elif kind == "normal":
        groups = _NORMAL_CHANNELS
    else:
        groups = _COLOUR_CHANNELS
    # Complete triples first: an X/Y/Z variance also contains a `.Y` that must not be read alone.
    groups = sorted(groups, key=len, reverse=True)
    candidates = [tuple(f"{layer}.{c}" for c in group) for group in groups]
    if layer == "default":
        candidates.append(("R", "G", "B"))  # plain RGB when there is no `default` layer
    return candidates


OPENEXR_MAGIC = b"\x76\x2f\x31\x01"
# The first bytes of image files that are not OpenEXR, to say what a misnamed file is.
OTHER_FORMATS = ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"II*\x00", "a TIFF image"),
                 (b"MM\x00*", "a TIFF image"), (b"#?RADIANCE", "a Radiance HDR image"), (b"#?RGBE", "a Radiance HDR image"),
                 (b"BM", "a BMP image"), (b"GIF8", "a GIF image"), (b"PF\n", "a PFM image"), (b"Pf\n", "a PFM image"))


def check_is_openexr(path: str) -> None:
    """BufferFileError naming the file when it does not start as an OpenEXR file does, saying what
    it is when it starts as another image format does (a PNG renamed .exr is not a damaged EXR)."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as e:   # no permission, a folder, a device error
        raise BufferFileError(f"{path}: cannot be read ({e.strerror or e})") from e
    if head[:4] == OPENEXR_MAGIC:
        return
    kind = next((name for magic, name in OTHER_FORMATS if head.startswith(magic)), None)
    raise BufferFileError(f"{path}: not an OpenEXR file" + (f" ({kind})" if kind else
                                                            " (it does not start with OpenEXR's magic number)"))


def read_exr_channels(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, {full channel name: H x W array}) of an OpenEXR file, every part of a multi-part
    file included (their channels by their full names). Raises BufferFileError naming the file
    when it is missing or unreadable, or when channels differ in size (subsampled)."""
    if not os.path.isfile(path):   # before OpenEXR, which also prints its own message for it
        raise BufferFileError(f"{path}: no such file")
    check_is_openexr(path)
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


def layer_channels(path: str, available, required: tuple[str, ...],
                   extra: tuple[str, ...] = ()) -> dict[str, tuple[str, ...]]:
    """layer -> the channel names that hold it (format §1 candidates), for every layer present of
    ALL_LAYERS and `extra`; BufferFileError naming the file and the layer when a required one is
    missing."""
    found = {}
    for layer in ALL_LAYERS + tuple(extra):
        names = next((c for c in _channel_candidates(layer) if all(n in available for n in c)), None)
        if names is None:
            if layer in required:
                # a render rather than a buffer file (no split, no variances): say how to convert it
                render = layer in ("diffuse", "specular") and not any(
                    n.startswith(("diffuse.", "specular.")) for n in available)
                hint = ("; a render, not a buffer file? convert it: python -m converters.convert --beauty=FILE "
                        "--albedo=A.exr --normal=N.exr --output=OUT.exr (one render; README 'Denoise your own "
                        "render')") if render else ""
                raise BufferFileError(f"{path}: missing layer '{layer}' (looked for channels "
                                      f"{' or '.join('/'.join(c) for c in _channel_candidates(layer))}){hint}")
            continue
        found[layer] = names
    return found


def assemble_layer(layer: str, planes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One layer from its channel planes: H x W x C float32 (a 3-channel variance averaged to one),
    non-finite values set to 0; returns (array, mask of the values that were not finite)."""
    array = np.stack([np.asarray(plane, dtype=np.float32) for plane in planes], axis=-1)
    if layer.endswith("Variance") and array.shape[-1] == 3:
        array = array.mean(axis=-1, keepdims=True)
    bad = ~np.isfinite(array)
    return (np.where(bad, np.float32(0), array) if bad.any() else array), bad


def warn_nonfinite(path: str, layer: str, bad: np.ndarray, row_offset: int = 0, more: str = "") -> None:
    y, x = np.argwhere(bad)[0][:2]
    warnings.warn(f"{path}: layer '{layer}' has {int(bad.sum())} non-finite values (first at "
                  f"y={y + row_offset}, x={x}){more}; they were set to 0", NonFiniteInputWarning, stacklevel=3)


def read_buffers(path: str, required: tuple[str, ...] = REQUIRED_NOISY_LAYERS,
                 extra: tuple[str, ...] = ()) -> BufferFile:
    """Read a buffer file; every layer in `required` must be there, others are read when present
    (and the optional layers `extra`, e.g. HALF_BUFFER_LAYERS, when present).

    Half-float channels are converted to float32, 3-channel variances are averaged to one channel,
    and non-finite values become 0 (counted in `nonfinite`, with a NonFiniteInputWarning).
    Raises BufferFileError naming the file for an unreadable file, a missing layer or channels of
    different sizes. BufferBands reads the same layers a band of scanlines at a time.
    """
    header, channels = read_exr_channels(path)
    layers: dict[str, np.ndarray] = {}
    nonfinite: dict[str, int] = {}
    for layer, names in layer_channels(path, channels, required, extra).items():
        layers[layer], bad = assemble_layer(layer, [channels[n] for n in names])
        if bad.any():
            warn_nonfinite(path, layer, bad)
            nonfinite[layer] = int(bad.sum())
    return BufferFile(path=path, layers=layers, attributes=kpcn_attributes(path, header), nonfinite=nonfinite)


def kpcn_attributes(path: str, header: dict) -> dict[str, object]:
    """The header's kpcn.* attributes (format §1), strings decoded; BufferFileError naming the file
    when one that is read has another type: kpcn.spp a whole number from 1, kpcn.exposure a
    positive number (a "16" written as a string would otherwise fail deep in evaluation)."""
    attributes = {k: v.decode() if isinstance(v, bytes) else v for k, v in header.items() if k.startswith("kpcn.")}
    spp = attributes.get("kpcn.spp")
    if spp is not None and (isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1):
        raise BufferFileError(f"{path}: header attribute kpcn.spp must be a whole number from 1 (got {spp!r})")
    exposure = attributes.get("kpcn.exposure")
    if exposure is not None and (isinstance(exposure, bool) or not isinstance(exposure, (int, float, np.number))
                                 or not np.isfinite(exposure) or exposure <= 0):
        raise BufferFileError(f"{path}: header attribute kpcn.exposure must be a positive number (got {exposure!r})")
    return attributes


# Lines per chunk of a scanline file, by OpenEXR compression id (NO, RLE, ZIPS, ZIP, PIZ, PXR24,
# B44, B44A, DWAA, DWAB), and the ids whose data check_scanline_chunks can decompress (zlib).


def check_same_size(path: str, shape: tuple[int, int], other_path: str, other_shape: tuple[int, int]) -> None:
    """BufferFileError naming `path` when its (H, W) differs from `other_path`'s (a reference and
    its noisy file, or two renders of one frame)."""
    if tuple(shape) != tuple(other_shape):
        raise BufferFileError(f"{path}: {shape[1]}x{shape[0]}, but {other_path} is {other_shape[1]}x{other_shape[0]}")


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
    def fail(reason):
        raise BufferFileError(f"{path}: damaged OpenEXR file ({reason})")

    check_is_openexr(path)
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(min(size, 1 << 20))
        if len(head) < 8:
            fail("shorter than an OpenEXR header")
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
        try:   # a damaged attribute value (its bytes are read as the format says they are)
            for required in ("channels", "compression", "dataWindow"):
                if required not in attributes:
                    fail(f"no '{required}' in the header")
            compression = attributes["compression"][1][0] if attributes["compression"][1] else -1
            if compression not in _LINES_PER_CHUNK:
                fail(f"unknown compression {compression}")
            if len(attributes["dataWindow"][1]) != 16:
                fail("a data window that is not 4 integers")
            x0, y0, x1, y1 = struct.unpack("<iiii", attributes["dataWindow"][1])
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
        except BufferFileError:
            raise
        except (ValueError, struct.error, IndexError):
            fail("damaged header attributes")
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


def write_buffers(path: str, layers: dict[str, np.ndarray], attributes: dict[str, object] | None = None,
                 half: bool = False) -> None:
    """Write a buffer file atomically (a temporary file in the same folder, then a rename).

    layers: name -> H x W x 3 (colour layers) or H x W x 1 / H x W (depth, variances).
    attributes: header attributes (int, float or str), e.g. {"kpcn.spp": 16}.
    half: store half floats instead of float32 (for tests of the reader; the project writes float32).
    """
    unknown = set(layers) - set(ALL_LAYERS) - set(HALF_BUFFER_LAYERS)
    if unknown:
        raise ValueError(f"{path}: unknown layers {sorted(unknown)}")
    dtype = np.float16 if half else np.float32
    channels = {}
    shape = None
    for layer, array in layers.items():
        array = np.asarray(array)
        if array.ndim == 2:
            array = array[..., None]
        expected = 3 if (layer[:-1] if layer in HALF_BUFFER_LAYERS else layer) in COLOUR_LAYERS else 1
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

