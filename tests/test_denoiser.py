"""Patches and TFRecords, training (schedule, resume, distribution), whole-image evaluation."""

import glob
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tensorflow as tf

import denoiser
import initialize
import metrics
import model as kpcn
import utilities as U
from conftest import ROOT
from helpers import random_layers
from initialize import Config
from kpcnlib import bands, errors
from kpcnlib.export import export_saved_model
from kpcnlib.exposure import EXPOSURE_LIMIT, RADIANCE_LAYERS, expose, exposure_for, exposure_of
from kpcnlib.exr import REQUIRED_REFERENCE_LAYERS, read_buffers, write_buffers
from kpcnlib.frames import is_batch, resolve_inputs
from kpcnlib import tiling
from kpcnlib.tiling import TILE_FUNCTIONS, EvaluationOptions, converged_pixels, denoise_image, reflect_index
from kpcnlib.validation import reduce_patch_errors, validate

TINY = dict(reconPatchSize=5, numLayers=3, numKernels=8, kernelSize=3, patchSize=13, precision="float32",
            numPatchSamples=6, trainBatchSize=2, shuffleBuffer=16, summaryEvery=2, checkpointEvery=3,
            validationEvery=4, learningRate=1e-3, fineTuneLearningRate=1e-4)


FLOAT32 = EvaluationOptions(precision="float32")
FLOAT32_16 = EvaluationOptions(tile_size=16, precision="float32")


def write_frames(folder, count=3, size=(30, 26), seed=0):
    """`count` noisy/reference pairs of random layers (the reference a smoother version)."""
    for i in range(count):
        noisy = random_layers(*size, seed=seed + i)
        reference = {k: v * 0.5 + 0.25 * v.mean() for k, v in noisy.items()}
        reference["default"] = reference["diffuse"] + reference["specular"]
        write_buffers(f"{folder}/input/frame{i}_4spp.exr", noisy)
        write_buffers(f"{folder}/gt/frame{i}.exr", reference)


def tiny_config(tmp_path, **overrides):
    values = dict(TINY, inputDir=f"{tmp_path}/input", gtDir=f"{tmp_path}/gt", outputDir=f"{tmp_path}/records",
                  checkpointDir=f"{tmp_path}/run", numIterations=6, fineTuneIterations=3)
    values.update(overrides)
    return Config.defaults(**values)


@pytest.fixture
def records(tmp_path):
    write_frames(tmp_path)
    config = tiny_config(tmp_path)
    U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    return config


# --- patches -----------------------------------------------------------------------------------

def test_patch_pdf_favours_noisy_regions_and_sums_to_one():
    layers = random_layers(40, 40, seed=3)
    for name in ("diffuseVariance", "specularVariance", "normalVariance"):
        layers[name][:] = 1e-4
        layers[name][:20, :20] = 1.0          # the top-left quadrant is hard
    pdf = U.patch_sampling_pdf(layers, 9)
    assert pdf.shape == (32, 32) and pdf.sum() == pytest.approx(1.0)
    assert pdf[:8, :8].mean() > 10 * pdf[-8:, -8:].mean()
    assert pdf.min() >= U.UNIFORM_SAMPLING_SHARE / pdf.size * 0.999   # easy regions stay possible


def test_patch_count_caps_overlap_and_skips_small_frames():
    assert U.patch_count(720, 1280, 65, 400) == 400
    assert U.patch_count(256, 256, 65, 400) == 4 * 256 * 256 // 65 ** 2
    assert U.patch_count(64, 300, 65, 400) == 0
    assert U.patch_count(65, 65, 65, 400) == 1


def test_patches_are_distinct_slices_of_the_frame_features(tmp_path):
    write_frames(tmp_path, count=1, size=(40, 36))
    config = tiny_config(tmp_path, numPatchSamples=20)
    data = U.ConvertExrToTensor(f"{tmp_path}/input/frame0_4spp.exr", f"{tmp_path}/gt/frame0.exr")
    layers = read_buffers(f"{tmp_path}/input/frame0_4spp.exr").layers
    patches, counts = U.sample_patches(data, layers, config, np.random.default_rng(0))
    assert counts == {"drawn": 20, "black": 0, "kept": 20}
    positions = {tuple(p["position"]) for p in patches}
    assert len(positions) == 20
    p, m = config.patchSize, config.reconPatchSize // 2
    for patch in patches[:5]:
        y, x = patch["position"]
        np.testing.assert_array_equal(patch["diffInput"], data["diffInput"][y:y + p, x:x + p])
        # the linear specular with the row above and the column to the left (repeated at the border)
        rows, cols = np.maximum(np.arange(y - 1, y + p), 0), np.maximum(np.arange(x - 1, x + p), 0)
        np.testing.assert_array_equal(patch["specular"], data["specular"][np.ix_(rows, cols)])
        np.testing.assert_array_equal(patch["specularVariance"], data["specularVariance"][y:y + p, x:x + p])
        np.testing.assert_array_equal(patch["finalGt"], data["finalGt"][y + m:y + p - m, x + m:x + p - m])
        np.testing.assert_array_equal(patch["specGtLinear"], data["specGtLinear"][y + m:y + p - m, x + m:x + p - m])


def test_a_patch_is_drawn_where_the_sampling_pdf_puts_its_mass(tmp_path, monkeypatch):
    """The draw's flat index maps to the pdf's (row, column): a one-hot pdf on a non-square frame
    gives exactly that top-left corner (a transposed or misindexed draw would not)."""
    write_frames(tmp_path, count=1, size=(40, 36))
    config = tiny_config(tmp_path, numPatchSamples=1)
    data = U.ConvertExrToTensor(f"{tmp_path}/input/frame0_4spp.exr", f"{tmp_path}/gt/frame0.exr")
    layers = read_buffers(f"{tmp_path}/input/frame0_4spp.exr").layers
    shape = U.patch_sampling_pdf(layers, config.patchSize, config.patchSampling).shape
    for corner in ((3, 17), (shape[0] - 1, 0), (0, shape[1] - 1)):
        one_hot = np.zeros(shape)
        one_hot[corner] = 1.0
        monkeypatch.setattr(U, "patch_sampling_pdf", lambda *a, _pdf=one_hot: _pdf)
        patches, _ = U.sample_patches(data, layers, config, np.random.default_rng(0))
        assert [tuple(p["position"]) for p in patches] == [corner]
        y, x = corner
        np.testing.assert_array_equal(patches[0]["diffInput"], data["diffInput"][y:y + config.patchSize,
                                                                                x:x + config.patchSize])


def test_black_patches_are_discarded(tmp_path):
    write_frames(tmp_path, count=1, size=(40, 60))
    path = f"{tmp_path}/input/frame0_4spp.exr"
    layers = read_buffers(path).layers
    for name in ("default", "diffuse", "specular"):
        layers[name][:, :30] = 0                 # the left half is black
    write_buffers(path, layers)
    data = U.ConvertExrToTensor(path, f"{tmp_path}/gt/frame0.exr")
    config = tiny_config(tmp_path, numPatchSamples=40)
    patches, counts = U.sample_patches(data, layers, config, np.random.default_rng(1))
    assert counts["black"] > 0 and counts["kept"] == len(patches) == counts["drawn"] - counts["black"]
    assert all(np.any(data["finalInput"][y:y + 13, x:x + 13]) for y, x in (p["position"] for p in patches))
    kept_all, _ = U.sample_patches(data, layers, config.replace(discardBlackPatches=False), np.random.default_rng(1))
    assert len(kept_all) == counts["drawn"]


# --- TFRecords ---------------------------------------------------------------------------------

def test_records_round_trip_to_the_frame_features(records, tmp_path):
    config = records
    sidecar = json.load(open(U.sidecar_path(config.outputDir, config.dataName)))
    assert sidecar["counts"]["frames"] == 3 and len(sidecar["shards"]) == 2
    assert sidecar["features"]["diffInput"] == [13, 13, 27] and sidecar["config"]["patchSize"] == 13
    dataset, _ = U.InputExr(config.outputDir, config, training=False, batchSize=1)
    frames = {f["id"]: f for shard in sidecar["shards"] for f in shard["frames"]}
    seen = 0
    for batch in dataset:
        frame = frames[int(batch["frame"][0])]
        data = U.ConvertExrToTensor(f"{tmp_path}/input/{frame['noisy']}", f"{tmp_path}/gt/{frame['reference']}")
        y, x = batch["position"][0].numpy()
        np.testing.assert_array_equal(batch["diffInput"][0], data["diffInput"][y:y + 13, x:x + 13])
        # the specular channels are recomputed from the linear colour in float32 (expose_patch)
        np.testing.assert_allclose(batch["specInput"][0], data["specInput"][y:y + 13, x:x + 13], rtol=2e-6, atol=1e-6)
        np.testing.assert_allclose(batch["specGt"][0], data["specGt"][y + 2:y + 11, x + 2:x + 11], rtol=1e-6, atol=1e-7)
        seen += 1
    assert seen == sidecar["counts"]["patches"] == sum(f["kept"] for f in frames.values())


def test_a_record_at_another_exposure_is_the_patch_of_the_exposed_frame(records, tmp_path):
    # exposure augmentation is exact: a patch seen s times brighter has the features and targets of
    # the frame rendered with every emitter s times brighter (radiance x s, variance x s^2)
    config = records
    files, sidecar = U.record_files(config.outputDir, config.dataName, config)
    frames = {f["id"]: f for shard in sidecar["shards"] for f in shard["frames"]}
    serialized = next(iter(tf.data.TFRecordDataset(files[0], compression_type="GZIP")))
    for s in (2.0 ** -3, 1.0, 2.0 ** 4):
        patch = U.AddDataExr(serialized, config, s)
        frame = frames[int(patch["frame"])]
        noisy = read_buffers(f"{tmp_path}/input/{frame['noisy']}").layers
        reference = read_buffers(f"{tmp_path}/gt/{frame['reference']}", REQUIRED_REFERENCE_LAYERS).layers
        inputs, targets = U.make_network_inputs(expose(noisy, s)), U.make_targets(expose(reference, s))
        y, x = patch["position"].numpy()
        window, inner = (slice(y, y + 13), slice(x, x + 13)), (slice(y + 2, y + 11), slice(x + 2, x + 11))
        np.testing.assert_allclose(patch["diffInput"], inputs["diffInput"][window], rtol=1e-6, atol=1e-7 * s)
        np.testing.assert_allclose(patch["specInput"], inputs["specInput"][window], rtol=2e-6, atol=1e-6)
        for name in ("diffGt", "specGt", "finalGt"):
            np.testing.assert_allclose(patch[name], targets[name][inner], rtol=1e-6, atol=1e-7 * max(s, 1), err_msg=name)
        if s != 1.0:   # and back: a power of two scales the linear channels exactly
            again = U.AddDataExr(serialized, config, 1.0)
            np.testing.assert_array_equal(patch["diffInput"][..., :3] / s, again["diffInput"][..., :3])
            np.testing.assert_array_equal(patch["finalGt"] / s, again["finalGt"])


def test_training_patches_come_at_seeded_random_exposures(records):
    config = records.replace(exposureAugmentation=3, shuffleBuffer=1)
    seen = {}
    for _ in range(2):   # the same stream twice: the exposures are the seed's
        exposed, _ = U.InputExr(config.outputDir, config, training=True, batchSize=1)
        plain, _ = U.InputExr(config.outputDir, config.replace(exposureAugmentation=0), training=True, batchSize=1)
        factors = []
        for a, b in zip(exposed.take(24), plain.take(24)):
            assert int(a["frame"][0]) == int(b["frame"][0]) and (a["position"].numpy() == b["position"].numpy()).all()
            ratio = float(tf.reduce_max(a["finalGt"]) / tf.reduce_max(b["finalGt"]))
            factors.append(ratio)
            assert float(a["exposure"][0]) == ratio and float(b["exposure"][0]) == 1.0   # each patch knows its own
            assert np.log2(ratio) == pytest.approx(round(np.log2(ratio))) and abs(np.log2(ratio)) <= 3
        seen[len(seen)] = factors
    assert seen[0] == seen[1] and len(set(seen[0])) >= 3


def test_each_patch_exposure_is_a_uniform_draw_of_whole_stops_in_the_range():
    """patch_exposure: 2^k, k uniform over the integers -3..3 (both ends drawn), a function of
    (seed, index) alone; another seed, another stream."""
    config = Config.defaults().replace(exposureAugmentation=3)
    stops = [round(np.log2(float(U.patch_exposure(config, i)))) for i in range(1400)]
    counts = {k: stops.count(k) for k in range(-3, 4)}
    assert set(stops) == set(range(-3, 4)) and all(140 <= n <= 260 for n in counts.values()), counts   # 200 each
    assert [round(np.log2(float(U.patch_exposure(config, i)))) for i in range(50)] == stops[:50]
    other = [round(np.log2(float(U.patch_exposure(config.replace(seed=1), i)))) for i in range(50)]
    assert other != stops[:50]


def test_the_exposure_normalised_loss_weighs_each_patch_by_its_exposure(records):
    # the L1 of linear colour scales with the exposure s: --exposureNormalizedLoss weighs each
    # patch's diffuse and final loss by 1/s, the specular loss of log colour is left as it is
    config = records
    files, _ = U.record_files(config.outputDir, config.dataName, config)
    exposures = (2.0 ** -3, 1.0, 2.0 ** 4)
    patches = [U.AddDataExr(r, config, s)
               for r, s in zip(tf.data.TFRecordDataset(files[0], compression_type="GZIP").take(3), exposures)]
    batch = {k: tf.stack([p[k] for p in patches]) for k in patches[0]}
    alone = [{k: v[None] for k, v in p.items()} for p in patches]
    plain = denoiser.Trainer(config)
    normalised = denoiser.Trainer(config.replace(exposureNormalizedLoss=True))   # same seed, same weights
    each = np.array([[float(x) for x in plain._losses(p)] for p in alone])        # [patch, (d, s, f)]
    got_plain = [float(x) for x in plain._losses(batch)]
    got_normalised = [float(x) for x in normalised._losses(batch)]
    np.testing.assert_allclose(got_plain, each.mean(axis=0), rtol=1e-5)
    weights = 1 / np.array(exposures)
    np.testing.assert_allclose(got_normalised[0], np.mean(each[:, 0] * weights), rtol=1e-5)
    np.testing.assert_allclose(got_normalised[2], np.mean(each[:, 2] * weights), rtol=1e-5)
    assert got_normalised[1] == pytest.approx(got_plain[1], rel=1e-6)
    assert got_normalised[0] < 0.5 * got_plain[0]   # the +4-stop patch no longer dominates


def test_the_linear_specular_loss_is_the_l1_of_specular_colour_weighed_by_exposure(records):
    # --specularLoss=linear: phase 1's specular loss on exp(output) - 1 against the reference's
    # specular colour (a firefly counts at its size), each patch weighed like the diffuse loss
    config = records.replace(exposureNormalizedLoss=True)
    files, _ = U.record_files(config.outputDir, config.dataName, config)
    exposures = (2.0 ** -2, 1.0, 2.0 ** 3)
    patches = [U.AddDataExr(r, config, s)
               for r, s in zip(tf.data.TFRecordDataset(files[0], compression_type="GZIP").take(3), exposures)]
    batch = {k: tf.stack([p[k] for p in patches]) for k in patches[0]}
    log_trainer = denoiser.Trainer(config)
    linear_trainer = denoiser.Trainer(config.replace(specularLoss="linear"))   # same seed, same weights
    output = linear_trainer.model(batch, training=True)
    predicted = np.expm1(output["specular"].numpy().astype(np.float64))
    reference = np.expm1(batch["specGt"].numpy().astype(np.float64))
    per_patch = np.abs(predicted - reference).mean(axis=(1, 2, 3))
    expected = np.mean(per_patch / np.array(exposures))
    got_log = [float(x) for x in log_trainer._losses(batch)]
    got_linear = [float(x) for x in linear_trainer._losses(batch)]
    np.testing.assert_allclose(got_linear[1], expected, rtol=1e-4)
    np.testing.assert_allclose(got_log[1], np.abs(output["specular"].numpy() - batch["specGt"].numpy()).mean(),
                               rtol=1e-4)
    assert abs(got_linear[1] - got_log[1]) > 1e-3 * got_log[1]
    np.testing.assert_allclose([got_linear[0], got_linear[2]], [got_log[0], got_log[2]], rtol=1e-6)


def test_records_of_the_first_format_are_refused_with_the_reason(records):
    config = records
    path = U.sidecar_path(config.outputDir, config.dataName)
    sidecar = json.load(open(path))
    sidecar["format"] = "kpcn-patches/1"
    open(path, "w").write(json.dumps(sidecar))
    with pytest.raises(errors.RecordsError, match=r"kpcn-patches/1: its specular input is stored log-transformed.*"
                                                  r"make them again with --mode=data"):
        U.InputExr(config.outputDir, config)


def frames_of_batches(dataset, batches):
    return [sorted(set(int(f) for f in batch["frame"].numpy())) for batch in dataset.take(batches)]


def test_training_batches_mix_frames_and_keep_their_seeded_order(tmp_path):
    write_frames(tmp_path, count=6)
    config = tiny_config(tmp_path, numPatchSamples=8, trainBatchSize=4)
    U.GenerateTrainingData(config, framesPerShard=1, progress=False)   # a shard per frame, as frames are written
    # positions of each frame are written in the generator's order, not sorted (raster) order
    single, _ = U.InputExr(config.outputDir, config, training=False, batchSize=100)
    batch = next(iter(single))
    first = batch["position"].numpy()[batch["frame"].numpy() == int(batch["frame"][0])]
    assert list(map(tuple, first)) != sorted(map(tuple, first))

    mixed, _ = U.InputExr(config.outputDir, config, shuffleBuffer=4)
    frames = frames_of_batches(mixed, 3)
    assert len(set().union(*map(set, frames))) >= 5, frames   # 12 patches of 5 or 6 of the 6 frames
    in_order, _ = U.InputExr(config.outputDir, config, shuffleBuffer=4, interleaveShards=1)
    assert len(set().union(*map(set, frames_of_batches(in_order, 3)))) <= 3   # shard after shard: 2 or 3
    # a new pipeline of the same seed gives the same batches (what a resumed run relies on), another seed others
    def first_batches(seed):
        dataset, _ = U.InputExr(config.outputDir, config.replace(seed=seed), shuffleBuffer=4)
        return [(b["frame"].numpy().tolist(), b["position"].numpy().tolist()) for b in dataset.take(12)]
    assert first_batches(0) == first_batches(0) != first_batches(7)


def test_reader_refuses_records_of_other_settings(records):
    for change in (dict(patchSize=15), dict(specularVarianceMode="delta"), dict(reconPatchSize=3),
                   dict(decomposition="none")):
        with pytest.raises(errors.RecordsError, match=r"TrainData\.json: the records were made with other settings"):
            U.InputExr(records.outputDir, records.replace(**change))


def test_records_made_before_a_setting_existed_count_as_its_first_value(records):
    path = U.sidecar_path(records.outputDir, records.dataName)
    sidecar = json.load(open(path))
    for key in U.LEGACY_RECORD_CONFIG:
        del sidecar["config"][key]
    json.dump(sidecar, open(path, "w"))
    U.InputExr(records.outputDir, records)   # the defaults are what such records were made with
    with pytest.raises(errors.RecordsError, match="decomposition='diffuse-specular' vs 'none'"):
        U.InputExr(records.outputDir, records.replace(decomposition="none"))


def test_patch_sampling_changes_the_positions_drawn(tmp_path):
    write_frames(tmp_path, count=1, size=(40, 36))
    positions = {}
    for mode in U.PATCH_SAMPLINGS:
        config = tiny_config(tmp_path, outputDir=str(tmp_path / mode), patchSampling=mode)
        U.GenerateTrainingData(config, progress=False)
        dataset, _ = U.InputExr(config.outputDir, config, training=False, batchSize=1)
        positions[mode] = sorted(tuple(b["position"].numpy()[0]) for b in dataset)
        assert json.load(open(U.sidecar_path(config.outputDir, config.dataName)))["config"]["patchSampling"] == mode
    assert len(set(map(tuple, positions.values()))) == 3


def test_interrupted_record_writing_resumes_to_the_same_records(tmp_path, monkeypatch):
    write_frames(tmp_path, count=5)
    whole = tiny_config(tmp_path, outputDir=f"{tmp_path}/whole")
    U.GenerateTrainingData(whole, framesPerShard=2, progress=False)

    config = tiny_config(tmp_path, outputDir=f"{tmp_path}/resumed")
    real, calls = U._read_frame, []

    def dies_on_the_fourth_frame(*args, **kwargs):
        calls.append(args[0])
        if len(calls) == 4:
            raise KeyboardInterrupt("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(U, "_read_frame", dies_on_the_fourth_frame)
    with pytest.raises(KeyboardInterrupt):
        U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    names = sorted(os.listdir(config.outputDir))   # one complete shard, nothing partial (and the writer's lock)
    assert names == [".TrainData.lock", "TrainData.json", "TrainData_00000.tfrecord.gz"]
    monkeypatch.setattr(U, "_read_frame", real)
    U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    for name in sorted(os.listdir(whole.outputDir)):
        if name.endswith(".gz"):
            a = [r.numpy() for r in tf.data.TFRecordDataset(f"{whole.outputDir}/{name}", compression_type="GZIP")]
            b = [r.numpy() for r in tf.data.TFRecordDataset(f"{config.outputDir}/{name}", compression_type="GZIP")]
            assert a == b, name
    assert json.load(open(f"{config.outputDir}/TrainData.json"))["counts"] == \
        json.load(open(f"{whole.outputDir}/TrainData.json"))["counts"]


def test_a_second_writer_of_a_record_folder_is_refused(records):
    import fcntl

    with open(os.path.join(records.outputDir, f".{records.dataName}.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)   # as another process writing the records would
        with pytest.raises(errors.RecordsError, match="records: another process is writing these records"):
            U.GenerateTrainingData(records, progress=False)
    U.GenerateTrainingData(records, progress=False)   # free again: resumes (nothing left to do)


def test_record_writing_without_references_is_one_line(tmp_path, capsys):
    write_frames(tmp_path, count=1)
    argv = ["denoiser.py", "--mode=data", f"--inputDir={tmp_path}/input", "--gtDir=", f"--outputDir={tmp_path}/r"]
    assert denoiser.DENOISER.run(denoiser.main, argv) == 2
    assert capsys.readouterr().err == ("python denoiser.py: --mode=data needs --inputDir (noisy buffer files) and "
                                       "--gtDir (their references)\n")
    assert not os.path.exists(tmp_path / "r")


def test_an_unwritable_record_folder_is_one_error_naming_the_lock(records):
    lock = os.path.join(records.outputDir, f".{records.dataName}.lock")
    os.remove(lock)
    os.mkdir(lock)   # what cannot be opened for writing, even by root (tests run as root in CI)
    with pytest.raises(errors.OutputError, match=f"^{re.escape(lock)}: cannot write here \\(Is a directory\\)$"):
        U.GenerateTrainingData(records, progress=False)


def test_an_unreadable_buffer_file_is_one_error_naming_it(tmp_path):
    from kpcnlib.exr import check_is_openexr

    (tmp_path / "frame.exr").mkdir()
    with pytest.raises(errors.BufferFileError, match=r"frame.exr: cannot be read \(Is a directory\)$"):
        check_is_openexr(str(tmp_path / "frame.exr"))


def test_truncated_and_corrupted_records_name_the_file(records):
    files, _ = U.record_files(records.outputDir, records.dataName, records)
    with open(files[0], "r+b") as f:
        data = f.read()
        f.seek(len(data) // 2)
        f.write(bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 64]))   # same size, bad bytes
    with pytest.raises(errors.RecordsError, match=os.path.basename(files[0]) + ": corrupted TFRecord file"):
        U.check_record_files(files)
    with pytest.raises(errors.RecordsError, match=os.path.basename(files[0]) + ": corrupted"):
        denoiser.train(records, progress=False)
    with open(files[1], "r+b") as f:
        f.truncate(100)
    with pytest.raises(errors.RecordsError, match=os.path.basename(files[1]) + r": 100 bytes, the sidecar says"):
        U.record_files(records.outputDir, records.dataName, records)


def corrupt_middle(path):
    with open(path, "r+b") as f:
        data = f.read()
        f.seek(len(data) // 2)
        f.write(bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 64]))   # same size, bad bytes


def test_corrupted_validation_records_are_named_not_the_training_ones(records, tmp_path):
    shutil.copytree(records.outputDir, tmp_path / "val")
    files, _ = U.record_files(str(tmp_path / "val"), records.dataName, records)
    corrupt_middle(files[0])
    config = records.replace(validationDir=str(tmp_path / "val"), validationEvery=2)
    with pytest.raises(errors.RecordsError, match=f"^{re.escape(files[0])}: corrupted TFRecord file"):
        denoiser.train(config, progress=False)
    weights = denoiser.train(records.replace(numIterations=1, fineTuneIterations=0, checkpointDir=str(tmp_path / "w")),
                             progress=False)["weights"]
    with pytest.raises(errors.RecordsError, match=f"^{re.escape(files[0])}: corrupted TFRecord file"):
        denoiser.validate_weights(weights, str(tmp_path / "val"))


def test_a_damaged_checkpoint_is_one_error_naming_it(records):
    denoiser.train(records.replace(numIterations=2, fineTuneIterations=0, checkpointEvery=2), progress=False)
    folder = os.path.join(records.checkpointDir, denoiser.CHECKPOINTS_NAME)
    latest = tf.train.latest_checkpoint(folder)
    data = next(p for p in glob.glob(latest + ".data-*"))
    with open(data, "r+b") as f:
        f.truncate(os.path.getsize(data) // 2)
    with pytest.raises(errors.TrainingError, match=f"^{re.escape(latest)}: cannot be restored .*; remove its files and "
                                                   f"its line in {re.escape(folder)}/checkpoint"):
        denoiser.train(records.replace(numIterations=4, fineTuneIterations=0, checkpointEvery=2), progress=False)


def test_init_weights_of_an_exported_model_are_refused_in_one_line(records, tmp_path):
    (tmp_path / "exported.savedmodel").mkdir()
    with pytest.raises(errors.TrainingError, match="exported.savedmodel is an exported SavedModel, which holds no "
                                                   "trainable networks; give the .weights.h5"):
        denoiser.train(records.replace(initWeights=str(tmp_path / "exported.savedmodel")), progress=False)


def test_reference_pairing(tmp_path):
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "a_0001.exr").write_bytes(b"")
    (tmp_path / "gt" / "b_16spp.exr").write_bytes(b"")
    assert U.reference_for("x/a_0001_16spp.exr", str(tmp_path / "gt")).endswith("gt/a_0001.exr")
    assert U.reference_for("x/b_16spp.exr", str(tmp_path / "gt")).endswith("gt/b_16spp.exr")
    with pytest.raises(errors.BufferFileError, match="c_4spp.exr: no reference"):
        U.reference_for("x/c_4spp.exr", str(tmp_path / "gt"))


# --- training ----------------------------------------------------------------------------------

def weights_of(trainer):
    return [v.numpy() for v in trainer.model.weights]


def test_a_few_steps_lower_the_loss_on_a_fixed_batch(records):
    trainer = denoiser.Trainer(records.replace(learningRate=3e-3))
    batch = next(iter(U.InputExr(records.outputDir, records, training=False, batchSize=4)[0]))
    first = [float(x) for x in trainer._component_step(batch)]
    for _ in range(30):
        last = [float(x) for x in trainer._component_step(batch)]
    assert last[0] < 0.7 * first[0] and last[1] < 0.9 * first[1]
    before = last[2]
    for _ in range(10):
        final = float(trainer._fine_tune_step(batch)[2])
    assert final < before


def test_stopped_and_resumed_training_ends_with_the_same_weights(records):
    whole = denoiser.train(records.replace(checkpointDir=records.checkpointDir + "_whole"), progress=False)
    reference = denoiser.Trainer(records)  # a fresh model, to compare against the exported weights
    reference.model.load_weights(whole["weights"])

    first = denoiser.train(records, progress=False, stop_after_steps=4)
    assert first["steps"] == 4 and not first["complete"] and first["phase"] == 1
    resumed = denoiser.train(records, progress=False)   # a new Trainer, restored from the checkpoint
    assert resumed["steps"] == whole["steps"] == 9 and resumed["complete"] and resumed["phase"] == 2
    again = denoiser.Trainer(records)
    again.model.load_weights(resumed["weights"])
    for a, b in zip(weights_of(reference), weights_of(again), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    assert os.path.exists(f"{records.checkpointDir}/training.json")
    from reports import plot_training
    scalars = plot_training.read_scalars(f"{records.checkpointDir}/logs")
    assert [step for step, _ in scalars["loss/final"]] == [2, 4, 6, 8, 9]     # summaryEvery=2, and the end
    assert all(value > 0 for _, value in scalars["speed/patches_per_second"])
    for network in ("diffuse", "specular"):
        assert [step for step, _ in scalars[f"gradient/{network}_norm"]] == [2, 4, 6, 8, 9]
        assert all(value > 0 for _, value in scalars[f"gradient/{network}_norm"])
    plot_training.plot(f"{records.checkpointDir}/logs", f"{records.checkpointDir}/curves.png", 6)
    assert os.path.getsize(f"{records.checkpointDir}/curves.png") > 1000
    config = Config.load(f"{records.checkpointDir}/model.config.json")
    assert config == records


def test_an_events_file_cut_short_gives_its_whole_records(tmp_path):
    from reports import plot_training

    writer = tf.summary.create_file_writer(str(tmp_path))
    with writer.as_default():
        for step in range(1, 6):
            tf.summary.scalar("loss/final", float(step), step=step)
    writer.close()
    path = next(str(p) for p in tmp_path.iterdir() if "tfevents" in p.name)
    assert plot_training.read_scalars(str(tmp_path))["loss/final"] == [(s, float(s)) for s in range(1, 6)]
    with open(path, "r+b") as f:   # the last record cut in half, as by a kill mid-write
        f.truncate(os.path.getsize(path) - 20)
    assert plot_training.read_scalars(str(tmp_path))["loss/final"] == [(s, float(s)) for s in range(1, 5)]


@pytest.mark.slow
def test_killed_training_process_resumes_to_the_same_weights(records):
    """A real SIGKILL in the middle of a run (no chance to save), then the same command again."""
    flags_ = [f"--{k}={v}" for k, v in dict(TINY, outputDir=records.outputDir, numIterations=30,
                                               fineTuneIterations=6, checkpointEvery=4).items()]
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    run_dir = records.checkpointDir + "_killed"
    command = [sys.executable, "denoiser.py", "--mode=train", f"--checkpointDir={run_dir}"] + flags_
    process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    checkpoints = run_dir + "/checkpoints"
    saved = lambda: os.path.isdir(checkpoints) and any(n.startswith("ckpt-8") for n in os.listdir(checkpoints))  # noqa: E731
    deadline = time.time() + 120
    while time.time() < deadline and not saved() and process.poll() is None:
        time.sleep(0.05)
    assert saved(), process.stderr.read().decode()[-2000:] if process.poll() is not None else "no checkpoint in 120 s"
    time.sleep(random.Random(os.getpid()).uniform(0, 0.2))   # somewhere between checkpoints
    assert process.poll() is None, "the run ended before it could be killed"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not os.path.exists(f"{run_dir}/model.weights.h5")
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    uninterrupted = subprocess.run([sys.executable, "denoiser.py", "--mode=train",
                                    f"--checkpointDir={run_dir}_whole"] + flags_,
                                   cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert uninterrupted.returncode == 0, uninterrupted.stderr[-2000:]
    a, b = denoiser.Trainer(records), denoiser.Trainer(records)
    a.model.load_weights(f"{run_dir}/model.weights.h5")
    b.model.load_weights(f"{run_dir}_whole/model.weights.h5")
    for x, y in zip(weights_of(a), weights_of(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)


def test_a_new_run_can_start_from_shipped_weights(records):
    first = denoiser.train(records.replace(checkpointDir=records.checkpointDir + "_first"), progress=False)
    second = records.replace(checkpointDir=records.checkpointDir + "_second", initWeights=first["weights"],
                             numIterations=0, fineTuneIterations=1)
    start = denoiser.Trainer(second)
    start.model.load_weights(first["weights"])
    summary = denoiser.train(second, progress=False)
    assert summary["steps"] == 1
    after = denoiser.Trainer(second)
    after.model.load_weights(summary["weights"])
    # one fine-tuning step from the shipped weights: close to them, not to a fresh initialisation
    fresh = denoiser.Trainer(second.replace(seed=1))
    for a, b, c in zip(weights_of(after), weights_of(start), weights_of(fresh), strict=True):
        if a.ndim == 4:
            assert np.abs(a - b).max() < 0.01 < np.abs(a - c).max()
    with pytest.raises(errors.TrainingError, match="weights of another architecture"):
        denoiser.train(second.replace(checkpointDir=records.checkpointDir + "_third", numKernels=4),
                       progress=False)


def test_init_networks_loads_only_the_named_network(records):
    # another seed, so the shipped networks differ from this run's fresh initialisation
    first = denoiser.train(records.replace(checkpointDir=records.checkpointDir + "_first", seed=1), progress=False)
    shipped = denoiser.Trainer(records)
    shipped.model.load_weights(first["weights"])
    # zero steps: the run folder's weights are exactly what the initialisation made
    second = records.replace(checkpointDir=records.checkpointDir + "_second", initWeights=first["weights"],
                             initNetworks="diffuse", numIterations=0, fineTuneIterations=0)
    started = denoiser.Trainer(second)
    started.model.load_weights(denoiser.train(second, progress=False)["weights"])
    fresh = denoiser.Trainer(second)   # the seeded initialisation of a new run
    for network, expected in (("diffuseNetwork", shipped), ("specularNetwork", fresh)):
        for a, b in zip(getattr(started.model, network).get_weights(), getattr(expected.model, network).get_weights(),
                        strict=True):
            np.testing.assert_array_equal(a, b)
    assert any(np.abs(a - b).max() > 0.01 for a, b in zip(started.model.specularNetwork.get_weights(),
                                                         shipped.model.specularNetwork.get_weights(), strict=True))


def test_each_network_trains_at_its_own_learning_rate_and_on_its_own(records):
    """Phase 1 trains the two networks independently: the specular learning rate does not change the
    diffuse network's weights (so a run's diffuse curve at one rate and another's specular curve at
    another are the curves of a run with both rates), and it does change the specular network's."""
    config = records.replace(numIterations=4, fineTuneIterations=0, learningRate=1e-3)
    weights = {}
    for rate in (1e-3, 1e-5):
        run = config.replace(checkpointDir=f"{records.checkpointDir}_{rate}", specularLearningRate=rate)
        trainer = denoiser.Trainer(run)
        assert float(trainer.diffuse_optimizer.learning_rate) == pytest.approx(1e-3)
        assert float(trainer.specular_optimizer.learning_rate) == pytest.approx(rate)
        trained = denoiser.Trainer(run)
        trained.model.load_weights(denoiser.train(run, progress=False)["weights"])
        weights[rate] = trained.model
    for a, b in zip(weights[1e-3].diffuseNetwork.get_weights(), weights[1e-5].diffuseNetwork.get_weights()):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert any(np.abs(a - b).max() > 1e-4 for a, b in zip(weights[1e-3].specularNetwork.get_weights(),
                                                        weights[1e-5].specularNetwork.get_weights()))
    assert float(denoiser.Trainer(records.replace(specularLearningRate=0)).specular_optimizer.learning_rate) \
        == pytest.approx(records.learningRate)


@pytest.mark.parametrize("schedule,warmup", [("constant", 3), ("cosine", 0), ("cosine", 3)])
def test_learning_rate_schedules_follow_their_formulas(schedule, warmup):
    """denoiser.learning_rate against its docstring's formula, step by step over a 10-step phase."""
    rate, steps = 2e-4, 10
    lr = denoiser.learning_rate(rate, steps, warmup, schedule)
    for n in range(steps):
        if n < warmup:
            expected = rate * n / warmup
        elif schedule == "constant":
            expected = rate
        else:
            expected = rate * (1 + np.cos(np.pi * (n - warmup) / (steps - warmup))) / 2
        assert float(lr(n)) == pytest.approx(expected, rel=1e-5, abs=1e-12), n
    assert denoiser.learning_rate(rate, steps) == rate   # the paper's: a plain float, as before


def test_a_resumed_run_continues_its_schedule(records):
    """The optimisers' rates follow the schedule of their own step counts, which checkpoints keep:
    after 3 steps of a run killed and resumed, the rate is the schedule's at step 3, and phase 2
    starts its own schedule at step 0."""
    config = records.replace(numIterations=6, fineTuneIterations=3, learningRateSchedule="cosine",
                             warmupSteps=2, checkpointEvery=3)
    denoiser.train(config, progress=False, stop_after_steps=3)
    resumed = denoiser.Trainer(config)
    resumed.restore()
    assert int(resumed.step.numpy()) == 3
    expected = denoiser.learning_rate(config.learningRate, 6, 2, "cosine")
    assert float(resumed.diffuse_optimizer.learning_rate) == pytest.approx(float(expected(3)), rel=1e-6)
    assert float(resumed.specular_optimizer.learning_rate) == pytest.approx(float(expected(3)), rel=1e-6)
    assert float(resumed.fine_tune_optimizer.learning_rate) == pytest.approx(config.fineTuneLearningRate)


def test_a_step_reports_each_networks_gradient_norm_before_clipping(records):
    """The steps' last two values: the global norm of each network's gradient (phase 1: of its own
    loss; phase 2: of the final loss), as a tape on the same weights and batch gives it, clipping or not."""
    dataset, _ = U.InputExr(records.outputDir, records, training=True, shuffleBuffer=records.shuffleBuffer)
    batch = next(iter(dataset))
    for phase in (1, 2):
        trainer = denoiser.Trainer(records.replace(clipGradientNorm=1e-9))
        with tf.GradientTape(persistent=True) as tape:
            diffuse, specular, final = trainer._losses(batch)
        if phase == 1:
            expected = (tf.linalg.global_norm(tape.gradient(diffuse, trainer.diffuse_vars)),
                        tf.linalg.global_norm(tape.gradient(specular, trainer.specular_vars)))
        else:
            expected = (tf.linalg.global_norm(tape.gradient(final, trainer.diffuse_vars)),
                        tf.linalg.global_norm(tape.gradient(final, trainer.specular_vars)))
        values = (trainer._component_step if phase == 1 else trainer._fine_tune_step)(batch)
        assert len(values) == 5
        for got, want in zip(values[3:], expected):
            assert float(got) == pytest.approx(float(want), rel=1e-4) and float(want) > 1e-6


def test_gradient_clipping_reaches_the_update(records):
    """--clipGradientNorm: with the global norm clipped to 1e-9, far below Adam's epsilon (1e-7), the
    first step moves the weights ~100x less than without (Adam's first step is lr * g / (|g| + eps):
    unclipped about lr, clipped about lr * |g| / eps); both networks in phase 1, both in phase 2."""
    dataset, _ = U.InputExr(records.outputDir, records, training=True, shuffleBuffer=records.shuffleBuffer)
    batch = next(iter(dataset))
    moved = {}
    for clip in (0.0, 1e-9):
        for phase in (1, 2):
            trainer = denoiser.Trainer(records.replace(clipGradientNorm=clip))
            before = [w.numpy() for w in trainer.all_vars]
            (trainer._component_step if phase == 1 else trainer._fine_tune_step)(batch)
            change = [np.abs(w.numpy() - b).max() for w, b in zip(trainer.all_vars, before)]
            n = len(trainer.diffuse_vars)
            moved[clip, phase] = (max(change[:n]), max(change[n:]))
    for phase in (1, 2):
        for network in (0, 1):
            assert moved[0.0, phase][network] > 0.5 * records.learningRate * (1 if phase == 1 else 0.1)
            assert moved[1e-9, phase][network] < 0.05 * moved[0.0, phase][network]


def test_validation_measures_each_network_against_its_noisy_input(records):
    trainer = denoiser.Trainer(records)
    validation, _ = U.InputExr(records.outputDir, records, training=False)
    # An identity kernel (all logits but the centre's very negative) returns the noisy input.
    last = trainer.model.specularNetwork.layers[-1]
    kernel, bias = last.get_weights()
    centre = records.reconPatchSize ** 2 // 2
    last.set_weights([np.zeros_like(kernel), np.where(np.arange(bias.size) == centre, 0.0, -1e4).astype(bias.dtype)])
    values = trainer.validate(validation)
    half = (records.patchSize - records.cropSize) // 2
    sums, count = {"diffuseNoisy": 0.0, "specularNoisy": 0.0}, 0
    for batch in validation:
        for name, key in (("diffuseNoisy", "diff"), ("specularNoisy", "spec")):
            noisy = batch[f"{key}Input"].numpy()[:, half:-half, half:-half, :3].astype(np.float64)
            sums[name] += np.abs(noisy - batch[f"{key}Gt"].numpy()).sum()
        count += batch["finalGt"].numpy().size
    for name in sums:
        assert values[name] == pytest.approx(sums[name] / count, rel=1e-5)
    assert values["specular"] == pytest.approx(values["specularNoisy"], rel=1e-3)
    assert values["diffuse"] != pytest.approx(values["diffuseNoisy"], rel=1e-3)
    assert values["relMSE"] > 0


def test_a_model_validates_on_patches_of_another_size(tmp_path, records):
    """Trained on 13^2 patches, validated on 17^2 ones (the networks are fully convolutional and the
    loss covers each patch less the kernel's margin): train() with such a validationDir, and
    validate_weights, give what validating with the 17^2 config gives; records made with another
    kernel size are still refused."""
    larger = records.replace(outputDir=f"{tmp_path}/val17", patchSize=17)
    U.GenerateTrainingData(larger, framesPerShard=2, progress=False)
    summary = denoiser.train(records.replace(validationDir=larger.outputDir), progress=False)
    assert summary["complete"]
    values = denoiser.validate_weights(summary["weights"], larger.outputDir)
    model, _ = denoiser.load_model(summary["weights"])
    direct, _ = U.InputExr(larger.outputDir, larger, training=False)
    assert values == pytest.approx(validate(model, larger, direct), rel=1e-6)
    other_kernel = records.replace(outputDir=f"{tmp_path}/val_k3", reconPatchSize=3)
    U.GenerateTrainingData(other_kernel, framesPerShard=2, progress=False)
    with pytest.raises(errors.RecordsError, match="reconPatchSize"):
        denoiser.validate_weights(summary["weights"], other_kernel.outputDir)


def test_validation_ratio_is_one_for_identity_kernels_and_per_patch_against_numpy(records):
    """Both networks as identity kernels return the noisy image: every patch's relMSE equals the noisy
    one's (a NumPy relMSE of eq. 4 on the noisy components), and the geometric-mean ratio is 1."""
    trainer = denoiser.Trainer(records)
    validation, _ = U.InputExr(records.outputDir, records, training=False)
    centre = records.reconPatchSize ** 2 // 2
    for network in (trainer.model.diffuseNetwork, trainer.model.specularNetwork):
        last = network.layers[-1]
        kernel, bias = last.get_weights()
        last.set_weights([np.zeros_like(kernel),
                          np.where(np.arange(bias.size) == centre, 0.0, -1e4).astype(bias.dtype)])
    values = validate(trainer.model, records, validation, per_patch=True)
    half = (records.patchSize - records.cropSize) // 2
    expected = []
    for batch in validation:
        crop = lambda t: batch[t].numpy()[:, half:-half, half:-half, :3].astype(np.float64)  # noqa: E731
        noisy = (crop("albedo") + 0.00316) * crop("diffInput") + np.exp(crop("specInput")) - 1
        reference = batch["finalGt"].numpy().astype(np.float64)
        expected += list(np.mean((noisy - reference) ** 2 / (reference ** 2 + 0.01), axis=(1, 2, 3)))
    # float32 in the graph against float64 here (measured 4e-8 apart)
    np.testing.assert_allclose(values["perPatch"]["relMSENoisy"], expected, rtol=1e-5)
    np.testing.assert_allclose(values["perPatch"]["relMSE"], expected, rtol=1e-5)
    assert values["patches"] == len(expected)
    assert values["relMSERatio"] == pytest.approx(1.0, abs=1e-5)
    # and a ratio is a geometric mean: one patch ten times worse moves it by 10 ** (1 / patches)
    worse = dict(values["perPatch"], relMSE=values["perPatch"]["relMSE"].copy())
    worse["relMSE"][0] *= 10
    assert reduce_patch_errors(worse)["relMSERatio"] == pytest.approx(
        values["relMSERatio"] * 10 ** (1 / len(expected)), rel=1e-6)


def test_the_median_ratio_is_the_typical_patch_and_the_geometric_mean_feels_the_tail():
    """Patch ratios 0.5, 1 and 1e9 (a firefly copied onto its neighbour): the median is 1, the
    geometric mean (0.5e9)^(1/4) with a noise-free patch (0/0), which counts as a ratio of 1; one
    patch of four is worse than its noisy input."""
    per_patch = {"relMSE": np.array([1.0, 2.0, 1e9, 0.0]), "relMSENoisy": np.array([2.0, 2.0, 1.0, 0.0])}
    values = reduce_patch_errors(per_patch)
    assert values["relMSERatioMedian"] == pytest.approx(1.0)
    assert values["relMSERatio"] == pytest.approx((0.5 * 1.0 * 1e9 * 1.0) ** 0.25, rel=1e-9)
    assert values["relMSEWorseShare"] == 0.25   # the firefly patch alone: a ratio of exactly 1 is not worse
    per_patch["relMSE"][0] = 0.1   # ratio 0.05: the median of 0.05, 1, 1, 1e9 stays 1
    assert reduce_patch_errors(per_patch)["relMSERatioMedian"] == pytest.approx(1.0)
    per_patch["relMSE"][1] = 0.2   # ratios 0.05, 0.1, 1, 1e9: the median is 0.55
    assert reduce_patch_errors(per_patch)["relMSERatioMedian"] == pytest.approx(0.55)


def test_traced_validation_in_large_batches_equals_eager_validation_and_follows_new_weights(records):
    """validate's forward is traced from its second call on and batched by VALIDATION_BATCH_SIZE:
    per patch the same figures as the eager forward at batches of 2, and after the weights change
    (as they do between a run's validations) the trace computes with the new ones."""
    trainer = denoiser.Trainer(records)

    def per_patch(batch, eager):
        tf.config.run_functions_eagerly(eager)
        try:
            return validate(trainer.model, records, U.InputExr(records.outputDir, records, training=False,
                                                               batchSize=batch)[0], per_patch=True)["perPatch"]
        finally:
            tf.config.run_functions_eagerly(False)

    for _ in range(2):   # the first call runs eagerly, the second through the trace
        traced = per_patch(None, eager=False)
    eager = per_patch(2, eager=True)
    assert len(traced["relMSE"]) == len(eager["relMSE"]) > 2
    for key in ("relMSE", "diffuse", "specular"):
        np.testing.assert_allclose(traced[key], eager[key], rtol=1e-5)
    rng = np.random.default_rng(3)
    trainer.model.set_weights([w + rng.normal(0, 0.05, w.shape).astype(w.dtype) for w in trainer.model.get_weights()])
    moved, eager_moved = per_patch(None, eager=False), per_patch(2, eager=True)
    np.testing.assert_allclose(moved["relMSE"], eager_moved["relMSE"], rtol=1e-5)
    assert not np.allclose(moved["relMSE"], traced["relMSE"], rtol=1e-3)


def test_the_geometric_mean_ratio_floors_both_sides():
    from kpcnlib.validation import RATIO_FLOOR, geometric_mean_ratio, patch_ratios

    errors, noisy = [0.5, 0.0, 2e-7, 3.0], [1.0, 0.0, 1e-3, 3.0]   # halved, absent (0/0), below the floor, equal
    expected = [0.5, 1.0, RATIO_FLOOR / 1e-3, 1.0]
    np.testing.assert_allclose(patch_ratios(errors, noisy), expected)
    assert geometric_mean_ratio(errors, noisy) == pytest.approx(np.prod(expected) ** 0.25)
    assert np.isnan(geometric_mean_ratio([], []))


def test_validation_of_a_huge_finite_output_is_finite(records):
    # A DPCN whose specular network predicts log colour 80 everywhere outputs exp(80) = 5.5e34: finite
    # in float32 (below the MAX_LOG_SPECULAR clamp), but its square is not. The relMSE is taken in
    # float64, so the validation is a huge finite number, not Inf (which every run would "beat").
    config = records.replace(model="DPCN")
    trainer = denoiser.Trainer(config)
    last = trainer.model.specularNetwork.layers[-1]
    kernel, bias = last.get_weights()
    last.set_weights([np.zeros_like(kernel), np.full_like(bias, 80.0)])
    values = validate(trainer.model, config, U.InputExr(records.outputDir, config, training=False)[0], per_patch=True)
    assert np.all(np.isfinite(values["perPatch"]["relMSE"])) and values["relMSE"] > 1e60
    assert np.isfinite(values["relMSERatio"]) and values["relMSERatio"] > 1e60


def test_validation_at_several_exposures_scores_each_after_scaling_back(records):
    # --validationExposures: every patch once per stop; the noisy image of a patch seen s times
    # brighter, divided by s, is the rendered one (so its relMSE is the same at every stop), while
    # the network's output is not (it is not scale-equivariant): the ratio differs per stop, and
    # the overall ratio is the geometric mean of the stops' (each stop has every patch once)
    trainer = denoiser.Trainer(records)
    plain = validate(trainer.model, records, U.InputExr(records.outputDir, records, training=False)[0], per_patch=True)
    config = records.replace(validationExposures="-2,0,3")
    validation, _ = U.InputExr(records.outputDir, config, training=False)
    values = validate(trainer.model, config, validation, per_patch=True)
    n = plain["patches"]
    assert values["patches"] == n and len(values["perPatch"]["relMSE"]) == 3 * n
    np.testing.assert_array_equal(values["perPatch"]["exposure"], np.repeat([0.25, 1.0, 8.0], n))
    noisy = values["perPatch"]["relMSENoisy"].reshape(3, n)
    for row in noisy:
        np.testing.assert_allclose(row, plain["perPatch"]["relMSENoisy"], rtol=1e-4)
    np.testing.assert_allclose(values["perPatch"]["relMSE"][n:2 * n], plain["perPatch"]["relMSE"], rtol=1e-6)
    by_stop = values["relMSERatioByStop"]
    assert set(by_stop) == {"-2", "+0", "+3"} and by_stop["+0"] == pytest.approx(plain["relMSERatio"], rel=1e-6)
    assert by_stop["-2"] != pytest.approx(by_stop["+3"], rel=1e-3)
    assert values["relMSERatio"] == pytest.approx(np.prod(list(by_stop.values())) ** (1 / 3), rel=1e-6)
    for bad in ("0,0", "-4,x", "9"):
        with pytest.raises(initialize.ConfigError, match="validationExposures"):
            Config.defaults(validationExposures=bad)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(records):
    trainer = denoiser.Trainer(records)
    dataset, _ = U.InputExr(records.outputDir, records)
    trainer.train(dataset, progress=False, stop_after_steps=3)
    good = trainer.manager.latest_checkpoint
    poisoned = dataset.map(lambda b: {**b, "diffGt": b["diffGt"] * np.float32(np.nan)})
    expected = r"non-finite loss or gradient at step 3 .* last good checkpoint is .*ckpt-3"
    with pytest.raises(errors.DivergedError, match=expected) as caught:
        trainer.train(poisoned, progress=False)
    assert caught.value.step == 3 and isinstance(caught.value, errors.TrainingError)
    assert trainer.manager.latest_checkpoint == good


def test_an_infinite_final_loss_stops_only_the_phase_that_optimises_it(records):
    # Phase 1 optimises the two components' losses; the final image's is only reported there (an
    # untrained DPCN's output overflows its float32 square). Phase 2 optimises it: there it stops.
    config = records.replace(numIterations=2, fineTuneIterations=2)
    trainer = denoiser.Trainer(config)
    dataset, _ = U.InputExr(records.outputDir, config)
    poisoned = dataset.map(lambda b: {**b, "finalGt": b["finalGt"] * np.float32(np.inf)})
    summary = trainer.train(poisoned, progress=False, stop_after_steps=2)
    assert summary["steps"] == 2 and not np.isfinite(summary["losses"][2])
    with pytest.raises(errors.TrainingError, match=r"non-finite loss or gradient at step 2 "):
        trainer.train(poisoned, progress=False)


def test_run_folder_of_another_architecture_is_refused(records):
    denoiser.prepare_run_folder(records)
    with pytest.raises(errors.TrainingError, match="--numKernels=8 vs 16"):
        denoiser.prepare_run_folder(records.replace(numKernels=16))
    with pytest.raises(errors.TrainingError, match="--networkInputs=paper vs log-variance"):
        denoiser.prepare_run_folder(records.replace(networkInputs="log-variance"))
    # a folder saved before --networkInputs existed (no such key) resumes as the paper's input
    path = os.path.join(records.checkpointDir, "config.json")
    saved = json.load(open(path))
    del saved["flags"]["networkInputs"]
    json.dump(saved, open(path, "w"))
    denoiser.prepare_run_folder(records)
    with pytest.raises(errors.TrainingError, match="--networkInputs=paper vs log-radiance"):
        denoiser.prepare_run_folder(records.replace(networkInputs="log-radiance"))


DISTRIBUTED_SCRIPT = r"""
import sys, numpy as np, tensorflow as tf
cpu = tf.config.list_physical_devices("CPU")[0]
tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * 2)
sys.path.insert(0, sys.argv[1])
import denoiser, utilities as U
from initialize import Config
from kpcnlib.distribute import make_strategy
config = Config.load(sys.argv[2])
batch = next(iter(U.InputExr(config.outputDir, config, training=False, batchSize=2)[0]))
batch = {k: v for k, v in batch.items() if k not in ("frame", "position")}
results = []
for strategy in (make_strategy(), tf.distribute.get_strategy()):
    tf.keras.utils.set_random_seed(0)
    trainer = denoiser.Trainer(config, strategy)
    if trainer.distributed:
        data = strategy.experimental_distribute_dataset(tf.data.Dataset.from_tensors(batch).repeat())
        batches = iter(data)
    else:
        batches = iter(tf.data.Dataset.from_tensors(batch).repeat())
    for step in range(3):
        trainer._component_step(next(batches))
    trainer._fine_tune_step(next(batches))
    results.append((trainer.replicas, [v.numpy() for v in trainer.model.weights]))
assert results[0][0] == 2 and results[1][0] == 1, [r[0] for r in results]
for a, b in zip(results[0][1], results[1][1]):
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
print("OK")
"""


@pytest.mark.slow
def test_mirrored_training_on_two_cpu_devices_equals_one_device(records, tmp_path):
    config_path = str(tmp_path / "config.json")
    records.save(config_path)
    script = tmp_path / "distributed.py"
    script.write_text(DISTRIBUTED_SCRIPT)
    result = subprocess.run([sys.executable, str(script), ROOT, config_path], capture_output=True, text=True,
                            timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0 and "OK" in result.stdout, result.stderr[-3000:]


# --- evaluation --------------------------------------------------------------------------------

@pytest.fixture
def tiny_model(tmp_path):
    config = tiny_config(tmp_path, checkpointDir=str(tmp_path / "model"))
    trainer = denoiser.Trainer(config)
    rng = np.random.default_rng(0)
    for v in trainer.model.weights:   # random biases too, so every output pixel differs
        v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
    return trainer.model, config, trainer.export()


def test_reflect_index_is_numpy_symmetric_padding():
    for size in (1, 2, 5):
        values = np.arange(size)
        padded = np.pad(values, (13, 17), mode="symmetric")
        np.testing.assert_array_equal(values[reflect_index(np.arange(-13, size + 17), size)], padded)


def test_a_model_no_longer_used_is_freed_with_its_traced_functions(tmp_path):
    import gc
    import weakref

    config = tiny_config(tmp_path, checkpointDir=str(tmp_path / "model"))
    model = denoiser.Trainer(config).model
    layers = random_layers(12, 10, seed=4)
    first = denoise_image(model, config, layers)["default"]
    # the second call reuses the traced functions (equal up to oneDNN's threaded summation order)
    np.testing.assert_allclose(denoise_image(model, config, layers)["default"], first, rtol=1e-5, atol=1e-6)
    # and so does a stream (its step kept beside them)
    for _ in range(2):
        np.testing.assert_allclose(denoise_image(model, config, layers, tile_size=4, strategy="rows")["default"],
                                   first, rtol=1e-5, atol=1e-6)
    assert model.diffuseNetwork in TILE_FUNCTIONS
    gc.collect()   # other tests' models no longer used, so that only this one's entries go below
    network, before = weakref.ref(model.diffuseNetwork), len(TILE_FUNCTIONS)
    del model
    gc.collect()
    assert network() is None and len(TILE_FUNCTIONS) == before - 2   # both networks' entries


@pytest.mark.parametrize("size", [(37, 23), (9, 41), (1, 30)])
def test_tiled_equals_untiled_and_keeps_the_size(tiny_model, size):
    model, config, _ = tiny_model
    layers = random_layers(*size, seed=5)
    whole = denoise_image(model, config, layers, tile_size=1000)
    tiled = denoise_image(model, config, layers, tile_size=8)
    assert whole["tiles"] == 1 and tiled["tiles"] > 1
    for key in ("diffuse", "specular", "default"):
        assert tiled[key].shape == size + (3,)
        np.testing.assert_allclose(tiled[key], whole[key], rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(tiled["default"]))
    assert config.receptiveRadius == 3 * 1 + 2


def test_auto_exposure_makes_the_result_scale_with_the_frame(tiny_model, tmp_path):
    """A frame 2^k times brighter reaches the networks alike under "auto" (its factor is 2^-k times
    the other's), so every output is exactly 2^k times the other's; a fixed exposure is the frame
    exposed, denoised as it is, and scaled back."""
    model, config, _ = tiny_model
    layers = random_layers(21, 18, seed=8)
    auto = denoise_image(model, config, layers, exposure="auto")
    assert auto["exposure"] == exposure_for(layers["default"]) != 1.0
    for k in (-3, 4):
        brighter = denoise_image(model, config, expose(layers, 2.0 ** k), exposure="auto")
        assert brighter["exposure"] == auto["exposure"] * 2.0 ** -k
        for key in ("diffuseLinear", "specularLinear", "default", "diffuse"):
            # equal but for oneDNN's threaded summation order
            np.testing.assert_allclose(brighter[key], auto[key] * np.float32(2.0 ** k), rtol=1e-5, atol=1e-7)
    as_is = denoise_image(model, config, expose(layers, auto["exposure"]), exposure="none")
    for key in ("diffuseLinear", "specularLinear", "default", "diffuse"):
        np.testing.assert_allclose(auto[key], as_is[key] / auto["exposure"], rtol=1e-6)
    np.testing.assert_allclose(auto["specular"], U.log_transform(auto["specularLinear"].astype(np.float64)),
                               rtol=1e-5, atol=1e-6)
    # the networks' output differs with the brightness they see: exposure matters to the result
    plain = denoise_image(model, config, layers, exposure="none")
    assert np.abs(plain["default"] - auto["default"]).max() > 1e-4
    # a file read band by band gets the factor of the whole arrays
    write_buffers(f"{tmp_path}/frame.exr", layers)
    assert exposure_of(bands.BufferBands(f"{tmp_path}/frame.exr")) == auto["exposure"]


def test_auto_exposure_of_a_dark_frame_with_extreme_values_stays_finite(tiny_model):
    model, config, _ = tiny_model
    layers = {k: v * (1e-4 if k in RADIANCE_LAYERS else 1) for k, v in random_layers(16, 16, seed=2).items()}
    for name in ("default", "diffuse", "specular"):
        layers[name][3, 3] = 3e38                 # one value near float32's largest
    result = denoise_image(model, config, layers, exposure="auto")
    assert result["exposure"] == 2.0 ** EXPOSURE_LIMIT
    for key in ("diffuse", "specular", "default", "diffuseLinear", "specularLinear"):
        assert np.all(np.isfinite(result[key])), key


def test_untiled_output_equals_the_network_on_the_padded_image(tiny_model):
    """The tiling is checked against a direct computation, not only against itself."""
    model, config, _ = tiny_model
    layers = random_layers(20, 17, seed=6)
    layers["depth"][3, 4] = 100.0                     # the depth scale must be the image's
    m = config.receptiveRadius
    # The definition: reflect the buffers by m (one more pixel at the top and left for the
    # gradients), features of the whole padded image, drop that row and column, the network.
    padded_layers = {k: np.pad(v, ((m + 1, m), (m + 1, m), (0, 0)), mode="symmetric") for k, v in layers.items()}
    data = U.make_network_inputs(padded_layers)
    direct = model({k: tf.constant(data[k][None, 1:, 1:]) for k in ("diffInput", "specInput", "albedo")})
    h = config.reconPatchSize // 2
    crop = lambda t: t.numpy()[0, m - h:m - h + 20, m - h:m - h + 17]  # noqa: E731
    result = denoise_image(model, config, layers, tile_size=8)
    np.testing.assert_allclose(result["diffuse"], crop(direct["diffuse"]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(result["default"], crop(direct["final"]), rtol=1e-5, atol=1e-5)


def test_max_memory_chooses_the_largest_tile_that_fits(tiny_model, tmp_path):
    model, config, weights = tiny_model
    full = Config.defaults()
    used = 700 * 2 ** 20
    sizes = [tiling.tile_for_memory(full, 2048, used + mb * 2 ** 20, used) for mb in (150, 400, 1000, 4000)]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1] == full.tileSize and all(s % 16 == 0 for s in sizes)
    for mb, size in zip((150, 400, 1000, 4000), sizes):   # the largest whose estimate fits
        estimate = lambda t: (tiling.TILE_OVERHEAD_BYTES + tiling.WINDOW_BYTES_PER_PIXEL * (t + 2 * full.receptiveRadius) ** 2  # noqa: E731
                              + tiling.BAND_BYTES_PER_PIXEL * (t + 2 * full.receptiveRadius + 1) * 2048)
        assert estimate(size) <= mb * 2 ** 20 and (size == full.tileSize or estimate(size + 16) > mb * 2 ** 20)
    with pytest.raises(ValueError, match="MB at least"):
        tiling.tile_for_memory(full, 2048, used + 2 ** 20, used)
    # through evaluate: the tile it chose is in the report, with the process's peak memory
    write_buffers(f"{tmp_path}/noisy.exr", random_layers(40, 30, seed=3))
    budget = int(tiling.resident_bytes() / 2 ** 20) + 80   # about 16 MB for the window: a tile of 32
    report = denoiser.evaluate(f"{tmp_path}/noisy.exr", f"{tmp_path}/den.exr", weights,
                               options=EvaluationOptions(max_memory_mb=budget, precision="float32", strategy="tiles"))
    assert 16 <= report["tiling"]["tileSize"] <= 48 and report["tiling"]["tiles"] > 1 and report["peakMemoryMB"] > 0
    with pytest.raises(errors.KpcnError, match=r"--maxMemoryMB=1 is too little for .*noisy.exr"):
        denoiser.evaluate(f"{tmp_path}/noisy.exr", f"{tmp_path}/den2.exr", weights,
                          options=EvaluationOptions(max_memory_mb=1, precision="float32"))
    assert not os.path.exists(f"{tmp_path}/den2.exr")


def test_evaluate_writes_exr_png_json_and_skips_an_empty_component(tiny_model, tmp_path):
    model, config, weights = tiny_model
    layers = random_layers(24, 30, seed=7)
    layers["specular"][:] = 0
    layers["default"] = layers["diffuse"].copy()
    write_buffers(f"{tmp_path}/noisy.exr", layers)
    write_buffers(f"{tmp_path}/ref.exr", layers)
    report = denoiser.evaluate(f"{tmp_path}/noisy.exr", f"{tmp_path}/out/den.exr", weights, f"{tmp_path}/ref.exr",
                               EvaluationOptions(tile_size=16))
    saved = json.load(open(f"{tmp_path}/out/den.json"))
    assert saved["skippedComponents"] == ["specular"] == report["skippedComponents"]
    assert set(saved["seconds"]) == {"featuresAndIO", "network", "total"}
    # a frame larger than one tile streams down its rows (strips of 12 rows of the 30 + 2 x 5 extended width: 34 rows in 3 steps)
    assert saved["tiling"] == {"strategy": "rows", "tileSize": 16, "overlap": 5, "tiles": 2, "tileInputShape": [12, 40]}
    out = read_buffers(f"{tmp_path}/out/den.exr", required=("default", "diffuse", "specular"))
    assert out.shape == (24, 30) and not np.any(out.layers["specular"])
    np.testing.assert_allclose(out.layers["default"], out.layers["diffuse"], rtol=1e-6)
    assert saved["metrics"]["denoised"]["relMSE"] == pytest.approx(metrics.relmse(out.layers["default"], layers["default"]))
    assert saved["metrics"]["noisy"]["relMSE"] == 0
    import matplotlib.image
    assert matplotlib.image.imread(f"{tmp_path}/out/den.png").shape[:2] == (24, 30)


def test_load_model_reads_every_weight_of_the_file(tiny_model):
    """load_model builds the networks without their random initialisation (every weight zero) and
    reads the file into them: every variable equals the exported model's, none is left zero."""
    model, config, weights = tiny_model
    loaded, _ = denoiser.load_model(weights)
    saved = {v.path: v.numpy() for v in model.weights}
    assert sorted(saved) == sorted(v.path for v in loaded.weights)
    for variable in loaded.weights:
        np.testing.assert_array_equal(variable.numpy(), saved[variable.path], err_msg=variable.path)
        assert np.any(variable.numpy() != 0), variable.path
    fresh = kpcn.Denoiser(config, initialise=False)
    assert all(not np.any(v.numpy()) for v in fresh.weights)


def test_weights_of_another_architecture_give_a_clear_error(tiny_model, tmp_path):
    _, config, weights = tiny_model
    other = str(tmp_path / "other.weights.h5")
    os.link(weights, other)
    config.replace(numKernels=4).save(denoiser.config_path_for_weights(other))
    with pytest.raises(ValueError, match="other.weights.h5: cannot be loaded into the KPCN"):
        denoiser.load_model(other)
    with pytest.raises(ValueError, match="no config beside the weights"):
        os.link(weights, str(tmp_path / "bare.weights.h5"))
        denoiser.load_model(str(tmp_path / "bare.weights.h5"))


def test_cli_evaluate_without_input_gives_one_line():
    result = subprocess.run([sys.executable, "denoiser.py", "--mode=evaluate"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 2 and "needs --input" in result.stderr and "Traceback" not in result.stderr


def test_cli_evaluate_uses_the_shipped_model_by_default(tmp_path):
    # from another folder, with no --weights and no --mode: what a new user types
    write_buffers(str(tmp_path / "noisy.exr"), random_layers(12, 14, seed=8))
    result = subprocess.run([sys.executable, os.path.join(ROOT, "denoiser.py"), "--input=noisy.exr",
                             "--output=out/den.exr"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.load(open(tmp_path / "out" / "den.json"))
    assert report["weights"] == os.path.join(ROOT, "weights", "kpcn.weights.h5")
    assert report["precision"] == initialize.resolve_precision("auto")   # auto as resolved here (a GPU too), said in the JSON
    assert read_buffers(str(tmp_path / "out" / "den.exr"), required=("default",)).shape == (12, 14)


def run_denoiser(*args, cwd=ROOT, timeout=300):
    return subprocess.run([sys.executable, os.path.join(ROOT, "denoiser.py"), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env={k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"})


def test_cli_help_and_a_bad_flag_do_not_load_tensorflow():
    result = subprocess.run([sys.executable, "-X", "importtime", "denoiser.py", "--help"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "--maxMemoryMB" in result.stdout and "--[no]verbose" in result.stdout
    assert "tensorflow" not in result.stderr   # -X importtime lists every module imported
    result = subprocess.run([sys.executable, "-X", "importtime", "denoiser.py", "--tileSize=0"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "tensorflow" not in result.stderr
    said = [line for line in result.stderr.splitlines() if "import time" not in line]
    assert len(said) == 1 and said[0].startswith("python denoiser.py: ") and "--tileSize" in said[0]


def test_cli_start_is_quiet_unless_verbose(tiny_model, tmp_path):
    _, _, weights = tiny_model
    write_buffers(str(tmp_path / "noisy.exr"), random_layers(12, 14, seed=8))
    result = run_denoiser(f"--input={tmp_path}/noisy.exr", f"--output={tmp_path}/den.exr", f"--weights={weights}")
    assert result.returncode == 0, result.stderr[-2000:]
    # no line of TensorFlow's native log (absl's "I0000 00:00:..." format) or its banner
    assert not [line for line in result.stderr.splitlines()
                if re.match(r"[IWEF]\d{4} ", line) or "absl::InitializeLog" in line], result.stderr


def test_an_output_never_replaces_an_input_and_an_existing_one_is_kept(tiny_model, tmp_path):
    _, _, weights = tiny_model
    noisy = tmp_path / "noisy.exr"
    write_buffers(str(noisy), random_layers(12, 14, seed=8))
    before = noisy.read_bytes()
    for output in (str(noisy), str(tmp_path / "noisy.json").replace(".json", ".exr")):
        result = run_denoiser(f"--input={noisy}", f"--output={output}", f"--weights={weights}")
        assert result.returncode == 2 and "would replace the input" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1 and noisy.read_bytes() == before
    # a folder of frames written into itself would replace them too
    result = run_denoiser(f"--input={tmp_path}", f"--output={tmp_path}/", f"--weights={weights}")
    assert result.returncode == 2 and "would replace the input" in result.stderr and noisy.read_bytes() == before
    # the reference is an input too
    result = run_denoiser(f"--input={noisy}", f"--output={tmp_path}/ref.exr", f"--reference={tmp_path}/ref.exr",
                          f"--weights={weights}")
    assert result.returncode == 2 and "would replace the input" in result.stderr
    # an existing output is kept unless --overwrite
    out = tmp_path / "out.exr"
    out.write_bytes(b"mine")
    result = run_denoiser(f"--input={noisy}", f"--output={out}", f"--weights={weights}")
    assert result.returncode == 2 and "exists; --overwrite replaces it" in result.stderr and out.read_bytes() == b"mine"
    result = run_denoiser(f"--input={noisy}", f"--output={out}", f"--weights={weights}", "--overwrite")
    assert result.returncode == 0 and read_buffers(str(out), ("default",)).shape == (12, 14)


def test_ctrl_c_in_a_batch_ends_in_one_line_and_leaves_no_partial_file(tiny_model, tmp_path):
    _, _, weights = tiny_model
    # The interrupt is sent once the first frame is done. Frames take ~0.1 s, and this process
    # can wait seconds for the CPU: 120 were all done before it came once (the suite beside a
    # render), so a batch that ends first is run again with four times the frames.
    frames_count, written = 120, 0
    for attempt in range(3):
        for i in range(written, frames_count):
            write_buffers(f"{tmp_path}/in/frame{i:04d}.exr", random_layers(40, 40, seed=i))
        written, out = frames_count, tmp_path / f"out{attempt}"
        # The child gets SIGINT's default action: a suite started in the background by a shell
        # without job control (`nohup make test &`) inherits SIGINT ignored, and Python then keeps it
        # ignored, so the batch ran to its end (seen twice). faulthandler: should the process not end
        # after the interrupt, SIGABRT makes it print every thread's stack, which the failure shows.
        process = subprocess.Popen([sys.executable, "denoiser.py", f"--input={tmp_path}/in", f"--output={out}/",
                                    f"--weights={weights}", "--tileSize=16"], cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONFAULTHANDLER": "1"},
                                   preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.time() + 240
        while not os.path.exists(f"{out}/frame0000.json") and time.time() < deadline:
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        try:
            _, stderr = process.communicate(timeout=300)
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGABRT)
            _, stderr = process.communicate(timeout=60)
            pytest.fail(f"still running 300 s after the interrupt; its stacks:\n{stderr[-6000:]}")
        done = [n for n in os.listdir(out) if n.endswith(".json") and n != "summary.json"]
        if len(done) < frames_count:
            break
        frames_count *= 4   # the batch ended before the signal reached it (it may have come at the exit)
    assert process.returncode == 130, stderr[-2000:]
    last = stderr.strip().splitlines()[-1].split("\r")[-1]   # after the progress bars' last redraw
    assert last == "python denoiser.py: interrupted" and "Traceback" not in stderr, stderr[-500:]
    left = os.listdir(out)
    assert not [name for name in left if name.startswith(".")]   # no temporary left behind
    assert 0 < len(done) < frames_count   # stopped midway
    assert all(read_buffers(f"{out}/{n}", ("default",)).shape == (40, 40) for n in left if n.endswith(".exr"))


# --- batch evaluation --------------------------------------------------------------------------

def test_inputs_are_a_file_a_folder_or_a_glob(tmp_path):
    write_frames(tmp_path, count=3)
    names = [f"{tmp_path}/input/frame{i}_4spp.exr" for i in range(3)]
    (tmp_path / "input" / "notes.txt").write_text("not a frame")
    assert resolve_inputs(names[1]) == [names[1]]
    assert resolve_inputs(f"{tmp_path}/input") == names
    assert resolve_inputs(f"{tmp_path}/input/frame[02]_*.exr") == [names[0], names[2]]
    with pytest.raises(errors.BufferFileError, match="missing.exr: no such file"):
        resolve_inputs(f"{tmp_path}/missing.exr")
    with pytest.raises(errors.BufferFileError, match=r"\*_64spp.exr: matches no file"):
        resolve_inputs(f"{tmp_path}/input/*_64spp.exr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(errors.BufferFileError, match="empty: no .exr file"):
        resolve_inputs(f"{tmp_path}/empty")
    assert is_batch(f"{tmp_path}/input", None) and is_batch("a/*.exr", "o.exr")
    assert is_batch(names[0], f"{tmp_path}/out/") and not is_batch(names[0], "o.exr")
    (tmp_path / "input" / "folder.exr").mkdir()   # a folder named like a frame is not a frame
    assert resolve_inputs(f"{tmp_path}/input") == names


def test_two_frames_of_one_name_in_different_folders_are_refused_before_anything_is_written(tmp_path, capsys):
    for shot in ("a", "b"):
        write_frames(tmp_path / shot, count=1)
    argv = ["denoiser.py", f"--input={tmp_path}/*/input/frame0_4spp.exr", f"--output={tmp_path}/out/"]
    assert denoiser.DENOISER.run(denoiser.main, argv) == 2
    assert capsys.readouterr().err == (f"python denoiser.py: --input: {tmp_path}/a/input/frame0_4spp.exr and "
                                       f"{tmp_path}/b/input/frame0_4spp.exr would both be written to "
                                       f"{tmp_path}/out/frame0_4spp.exr; denoise them into different --output folders\n")
    assert not os.path.exists(tmp_path / "out")


def test_a_batch_loads_the_model_once_and_resumes(tiny_model, tmp_path, monkeypatch):
    _, config, weights = tiny_model
    write_frames(tmp_path, count=3)
    inputs = resolve_inputs(f"{tmp_path}/input")
    out = f"{tmp_path}/out"
    loads, evaluated = [], []
    real_load, real_evaluate = denoiser.load_model, denoiser.evaluate
    monkeypatch.setattr(denoiser, "load_model", lambda *a, **k: loads.append(a) or real_load(*a, **k))
    monkeypatch.setattr(denoiser, "evaluate", lambda path, *a, **k: evaluated.append(path) or real_evaluate(path, *a, **k))

    summary = denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", EvaluationOptions(tile_size=16, precision="float32"),
                                       progress=False)
    assert len(loads) == 1 and evaluated == inputs
    assert summary["counts"] == {"denoised": 3, "skipped": 0, "failed": 0}
    assert json.load(open(f"{out}/summary.json")) == summary
    # each output is the one-frame evaluation's, with its metrics against the paired reference
    model, _ = real_load(weights)
    for i, frame in enumerate(summary["frames"]):
        assert frame["output"] == f"{out}/frame{i}_4spp.exr"
        noisy = read_buffers(inputs[i]).layers
        expected = denoise_image(model, config, noisy, tile_size=16, exposure="auto")["default"]
        got = read_buffers(frame["output"], required=("default",)).layers["default"]
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
        reference = read_buffers(f"{tmp_path}/gt/frame{i}.exr", REQUIRED_REFERENCE_LAYERS).layers["default"]
        assert frame["relMSE"]["denoised"] == pytest.approx(metrics.relmse(got, reference), rel=1e-5)
    assert summary["meanRelMSE"]["denoised"] == pytest.approx(np.mean([f["relMSE"]["denoised"] for f in summary["frames"]]))

    # run again: nothing to do; a changed input, or --overwrite, is denoised again
    evaluated.clear()
    summary = denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", FLOAT32, progress=False)
    assert evaluated == [] and summary["counts"] == {"denoised": 0, "skipped": 3, "failed": 0}
    assert summary["frames"][1]["relMSE"]  # a skipped frame still reports what its JSON holds
    os.utime(inputs[1], ns=(time.time_ns(), time.time_ns() + 10**9))
    denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", FLOAT32, progress=False)
    assert evaluated == [inputs[1]]
    evaluated.clear()
    denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", FLOAT32, overwrite=True, progress=False)
    assert evaluated == inputs
    evaluated.clear()   # another exposure is another output
    denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", EvaluationOptions(precision="float32", exposure="none"),
                             progress=False)
    assert evaluated == inputs
    # other weights (same path, new contents) or no reference: everything again
    evaluated.clear()
    model.diffuseNetwork.weights[0].assign(model.diffuseNetwork.weights[0] * 0.5)
    model.save_weights(weights)
    denoiser.evaluate_frames(inputs, out, weights, f"{tmp_path}/gt", FLOAT32, progress=False)
    assert evaluated == inputs
    evaluated.clear()
    denoiser.evaluate_frames(inputs, out, weights, None, FLOAT32, progress=False)
    assert evaluated == inputs
    # an interrupted frame (its JSON, written last, missing) is done again
    evaluated.clear()
    os.remove(f"{out}/frame2_4spp.json")
    denoiser.evaluate_frames(inputs, out, weights, None, FLOAT32, progress=False)
    assert evaluated == [inputs[2]]


def test_a_bad_frame_is_reported_and_the_others_are_denoised(tiny_model, tmp_path):
    _, _, weights = tiny_model
    write_frames(tmp_path, count=2)
    (tmp_path / "input" / "frame1_4spp.exr").write_bytes(b"not an exr")
    write_buffers(f"{tmp_path}/input/frame9_4spp.exr", random_layers(20, 20, seed=3))   # no reference
    result = subprocess.run([sys.executable, "denoiser.py", f"--input={tmp_path}/input", f"--output={tmp_path}/out",
                             f"--reference={tmp_path}/gt", f"--weights={weights}"], cwd=ROOT, capture_output=True,
                            text=True, timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "frame1_4spp.exr" in result.stderr and "frame9_4spp.exr: no reference" in result.stderr
    assert "2 of 3 frames failed" in result.stderr.splitlines()[-1]
    assert "frames" in result.stderr   # the progress bar over frames
    summary = json.load(open(tmp_path / "out" / "summary.json"))
    assert [f["status"] for f in summary["frames"]] == ["denoised", "failed", "failed"]
    assert os.path.exists(tmp_path / "out" / "frame0_4spp.exr") and not os.path.exists(tmp_path / "out" / "frame1_4spp.exr")


def test_a_large_frame_shows_progress_over_tiles(tiny_model, capsys):
    model, config, _ = tiny_model
    denoise_image(model, config, random_layers(20, 20, seed=1), tile_size=8, progress=True)
    assert "tiles" in capsys.readouterr().err
    denoise_image(model, config, random_layers(20, 20, seed=1), tile_size=32, progress=True)
    assert "tiles" not in capsys.readouterr().err   # one tile: no bar


def test_cli_batch_output_must_be_a_folder(tmp_path):
    result = subprocess.run([sys.executable, "denoiser.py", f"--input={tmp_path}/*.exr", "--output=x.exr"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 2 and "--output must be a folder" in result.stderr


# --- export ------------------------------------------------------------------------------------

def test_an_exported_model_runs_in_a_fresh_process_with_tensorflow_alone(tiny_model, tmp_path):
    model, config, weights = tiny_model
    path = export_saved_model(model, config, str(tmp_path / "kpcn.savedmodel"))
    layers = random_layers(20, 26, seed=5)
    write_buffers(f"{tmp_path}/noisy.exr", layers)
    expected = denoise_image(model, config, layers)
    # the whole frame's network inputs, padded as denoise_image pads it (its features, eq. 6)
    m, h = config.receptiveRadius, config.reconPatchSize // 2
    padded = {k: np.pad(v, ((m + 1, m), (m + 1, m), (0, 0)), mode="symmetric") for k, v in layers.items()}
    data = U.make_network_inputs(padded)
    np.savez(tmp_path / "inputs.npz", **{k: data[k][None, 1:, 1:] for k in ("diffInput", "specInput", "albedo")})
    script = (
        "import sys, numpy as np, tensorflow as tf\n"
        f"model = tf.saved_model.load({path!r})\n"
        f"d = np.load({str(tmp_path / 'inputs.npz')!r})\n"
        "out = model.serve(diffInput=d['diffInput'], specInput=d['specInput'], albedo=d['albedo'])\n"
        f"np.save({str(tmp_path / 'final.npy')!r}, out['final'].numpy()[0])\n"
        "print('project code loaded:', any(m in sys.modules for m in ('denoiser', 'model', 'weighted_average')))\n")
    # -I: isolated, so neither the repository nor the test's folder is on the path
    result = subprocess.run([sys.executable, "-I", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "project code loaded: False" in result.stdout
    final = np.load(tmp_path / "final.npy")[m - h:m - h + 20, m - h:m - h + 26]
    np.testing.assert_allclose(final, expected["default"], rtol=1e-5, atol=1e-5)

    # denoiser.py --weights takes the folder and gives the output of the weights it was made from
    result = subprocess.run([sys.executable, "denoiser.py", f"--input={tmp_path}/noisy.exr", f"--weights={path}",
                             f"--output={tmp_path}/out/den.exr", "--tileSize=8"], cwd=ROOT, capture_output=True,
                            text=True, timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    assert result.returncode == 0, result.stderr[-3000:]
    out = read_buffers(f"{tmp_path}/out/den.exr", required=("default",)).layers["default"]
    as_the_cli = denoise_image(model, config, layers, exposure="auto")["default"]   # its default exposure
    np.testing.assert_allclose(out, as_the_cli, rtol=1e-5, atol=1e-5)
    report = json.load(open(f"{tmp_path}/out/den.json"))
    assert report["precision"] == "float32" and report["tiling"]["tiles"] == 12


def test_a_folder_that_is_not_an_exported_model_is_refused(tmp_path):
    with pytest.raises(errors.WeightsError, match="not an exported model"):
        denoiser.load_model(str(tmp_path))


# --- what a frame does not need ------------------------------------------------------------------

def frame_with_empty_regions(height=40, width=52):
    layers = random_layers(height, width, seed=11)
    layers["diffuse"][:, :24] = 0                         # no diffuse light on the left
    layers["specular"][:] = 0
    layers["specular"][30:, 44:] = 1.5                    # specular only in a corner
    layers["default"] = layers["diffuse"] + layers["specular"]
    return layers


def test_empty_tiles_are_skipped_exactly(tiny_model):
    model, config, _ = tiny_model
    layers = frame_with_empty_regions()
    skipped = denoise_image(model, config, layers, tile_size=8)
    every_tile = denoise_image(model, config, layers, tile_size=8, skip_empty=False)
    whole = denoise_image(model, config, layers, tile_size=1000, skip_empty=False)
    for key in ("diffuse", "specular", "default"):
        # equal up to float32 rounding: two runs of the same convolutions may differ in the last bit
        # (oneDNN picks its algorithm per call), while a skipped tile is exactly 0 = a kernel average of zeros
        np.testing.assert_allclose(skipped[key], every_tile[key], rtol=1e-6, atol=0)
        np.testing.assert_allclose(skipped[key], whole[key], rtol=1e-5, atol=1e-6)
    assert not every_tile["specular"][:28].any() and not every_tile["diffuse"][:, :14].any()
    assert every_tile["tilesRun"] == {"diffuse": 35, "specular": 35} and every_tile["tiles"] == 35
    # naive count: a tile is skipped when its transformed colour is zero over the tile grown by k // 2
    half = config.reconPatchSize // 2
    for name in ("diffuse", "specular"):
        padded = np.pad(layers[name], ((half, half), (half, half), (0, 0)), mode="symmetric")
        empty = sum(not np.any(padded[y:y + 8 + 2 * half, x:x + 8 + 2 * half])
                    for y in range(0, 40, 8) for x in range(0, 52, 8))
        assert skipped["tilesSkipped"][name] == empty > 0, name
    assert skipped["tilesSkipped"]["specular"] > skipped["tilesSkipped"]["diffuse"]


def test_without_decomposition_the_diffuse_network_never_runs(tmp_path):
    config = tiny_config(tmp_path, decomposition="none", checkpointDir=str(tmp_path / "none"))
    model = denoiser.Trainer(config).model
    layers = random_layers(20, 18, seed=9)
    result = denoise_image(model, config, layers, tile_size=8)
    assert result["tilesRun"]["diffuse"] == 0 and result["tilesRun"]["specular"] == result["tiles"]
    assert not result["diffuse"].any()
    np.testing.assert_allclose(result["default"], result["specularLinear"], rtol=1e-6)


def test_dpcn_runs_every_tile(tmp_path):
    config = tiny_config(tmp_path, model="DPCN", checkpointDir=str(tmp_path / "dpcn"))
    model = denoiser.Trainer(config).model
    result = denoise_image(model, config, frame_with_empty_regions(), tile_size=8)
    assert result["tilesSkipped"] == {"diffuse": 0, "specular": 0} and result["skipped"] == []


def test_converged_pixels_pass_through_and_cost_nothing(tiny_model):
    model, config, _ = tiny_model
    layers = random_layers(40, 52, seed=12)
    # a constant emitter seen directly over the top 16 rows: every sample agreed
    for name, value in (("default", 3.0), ("specular", 3.0), ("diffuse", 0.0)):
        layers[name][:16] = value
        layers[f"{name}Variance"][:16] = 0
    layers["default"][16:] = layers["diffuse"][16:] + layers["specular"][16:]
    layers["defaultVariance"][20, 5] = layers["diffuseVariance"][20, 5] = layers["specularVariance"][20, 5] = 0
    layers["default"][21, 5] = layers["diffuse"][21, 5] = layers["specular"][21, 5] = 0   # black, not converged
    layers["defaultVariance"][21, 5] = layers["diffuseVariance"][21, 5] = layers["specularVariance"][21, 5] = 0
    mask = converged_pixels(layers)
    assert mask[:16].all() and mask[20, 5] and not mask[21, 5] and mask.sum() == 16 * 52 + 1
    on = denoise_image(model, config, layers, tile_size=8, converged_passthrough=True)
    off = denoise_image(model, config, layers, tile_size=8)
    np.testing.assert_allclose(on["default"][mask], layers["default"][mask], rtol=1e-6)
    # the other pixels as without it (to 1e-6: two calls of TensorFlow's CPU kernels on a loaded
    # machine were measured 1 ulp apart on 2% of pixels; what the passthrough changes is O(1))
    np.testing.assert_allclose(on["default"][~mask], off["default"][~mask], rtol=1e-6, atol=1e-7)
    assert not np.allclose(off["default"][:16], layers["default"][:16])   # the network would change them
    assert on["convergedPixels"] == mask.sum()
    assert on["tilesRun"]["specular"] == off["tilesRun"]["specular"] - 14   # the two rows of tiles above row 16
    # a frame with no noise at all runs no network
    quiet = {k: (np.zeros_like(v) if k.endswith("Variance") else v) for k, v in layers.items()}
    quiet["default"][21, 5] = 1
    assert denoise_image(model, config, quiet, tile_size=8, converged_passthrough=True)["tilesRun"] == {
        "diffuse": 0, "specular": 0}


def test_evaluation_reads_and_writes_by_bands(tiny_model, tmp_path, monkeypatch):
    model, config, weights = tiny_model
    layers = random_layers(70, 33, seed=13)
    write_buffers(f"{tmp_path}/noisy.exr", layers)
    heights, real_rows = [], bands.BufferBands.rows

    def rows(self, y0, y1, names=None):
        heights.append((y1 - y0, names))
        return real_rows(self, y0, y1, names)

    monkeypatch.setattr(bands.BufferBands, "rows", rows)
    monkeypatch.setattr(tiling, "PREVIEW_PIXELS", 600)   # 70 x 33 = 2310 px: every 2nd pixel
    report = denoiser.evaluate(f"{tmp_path}/noisy.exr", f"{tmp_path}/den.exr", weights, options=FLOAT32_16)
    m = config.receptiveRadius
    # never the whole image: a tile row and its margins (the depth scale: a pass over depth alone;
    # the exposure: a pass over the colour alone)
    assert max(h for h, names in heights if names is None) <= 16 + 2 * m + 1 < 70
    assert {names for _, names in heights} == {None, ("depth",), ("default",)}
    expected = denoise_image(model, config, layers, tile_size=16, exposure="auto")["default"]
    np.testing.assert_allclose(read_buffers(f"{tmp_path}/den.exr", ("default",)).layers["default"], expected,
                               rtol=1e-5, atol=1e-6)
    from PIL import Image

    assert report["previewStep"] == 2
    preview = np.asarray(Image.open(f"{tmp_path}/den.png"))
    np.testing.assert_allclose(preview / 255, metrics.ldr(expected[::2, ::2]), atol=1 / 255 + 1e-6)


def test_without_the_decomposition_training_leaves_the_skipped_diffuse_network_as_initialised(tmp_path):
    """KPCN without the decomposition trains one network: both phases run with the diffuse network
    skipped (its gradients zeros, not None), so its weights stay the seeded initialisation and its
    gradient norm is 0, while the specular network learns."""
    write_frames(tmp_path)
    config = tiny_config(tmp_path, decomposition="none", outputDir=f"{tmp_path}/records-none",
                         learningRate=1e-3, fineTuneLearningRate=1e-3)
    U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    summary = denoiser.train(config, progress=False)
    assert summary["steps"] == config.numIterations + config.fineTuneIterations
    assert summary["losses"][0] == 0 and summary["losses"][3] == 0   # the diffuse loss and gradient norm
    trained, fresh = denoiser.Trainer(config.replace(checkpointDir=f"{tmp_path}/other")), denoiser.Trainer(config)
    trained.model.load_weights(summary["weights"])
    for a, b in zip(trained.model.diffuseNetwork.get_weights(), fresh.model.diffuseNetwork.get_weights(), strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(np.abs(a - b).max() > 1e-4 for a, b in zip(trained.model.specularNetwork.get_weights(),
                                                         fresh.model.specularNetwork.get_weights(), strict=True))


def test_validation_figures_beyond_float32_are_logged_as_inf(tmp_path):
    """An untrained DPCN's validation relMSE (a mean of exp(log colour) errors, 1e39) is beyond
    float32: TensorFlow refuses such a Python float, which stopped a DPCN run at its first
    validation. log_validation logs it as inf and every other figure as it is."""
    from kpcnlib.validation import log_validation
    from reports import plot_training

    values = {"relMSE": 1e39, "relMSERatio": 2.5, "relMSERatioMedian": 1.5, "relMSEWorseShare": 0.25,
              "relMSERatioByStop": {"-4": 3.0, "+4": 0.5}, "diffuse": 0.125, "diffuseNoisy": 0.5,
              "specular": 1e300, "specularNoisy": 0.75}
    with pytest.raises(ValueError):   # what the summary refused before
        tf.constant(values["relMSE"])
    writer = tf.summary.create_file_writer(str(tmp_path))
    log_validation(values, writer, step=300)
    writer.close()
    scalars = plot_training.read_scalars(str(tmp_path))
    assert scalars["validation/relMSE"] == [(300, float("inf"))] == scalars["validation/specular_L1"]
    assert scalars["validation/relMSE_ratio_to_noisy_at_-4_stops"] == [(300, 3.0)]
    for name, key in (("relMSE_ratio_to_noisy", "relMSERatio"), ("relMSE_ratio_to_noisy_median", "relMSERatioMedian"),
                      ("share_worse_than_noisy", "relMSEWorseShare"), ("diffuse_L1", "diffuse"),
                      ("diffuse_L1_noisy_input", "diffuseNoisy"), ("specular_L1_noisy_input", "specularNoisy")):
        assert scalars[f"validation/{name}"] == [(300, values[key])], name


def test_the_validation_line_stays_one_short_line_for_a_diverging_run(capsys):
    """A diverging DPCN's validation relMSE reached 1e74: printed as a fixed-point number it was a
    75-digit line. relMSE and its ratio are printed in significant digits (%g), the L1s to 4 decimals."""
    from kpcnlib import callbacks

    values = {"relMSE": 3.8019670031450453e74, "relMSERatio": 3592.3718, "diffuse": 0.40343,
              "diffuseNoisy": 0.70841, "specular": 0.48212, "specularNoisy": 0.087512}
    callbacks.Validation(lambda writer, step: values, writer=None, every=300, total=3000,
                         verbose=True).on_step(2700, losses=None)
    assert capsys.readouterr().out == ("step 2700 validation: relMSE 3.802e+74 (ratio to noisy 3592.4); "
                                       "L1 diffuse 0.4034 (noisy 0.7084), specular 0.4821 (noisy 0.0875)\n")


def test_the_progress_bar_text_stays_short_for_a_diverging_run(tmp_path):
    """The progress bar's window losses in %g: a diverging DPCN's final loss (2e12) was a 17-character
    fixed-point figure, the twin of the validation line above."""
    from types import SimpleNamespace

    from kpcnlib import callbacks

    shown = []
    summaries = callbacks.Summaries(tf.summary.create_file_writer(str(tmp_path)), every=2, total=10, batch_size=5,
                                    fine_tune_from=10, times=SimpleNamespace(wait_fraction=0.0),
                                    train_seconds=lambda: 1.0, progress=SimpleNamespace(describe=shown.append))
    for step, losses in ((1, (1.0, 0.25, 2e12)), (2, (1.0448, 0.25, 2.193609483438e12))):
        summaries.on_step(step, losses)
    assert shown[0].startswith("phase 1 loss d=1.0224 s=0.25 f=2.0968e+12 "), shown
