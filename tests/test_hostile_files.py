"""Hostile input: buffer files and records damaged in many ways end in one line naming the file, or
in a finite result; never a traceback, a signal or a hang."""

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import OpenEXR
import pytest

import utilities as U
from conftest import ROOT
from helpers import random_layers
from test_denoiser import records, tiny_model  # noqa: F401  (fixtures)
from kpcnlib import bands, exr, tiling
from kpcnlib.errors import BufferFileError, RecordsError

RNG_SEED = 20261213


def hostile_buffer_files(folder) -> dict[str, str]:
    """name -> path of damaged variants of one valid buffer file (and the valid one)."""
    rng = np.random.default_rng(RNG_SEED)
    valid = os.path.join(folder, "valid.exr")
    exr.write_buffers(valid, random_layers(24, 20, seed=1))
    data = open(valid, "rb").read()
    files = {"valid": valid}

    def put(name, content):
        path = os.path.join(folder, f"{name}.exr")
        with open(path, "wb") as f:
            f.write(content)
        files[name] = path

    put("empty", b"")
    put("png", b"\x89PNG\r\n\x1a\n" + bytes(200))
    put("text", b"not an image at all\n" * 20)
    for i, offset in enumerate(sorted(rng.integers(1, len(data), 6))):
        put(f"truncated_{offset}", data[:offset])
    header_end = data.index(b"\x00\x00", 300) if len(data) > 400 else 300
    for region, (low, high) in (("header", (8, min(header_end, 600))), ("pixels", (header_end, len(data)))):
        for i in range(5):
            damaged = bytearray(data)
            for at in rng.integers(low, high, 8 if region == "header" else 32):
                damaged[at] ^= int(rng.integers(1, 256))
            put(f"flipped_{region}_{i}", bytes(damaged))
    layers = random_layers(24, 20, seed=2)
    channels = {f"{layer}.{c}": np.ascontiguousarray(v[..., i]) for layer, v in layers.items()
                for i, c in enumerate("RGB" if v.shape[-1] == 3 else "Y")}
    del channels["albedo.B"]   # a layer with two channels
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(
        os.path.join(folder, "two_channels.exr"))
    files["two_channels"] = os.path.join(folder, "two_channels.exr")
    huge = random_layers(24, 20, seed=3)
    for name in ("default", "diffuse", "specular"):
        huge[name][:] = 3.4e38
    exr.write_buffers(os.path.join(folder, "float32_max.exr"), huge)
    files["float32_max"] = os.path.join(folder, "float32_max.exr")
    return files


def test_every_damaged_buffer_file_is_one_error_or_a_finite_result(tiny_model, tmp_path):
    model, config, _ = tiny_model
    files = hostile_buffer_files(str(tmp_path))
    outcomes = {}
    for name, path in files.items():
        for reader in (exr.read_buffers, lambda p: bands.BufferBands(p).rows(0, 24)):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")   # NonFiniteInputWarning for damaged pixel data
                    result = reader(path)
            except BufferFileError as e:
                message = str(e)
                assert message.startswith(path) and "\n" not in message, message
                outcomes[name] = "error"
                continue
            layers = result.layers if hasattr(result, "layers") else result
            assert all(np.isfinite(v).all() for v in layers.values()), name
            out = tiling.denoise_image(model, config, layers, tile_size=16)["default"]
            assert np.isfinite(out).all(), name
            outcomes.setdefault(name, "finite")
    assert outcomes["valid"] == outcomes["float32_max"] == "finite"
    for name in ("empty", "png", "text", "two_channels"):
        assert outcomes[name] == "error", name
    assert sum(o == "error" for o in outcomes.values()) >= 12   # most damage is detected


@pytest.mark.slow
def test_the_evaluate_command_survives_a_folder_of_damaged_files(tiny_model, tmp_path):
    # ~20 s: one process over every damaged file (a batch goes on after a bad frame)
    _, _, weights = tiny_model
    os.makedirs(tmp_path / "in")
    files = hostile_buffer_files(str(tmp_path / "in"))
    result = subprocess.run([sys.executable, "denoiser.py", f"--input={tmp_path}/in", f"--output={tmp_path}/out",
                             f"--weights={weights}", "--precision=float32"], cwd=ROOT, capture_output=True, text=True,
                            timeout=600, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    summary = json.load(open(tmp_path / "out" / "summary.json"))
    assert len(summary["frames"]) == len(files)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    for frame in summary["frames"]:
        if frame["status"] == "failed":
            assert frame["error"].startswith(frame["input"]) and any(frame["input"] in e for e in errors)
        else:
            out = exr.read_buffers(frame["output"], ("default",)).layers["default"]
            assert np.isfinite(out).all(), frame
    statuses = {os.path.basename(f["input"]): f["status"] for f in summary["frames"]}
    assert statuses["valid.exr"] == statuses["float32_max.exr"] == "denoised"
    assert statuses["empty.exr"] == statuses["png.exr"] == statuses["two_channels.exr"] == "failed"


def test_damaged_records_and_sidecars_name_the_file(records, tmp_path):  # noqa: F811
    config = records
    files, sidecar = U.record_files(config.outputDir, config.dataName, config)
    rng = np.random.default_rng(RNG_SEED)
    original = open(files[0], "rb").read()
    for i in range(4):
        damaged = bytearray(original)
        for at in rng.integers(20, len(original), 16):
            damaged[at] ^= 0xFF
        open(files[0], "wb").write(bytes(damaged))   # same size: the sidecar's byte count still holds
        with pytest.raises(RecordsError, match=os.path.basename(files[0])):
            U.check_record_files(files)
    open(files[0], "wb").write(original)
    sidecar_file = U.sidecar_path(config.outputDir, config.dataName)
    text = open(sidecar_file).read()
    open(sidecar_file, "w").write(text[: len(text) // 2])   # a truncated sidecar
    with pytest.raises(RecordsError, match="TrainData.json"):
        U.InputExr(config.outputDir, config)
    open(sidecar_file, "w").write(text.replace('"patchSize": 13', '"patchSize": 15'))   # other settings
    with pytest.raises(RecordsError, match="other settings"):
        U.InputExr(config.outputDir, config)
    sidecar = json.loads(text)
    for damaged, what in (([sidecar], "not a JSON object"), (sidecar | {"config": None}, r"config not as written"),
                          (sidecar | {"shards": [{"file": 3}]}, r"shards not as written"),
                          (sidecar | {"shards": "x"}, r"shards not as written"),
                          (sidecar | {"shards": [sidecar["shards"][0] | {"frames": [{"noisy": 1}]}]}, "shards not as written"),
                          (sidecar | {"skippedFrames": {}}, "skippedFrames not as written"),
                          (sidecar | {"skippedFrames": [3]}, "skippedFrames not as written")):
        open(sidecar_file, "w").write(json.dumps(damaged))
        with pytest.raises(RecordsError, match=f"TrainData.json: .*{what}"):
            U.InputExr(config.outputDir, config)
    open(sidecar_file, "wb").write(b"\xff\xfe{")   # bytes that are not text
    with pytest.raises(RecordsError, match=r"TrainData.json: not JSON .*\(an unreadable TFRecord sidecar"):
        U.InputExr(config.outputDir, config)


FUZZ_SCRIPT = r"""
import sys, warnings
import numpy as np
sys.path.insert(0, sys.argv[1])
from kpcnlib import bands, exr
from kpcnlib.errors import BufferFileError
warnings.simplefilter("ignore")
data = open(sys.argv[2], "rb").read()
rng = np.random.default_rng(int(sys.argv[3]))
for i in range(int(sys.argv[4])):
    damaged = bytearray(data)
    kind = i % 3
    if kind == 0:      # a few bytes of the header and offset table
        for at in rng.integers(8, 950, int(rng.integers(1, 6))):
            damaged[at] ^= int(rng.integers(1, 256))
    elif kind == 1:    # pixel data and chunk headers
        for at in rng.integers(900, len(damaged), 16):
            damaged[at] ^= int(rng.integers(1, 256))
    else:              # cut short
        damaged = damaged[:int(rng.integers(1, len(damaged)))]
    path = sys.argv[5]
    open(path, "wb").write(bytes(damaged))
    print(i, kind, flush=True)   # the last line printed names the case that crashed, if one does
    for read in (lambda: exr.read_buffers(path), lambda: bands.BufferBands(path).rows(0, 24)):
        try:
            layers = read()
        except BufferFileError:
            continue
        layers = getattr(layers, "layers", layers)
        assert all(np.isfinite(v).all() for v in layers.values()), i
print("done")
"""


def test_random_damage_never_crashes_the_readers(tmp_path):
    # 150 seeded variants in one process (OpenEXR's scanline reader segfaulted on some of them
    # before kpcnlib.exr.check_scanline_chunks); ~5 s
    exr.write_buffers(str(tmp_path / "valid.exr"), random_layers(24, 20, seed=1))
    script = tmp_path / "fuzz.py"
    script.write_text(FUZZ_SCRIPT)
    result = subprocess.run([sys.executable, str(script), ROOT, str(tmp_path / "valid.exr"), str(RNG_SEED), "150",
                             str(tmp_path / "damaged.exr")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip().endswith("done"), (
        f"crashed (status {result.returncode}) on case {result.stdout.strip().splitlines()[-1:]}: {result.stderr[-2000:]}")


def test_the_chunk_check_finds_what_crashed_the_scanline_reader(tmp_path):
    path = str(tmp_path / "a.exr")
    exr.write_buffers(path, random_layers(24, 20, seed=1))
    data = open(path, "rb").read()
    for old, new, reason in ((b"diffuse.R", b"diffus\x94.R", "channel name that is not text"),
                             (b"pixelAspectRatio", b"pixe\x91AspectRatio", "not UTF-8"),
                             (b"albedo.R", b"albedo.0", "not sorted")):
        open(path, "wb").write(data.replace(old, new, 1))
        with pytest.raises(BufferFileError, match=reason):
            exr.check_scanline_chunks(path)
    open(path, "wb").write(data)
    exr.check_scanline_chunks(path)   # the intact file passes


def test_an_image_of_another_format_named_exr_is_called_what_it_is(tmp_path):
    from PIL import Image

    png = tmp_path / "photo.exr"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(png, format="PNG")   # a PNG renamed .exr
    for read in (exr.read_buffers, bands.BufferBands):
        with pytest.raises(BufferFileError, match=r"photo.exr: not an OpenEXR file \(a PNG image\)$"):
            read(str(png))
    other = tmp_path / "text.exr"
    other.write_bytes(b"hello, this is not an image")
    with pytest.raises(BufferFileError, match="text.exr: not an OpenEXR file .it does not start with OpenEXR"):
        exr.read_buffers(str(other))


def test_one_frame_into_an_existing_folder_named_like_a_file(tiny_model, tmp_path):
    _, _, weights = tiny_model
    exr.write_buffers(str(tmp_path / "noisy.exr"), random_layers(12, 14, seed=8))
    os.makedirs(tmp_path / "results.exr")   # a folder, whatever its name
    result = subprocess.run([sys.executable, "denoiser.py", f"--input={tmp_path}/noisy.exr",
                             f"--output={tmp_path}/results.exr", f"--weights={weights}"], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert os.path.exists(tmp_path / "results.exr" / "noisy.exr") and "--input" not in result.stderr


@pytest.mark.parametrize("attributes, message", [
    ({"kpcn.spp": "16"}, r"kpcn.spp must be a whole number from 1 \(got '16'\)"),
    ({"kpcn.spp": 0}, r"kpcn.spp must be a whole number from 1 \(got 0\)"),
    ({"kpcn.spp": 2.5}, r"kpcn.spp must be a whole number from 1 \(got 2.5\)"),
    ({"kpcn.exposure": -1.0}, r"kpcn.exposure must be a positive number \(got -1.0\)"),
    ({"kpcn.exposure": "2"}, r"kpcn.exposure must be a positive number \(got '2'\)")])
def test_a_header_attribute_of_another_type_is_one_error_naming_the_file(tmp_path, attributes, message):
    path = str(tmp_path / "frame.exr")
    exr.write_buffers(path, random_layers(6, 5), attributes)
    with pytest.raises(BufferFileError, match=f"frame.exr: header attribute {message}$"):
        exr.read_buffers(path)
    with pytest.raises(BufferFileError, match=f"frame.exr: header attribute {message}$"):
        bands.BufferBands(path)
    exr.write_buffers(path, random_layers(6, 5), {"kpcn.spp": 16, "kpcn.exposure": 0.5, "kpcn.scene": "cornell"})
    assert exr.read_buffers(path).attributes == bands.BufferBands(path).attributes == {
        "kpcn.spp": 16, "kpcn.exposure": 0.5, "kpcn.scene": "cornell"}


def test_a_damaged_header_value_is_one_error_naming_the_file(tmp_path):
    path = str(tmp_path / "frame.exr")
    exr.write_buffers(path, random_layers(6, 5))
    data = bytearray(open(path, "rb").read())
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0")
    data[at:at + 4] = (0).to_bytes(4, "little")   # its size 0: the header then ends at its value's zero bytes
    open(path, "wb").write(bytes(data))
    with pytest.raises(BufferFileError, match=r"frame.exr: damaged OpenEXR file \(a data window that is not 4 integers\)$"):
        exr.check_scanline_chunks(path)
    with pytest.raises(BufferFileError, match="frame.exr: "):
        bands.BufferBands(path)
