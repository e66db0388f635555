r"""Ship a training run's weights only when they validate better than the shipped ones.

    python -m reports.ship --checkpointDir=runs/kpcn3 --validationDir=data/val_records2 --name=kpcn \
        [--note="what this run was"] [--dryRun]

Both the run's exported weights (RUN/model.weights.h5, written whenever a training call stops) and
the shipped ones (weights/NAME.weights.h5, when there are any) are validated on the same records
(kpcnlib.validation.validate), every patch at each stop of --validationExposures (default -4, 0 and +4:
seen 1/16, 1 and 16 times brighter, scored after scaling back; issue 26). The figure that decides is
"relMSERatio": the geometric mean over the validation patches and stops of the denoised relMSE over
the noisy relMSE, which neither a few bright patches
(they decide an L1 or a mean relMSE) nor a few dark ones (a tenfold swing of the mean relMSE between
passes) decide. The run's weights replace the shipped ones when that figure is lower and their mean
relMSE is at most MEAN_TOLERANCE above the shipped weights' (--meanTolerance): the geometric mean
cannot see a few ruined patches, and a run that lowered it 2% while leaving fireflies of 10,000 in
patches the shipped weights clean (a mean of 13.1 against 6.5) was shipped once and taken back
(docs/experiments/findings.md). Either way
the run is recorded in weights/NAME.training.json under "runs" (one entry per run folder and step
count): its steps, seconds, records, both validations, the relative improvement and whether it was
shipped. The top level of that file describes the shipped weights: the run's training.json, its
validation, and "perNetwork", the steps and seconds each network has been trained in all.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import sys

if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import denoiser  # noqa: E402
import utilities  # noqa: E402
from initialize import Command, Config  # noqa: E402
from kpcnlib import files  # noqa: E402
from kpcnlib.errors import KpcnError  # noqa: E402
from kpcnlib.files import atomic_output, write_text_atomic  # noqa: E402
from initialize import cpu_description  # noqa: E402


WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "weights")
VALIDATION_KEYS = ("relMSERatio", "relMSE", "diffuse", "diffuseNoisy", "specular", "specularNoisy", "patches")


class ShipError(KpcnError, ValueError):
    """A run that cannot be shipped (no weights yet, no training record)."""


def _load_json(path: str, required: tuple[str, ...] = ()) -> dict:
    """A JSON object with the `required` keys (files.read_json); a KpcnError naming the file otherwise."""
    if not os.path.exists(path):
        raise ShipError(f"{path}: missing (has the run stopped once?)")
    value = files.read_json(path)
    missing = [key for key in required if key not in value]
    if missing:
        raise ShipError(f"{path}: not as written (no {', '.join(missing)})")
    return value


def family_of(scene: str) -> str:
    """The family of a frame's scene name: 'cornell_0100' -> 'cornell', 'tabletop_0000' -> 'tabletop'."""
    return scene.rsplit("_", 1)[0]


def record_families(config: Config) -> list[str] | None:
    """The scene families of the frames a run's training records were made from (the sidecar of
    config.outputDir, format §7), else of the dataset.json beside config.inputDir's parent; None
    when neither is on this machine."""
    try:
        sidecar = utilities.load_sidecar(config.outputDir, config.dataName, config)
        names = [f["noisy"] for shard in sidecar["shards"] for f in shard["frames"]]
        return sorted({family_of(os.path.basename(n).rsplit("_", 1)[0]) for n in names})
    except (KpcnError, OSError, KeyError, ValueError):
        pass
    path = os.path.join(os.path.dirname(os.path.normpath(config.inputDir)), "dataset.json")
    try:
        with open(path) as f:
            families = json.load(f)["families"]
    except (OSError, ValueError, KeyError, TypeError):   # a missing, damaged or other-shaped file
        return None
    return sorted(os.path.splitext(os.path.basename(f))[0] for f in families)


def training_families(config: Config, weights: str | None = None) -> list[str] | None:
    """The scene families a model was trained on: its weights record's "trainingFamilies"
    (<name>.training.json beside the weights, written by ship), else record_families(config)."""
    if weights:
        try:
            with open(denoiser.weights_stem(weights) + ".training.json") as f:
                return sorted(json.load(f)["trainingFamilies"])
        except (OSError, ValueError, KeyError, TypeError):   # a missing, damaged or other-shaped file
            pass
    return record_families(config)


MEAN_TOLERANCE = 0.25   # the candidate's mean relMSE may exceed the shipped weights' by this fraction


def ship(run: str, validation_dir: str, name: str = "kpcn", note: str = "", dry_run: bool = False,
         weights_dir: str = WEIGHTS_DIR, cpu: str = "", exposures: str = "-4,0,4",
         mean_tolerance: float = MEAN_TOLERANCE) -> dict:
    """Validate RUN's weights against weights_dir/NAME's, copy them there when better; returns the
    run's entry of NAME.training.json (with "shipped": True or False). exposures: the stops every
    validation patch is seen at (--validationExposures; issue 26: weights must hold at every
    brightness, not only as rendered)."""
    candidate = os.path.join(run, denoiser.WEIGHTS_NAME)
    if not os.path.exists(candidate):
        raise ShipError(f"{candidate}: no weights yet (a training call writes them when it stops)")
    summary = _load_json(os.path.join(run, "training.json"), ("steps", "patches", "seconds"))
    run_config = Config.load(os.path.join(run, "config.json"))
    shipped = os.path.join(weights_dir, f"{name}.weights.h5")
    record_path = os.path.join(weights_dir, f"{name}.training.json")
    record = _load_json(record_path, ("runs",)) if os.path.exists(record_path) else {"runs": []}

    digest = files.file_digest(candidate)
    for earlier_entry in record["runs"]:
        if earlier_entry.get("sha256") == digest and earlier_entry.get("shipped") and os.path.exists(shipped) \
                and files.file_digest(shipped) == digest:
            return earlier_entry | {"alreadyShipped": True}   # these very weights are the shipped ones

    validation = {"run": _figures(denoiser.validate_weights(candidate, validation_dir, exposures=exposures))}
    if os.path.exists(shipped):
        validation["shipped"] = _figures(denoiser.validate_weights(shipped, validation_dir, exposures=exposures))
    before = validation.get("shipped", {}).get("relMSERatio")
    mean_before = validation.get("shipped", {}).get("relMSE")
    ratio_better = before is None or validation["run"]["relMSERatio"] < before
    # the tail the geometric mean cannot see: a few patches ruined raise the mean relMSE
    mean_held = mean_before is None or validation["run"]["relMSE"] <= (1 + mean_tolerance) * mean_before
    better = ratio_better and mean_held

    # Steps of each network before this run: those of the weights it started from (the shipped
    # ones, when it was started from them; --initNetworks names which), kept from the run's first entry.
    earlier = [r for r in record["runs"] if r.get("folder") == run]
    if earlier and "perNetworkBefore" in earlier[0]:
        per_network_before = earlier[0]["perNetworkBefore"]
    elif run_config.initWeights and os.path.abspath(run_config.initWeights) == os.path.abspath(shipped):
        inherited = ("diffuse", "specular") if run_config.initNetworks == "both" else (run_config.initNetworks,)
        per_network_before = {k: v for k, v in record.get("perNetwork", {}).items() if k in inherited}
    else:
        per_network_before = {}
    entry = {
        "folder": run, "steps": summary["steps"], "patches": summary["patches"], "seconds": summary["seconds"],
        "complete": summary.get("complete", False), "phase": summary.get("phase"),
        "records": run_config.outputDir, "validationDir": validation_dir, "validationExposures": exposures,
        "initWeights": run_config.initWeights, "learningRate": run_config.learningRate,
        "fineTuneLearningRate": run_config.fineTuneLearningRate, "model": run_config.model,
        "validation": validation,
        "improvement": None if before is None else 1 - validation["run"]["relMSERatio"] / before,
        "shipped": bool(better and not dry_run),
        "refusedBy": None if better else ("relMSERatio" if not ratio_better else "relMSE (mean)"),
        "sha256": digest, "date": datetime.date.today().isoformat(),
        "cpu": cpu, "note": note, "perNetworkBefore": per_network_before,
    }
    if dry_run:
        return entry
    record["runs"] = [r for r in record["runs"] if not (r.get("folder") == run and r.get("steps") == entry["steps"])]
    record["runs"].append(entry)
    if better:
        # both written complete first, then renamed one after the other: a kill while the weights copy
        # leaves the old pair, never new weights beside the old config (of another architecture, maybe)
        with atomic_output(denoiser.config_path_for_weights(shipped), ".tmp.json") as config_tmp, \
                atomic_output(shipped, ".tmp.weights.h5") as tmp:
            shutil.copyfile(candidate, tmp)
            run_config.save(config_tmp)
        top = {k: v for k, v in summary.items() if k != "weights"}
        top["weights"] = os.path.relpath(shipped, os.path.dirname(weights_dir))
        top["fromRun"] = run
        # the families these weights have seen: the run's records', and those of the weights it started from
        inherited = record.get("trainingFamilies", []) if per_network_before else []
        families = record_families(run_config)
        if families is not None:
            top["trainingFamilies"] = sorted(set(families) | set(inherited))
        top["validation"] = validation["run"] | {"validationDir": validation_dir}
        per_network = {}
        for network in ("diffuse", "specular"):
            base = per_network_before.get(network, {"steps": 0, "patches": 0, "seconds": 0.0})
            per_network[network] = {k: base.get(k, 0) + summary[k] for k in ("steps", "patches", "seconds")}
        record = top | {"runs": record["runs"], "perNetwork": per_network}
    write_text_atomic(record_path, json.dumps(record, indent=2) + "\n")
    return entry


def _figures(values: dict) -> dict:
    return {k: values[k] for k in VALIDATION_KEYS + ("relMSERatioByStop",) if k in values}


COMMAND = Command("python -m reports.ship", __doc__)
COMMAND.flag("string", "checkpointDir", None, "The run folder (its model.weights.h5, training.json, config.json).")
COMMAND.flag("string", "validationDir", "data/val_records2", "Validation records both are measured on.")
COMMAND.flag("string", "name", "kpcn", "weights/NAME.weights.h5 (kpcn, dpcn).")
COMMAND.flag("string", "note", "", "A sentence about the run, kept in its entry.")
COMMAND.flag("boolean", "dryRun", False, "Validate and print, change nothing.")
COMMAND.flag("float", "meanTolerance", MEAN_TOLERANCE, "The run's mean validation relMSE may exceed the "
             "shipped weights' by at most this fraction (the ruined patches the geometric mean cannot see).",
             lower_bound=0.0)
COMMAND.flag("string", "validationExposures", "-4,0,4", "Stops every validation patch is seen at, both weights "
             "alike (the geometric mean over patches and stops decides).")


def main(command: Command, arguments: list[str]) -> int:
    if not command.checkpointDir:
        raise ShipError("--checkpointDir=RUN_FOLDER is needed")
    entry = ship(command.checkpointDir, command.validationDir, command.name, command.note, command.dryRun,
                 cpu=cpu_description(), exposures=command.validationExposures, mean_tolerance=command.meanTolerance)
    run, before = entry["validation"]["run"], entry["validation"].get("shipped")
    line = f"{command.checkpointDir} at step {entry['steps']}: relMSE ratio to noisy {run['relMSERatio']:.4f}"
    if before:
        line += f" against the shipped {before['relMSERatio']:.4f} ({100 * entry['improvement']:+.1f}%)"
    if entry.get("alreadyShipped"):
        line += " (these weights are the shipped ones already)"
    if entry.get("refusedBy") == "relMSE (mean)":
        line += (f"; its mean relMSE {run['relMSE']:.4g} is above the shipped {before['relMSE']:.4g} by more "
                 f"than {100 * command.meanTolerance:.0f}% (ruined patches)")
    print(line + ("; shipped to weights/" if entry["shipped"] else "; not shipped")
          + (f"{command.name}.weights.h5" if entry["shipped"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
