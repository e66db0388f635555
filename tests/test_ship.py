"""Deciding on weights: reports.ship (a run's weights replace the shipped ones only when they validate
better, and every run is recorded in NAME.training.json) and the validation trend of
reports.plot_training (what the next steps would give)."""

import json
import os
import shutil

import pytest

import denoiser
import utilities as U
from kpcnlib import files
from reports import ship
from test_denoiser import tiny_config, write_frames


@pytest.fixture
def trained_run(tmp_path):
    write_frames(tmp_path)
    config = tiny_config(tmp_path)
    U.GenerateTrainingData(config, framesPerShard=2, progress=False)
    denoiser.train(config, progress=False)
    return config


def test_the_first_run_ships_and_its_record_describes_it(trained_run, tmp_path):
    weights_dir = tmp_path / "weights"
    weights_dir.mkdir()
    run = trained_run.checkpointDir
    first = ship.ship(run, trained_run.outputDir, "tiny", note="first", weights_dir=str(weights_dir))
    assert first["shipped"] and first["improvement"] is None
    shipped = weights_dir / "tiny.weights.h5"
    assert files.file_digest(str(shipped)) == files.file_digest(os.path.join(run, denoiser.WEIGHTS_NAME))
    record = json.load(open(weights_dir / "tiny.training.json"))
    assert record["perNetwork"]["diffuse"]["steps"] == record["steps"] == 9
    assert record["validation"]["relMSERatio"] == pytest.approx(first["validation"]["run"]["relMSERatio"])
    # the families the weights have seen are kept with them, for reports on a machine without the records
    frames = ["frame0", "frame1", "frame2"]
    assert record["trainingFamilies"] == frames
    elsewhere = trained_run.replace(outputDir=str(tmp_path / "gone"), inputDir=str(tmp_path / "gone" / "input"))
    assert ship.training_families(elsewhere, str(shipped)) == frames
    assert ship.training_families(elsewhere) is None and ship.training_families(trained_run) == frames
    # the shipped weights load with their config and validate as the run's did, at the three
    # stops ship sees every patch at (issue 26), which are not the config's one
    again = denoiser.validate_weights(str(shipped), trained_run.outputDir, exposures="-4,0,4")
    assert again["relMSERatio"] == pytest.approx(first["validation"]["run"]["relMSERatio"], rel=1e-6)
    assert set(first["validation"]["run"]["relMSERatioByStop"]) == {"-4", "+0", "+4"}
    assert first["validationExposures"] == "-4,0,4"
    as_rendered = denoiser.validate_weights(str(shipped), trained_run.outputDir)
    assert as_rendered["relMSERatio"] == pytest.approx(first["validation"]["run"]["relMSERatioByStop"]["+0"], rel=1e-6)

    # the shipped weights again (from their run, or copied to another folder): nothing to decide
    copy = str(tmp_path / "run-copy")
    shutil.copytree(run, copy)
    for folder in (run, copy):
        assert ship.ship(folder, trained_run.outputDir, "tiny", weights_dir=str(weights_dir))["alreadyShipped"]
    assert len(json.load(open(weights_dir / "tiny.training.json"))["runs"]) == 1
    # a dry run changes nothing
    os.remove(shipped)
    assert ship.ship(run, trained_run.outputDir, "tiny", dry_run=True, weights_dir=str(weights_dir))["shipped"] is False
    assert not shipped.exists()


def ship_then_train_from_the_shipped(trained_run, tmp_path):
    """The first run shipped to tmp_path/weights, and a second run trained from those weights:
    (weights_dir, the shipped weights' path, the second run's config)."""
    weights_dir = tmp_path / "weights"
    weights_dir.mkdir()
    ship.ship(trained_run.checkpointDir, trained_run.outputDir, "tiny", weights_dir=str(weights_dir))
    shipped = str(weights_dir / "tiny.weights.h5")
    follow = tiny_config(tmp_path, checkpointDir=str(tmp_path / "run2"), initWeights=shipped, seed=5)
    denoiser.train(follow, progress=False)
    return weights_dir, shipped, follow


def test_a_better_run_started_from_the_shipped_weights_replaces_them(trained_run, tmp_path, monkeypatch):
    run = trained_run.checkpointDir
    # a second run from the shipped weights, its validation figures chosen to be better / worse
    weights_dir, shipped, follow = ship_then_train_from_the_shipped(trained_run, tmp_path)
    figures = {"relMSE": 0.1, "diffuse": 0.1, "diffuseNoisy": 0.2, "specular": 0.1, "specularNoisy": 0.2,
               "patches": 4}
    ratios = {os.path.abspath(shipped): 0.8, os.path.abspath(os.path.join(follow.checkpointDir,
                                                                          denoiser.WEIGHTS_NAME)): 0.6}
    monkeypatch.setattr(denoiser, "validate_weights",
                        lambda w, d, exposures=None: figures | {"relMSERatio": ratios[os.path.abspath(w)]})
    record_path = weights_dir / "tiny.training.json"
    record_path.write_text(json.dumps(json.load(open(record_path)) | {"trainingFamilies": ["earlier"]}))
    entry = ship.ship(follow.checkpointDir, follow.outputDir, "tiny", weights_dir=str(weights_dir))
    assert entry["shipped"] and entry["improvement"] == pytest.approx(0.25)
    # started from the shipped weights: it has seen their families too
    assert json.load(open(record_path))["trainingFamilies"] == ["earlier", "frame0", "frame1", "frame2"]
    assert files.file_digest(shipped) == files.file_digest(os.path.join(follow.checkpointDir,
                                                                              denoiser.WEIGHTS_NAME))
    record = json.load(open(weights_dir / "tiny.training.json"))
    # each network: 9 steps of the first run, then 9 of this one
    assert record["perNetwork"]["diffuse"]["steps"] == record["perNetwork"]["specular"]["steps"] == 18
    assert record["fromRun"] == follow.checkpointDir
    # a worse one (the first run again, in another folder) is recorded and leaves them alone
    ratios[os.path.abspath(shipped)] = 0.6
    copy = str(tmp_path / "run-copy")
    shutil.copytree(run, copy)
    ratios[os.path.abspath(os.path.join(copy, denoiser.WEIGHTS_NAME))] = 0.9
    entry = ship.ship(copy, follow.outputDir, "tiny", weights_dir=str(weights_dir))
    assert not entry["shipped"] and entry["improvement"] == pytest.approx(-0.5)
    assert files.file_digest(shipped) == files.file_digest(os.path.join(follow.checkpointDir,
                                                                              denoiser.WEIGHTS_NAME))
    assert json.load(open(weights_dir / "tiny.training.json"))["perNetwork"]["diffuse"]["steps"] == 18


def test_a_lower_ratio_with_ruined_patches_is_not_shipped(trained_run, tmp_path, monkeypatch):
    # the geometric mean falls, the mean relMSE doubles (a few patches' fireflies let through): refused,
    # and the record says why; within the tolerance it ships
    weights_dir, shipped, follow = ship_then_train_from_the_shipped(trained_run, tmp_path)
    candidate = os.path.abspath(os.path.join(follow.checkpointDir, denoiser.WEIGHTS_NAME))
    figures = {"diffuse": 0.1, "diffuseNoisy": 0.2, "specular": 0.1, "specularNoisy": 0.2, "patches": 4}
    values = {os.path.abspath(shipped): {"relMSERatio": 0.196, "relMSE": 6.5},
              candidate: {"relMSERatio": 0.192, "relMSE": 13.1}}
    monkeypatch.setattr(denoiser, "validate_weights",
                        lambda w, d, exposures=None: figures | values[os.path.abspath(w)])
    before = files.file_digest(shipped)
    entry = ship.ship(follow.checkpointDir, follow.outputDir, "tiny", weights_dir=str(weights_dir))
    assert not entry["shipped"] and entry["refusedBy"] == "relMSE (mean)" and entry["improvement"] > 0
    assert files.file_digest(shipped) == before
    assert json.load(open(weights_dir / "tiny.training.json"))["runs"][-1]["refusedBy"] == "relMSE (mean)"
    values[candidate]["relMSE"] = 6.5 * (1 + ship.MEAN_TOLERANCE) * 0.99
    entry = ship.ship(follow.checkpointDir, follow.outputDir, "tiny", weights_dir=str(weights_dir))
    assert entry["shipped"] and entry["refusedBy"] is None
    assert files.file_digest(shipped) == files.file_digest(candidate)


def test_a_run_without_weights_is_refused_in_one_line(tmp_path):
    with pytest.raises(ship.ShipError, match=r"run/model.weights.h5: no weights yet"):
        ship.ship(str(tmp_path / "run"), str(tmp_path), "tiny", weights_dir=str(tmp_path))


def test_power_law_trend_recovers_a_power_law_from_the_later_points():
    from reports import plot_training

    points = [(s, 3.0 * s ** -0.4) for s in (500, 1000, 1500, 2000, 2500, 3000)]
    points[0] = (500, 10.0)   # the early, steeper part is left out (the last half only)
    b, a = plot_training.power_law_trend(points)
    assert b == pytest.approx(-0.4) and a == pytest.approx(3.0)
    assert plot_training.power_law_trend(points[:2]) is None


def test_a_damaged_training_record_is_one_error_naming_it(tmp_path):
    path = tmp_path / "training.json"
    for text, message in (("[]", "not a JSON object"), ('{"steps": 3}', r"not as written \(no patches, seconds\)"),
                          ('{"steps":', "not JSON"), ("", "not JSON")):
        path.write_text(text)
        with pytest.raises(ship.KpcnError, match=f"training.json: {message}"):
            ship._load_json(str(path), ("steps", "patches", "seconds"))
    path.write_bytes(b"\xff\xfe")   # bytes that are not text
    with pytest.raises(ship.KpcnError, match="training.json: not JSON"):
        ship._load_json(str(path))
    (tmp_path / "training.training.json").write_text("[1]")   # records of another shape: no families known,
    (tmp_path / "dataset.json").write_text("[1]")             # not a traceback
    config = ship.Config.defaults(inputDir=str(tmp_path / "input"))
    assert ship.training_families(config, str(tmp_path / "training.weights.h5")) is None


def test_a_ship_killed_while_writing_leaves_no_weights_without_their_config(trained_run, tmp_path, monkeypatch):
    weights_dir = tmp_path / "weights"
    weights_dir.mkdir()

    def killed(self, path):
        raise KeyboardInterrupt("killed while the config is written")

    monkeypatch.setattr(ship.Config, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        ship.ship(trained_run.checkpointDir, trained_run.outputDir, "tiny", weights_dir=str(weights_dir))
    assert os.listdir(weights_dir) == []   # neither file, and no temporary one
