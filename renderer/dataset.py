r"""Render a dataset of randomized scene variants as noisy/reference buffer-file pairs.

    python -m renderer dataset --outputDir=data/train --families=cornell,studio,caustics,textured,clutter \
        --variants=20 --spp=4,16,64 --referenceSpp=1024 --width=256 --height=256 [--shard=0 --numShards=2]

Layout (what `utilities.GenerateTrainingData` reads as inputDir / gtDir):

    <outputDir>/input/<family>_<variant>_<spp>spp.exr   noisy renders, one per spp
    <outputDir>/gt/<family>_<variant>.exr               the reference of that variant
    <outputDir>/dataset.json                            the settings (a resumed run must match)

A noisy file's reference is the file of the same name in gt/, else the name without the
`_<spp>spp` suffix (utilities.reference_for). Every file is written atomically, so an interrupted
run leaves only complete files; running the same command again skips them and renders the rest.
Jobs are dealt round-robin to `--numShards` processes or machines by `--shard`.
Seeds: noisy render stream_seed(family, variant, "noisy", spp), reference
stream_seed(family, variant, "reference"): no two renders share random streams.
"""

from __future__ import annotations

import json
import os
import time

from tqdm import tqdm

import utilities
from initialize import Command, UsageError
from renderer import render, scenes
from utilities import write_text_atomic

# Its own flag set: these names (outputDir, width, ...) mean other things in initialize.py.
COMMAND = Command("python -m renderer dataset", __doc__)
COMMAND.flag("string", "outputDir", "data/train", "Dataset folder (input/, gt/ and dataset.json go there).")
COMMAND.flag("list", "families", ["cornell", "studio", "caustics", "textured", "clutter"],
             "Built-in scene families (renderer/scenes.py FAMILIES) or Mitsuba XML files.")
COMMAND.flag("integer", "variants", 10, "Randomized variants per family.")
COMMAND.flag("integer", "firstVariant", 0, "Index of the first variant (a test set uses other indices).")
COMMAND.flag("list", "spp", ["4", "16", "64"], "Sample counts of the noisy renders.")
COMMAND.flag("integer", "passes", 4, "Variance passes of the noisy renders (must divide every spp; "
             "renders with fewer spp use per-sample moments).")
COMMAND.flag("integer", "referenceSpp", 1024, "Samples per pixel of the reference.")
COMMAND.flag("integer", "width", 256, "Image width.")
COMMAND.flag("integer", "height", 256, "Image height.")
COMMAND.flag("integer", "shard", 0, "This process's shard, in [0, numShards).")
COMMAND.flag("integer", "numShards", 1, "Number of processes or machines sharing the jobs.")
COMMAND.flag("string", "assetsDir", None, "Assets folder for the families (default: the repository's "
             "assets/); recorded in dataset.json, and a dataset refuses renders of other assets.")

SETTINGS_FILE = "dataset.json"


def jobs(families, variants, first_variant, spp_list):
    """Every render of the dataset, in a fixed order: (family, variant, spp or None=reference)."""
    out = []
    for family in families:
        for variant in range(first_variant, first_variant + variants):
            out.append((family, variant, None))
            out += [(family, variant, spp) for spp in spp_list]
    return out


def job_path(output_dir: str, family: str, variant: int, spp: int | None) -> str:
    stem = f"{os.path.splitext(os.path.basename(family))[0]}_{variant:04d}"
    if spp is None:
        return os.path.join(output_dir, "gt", stem + ".exr")
    return os.path.join(output_dir, "input", f"{stem}_{spp}spp.exr")


def check_settings(output_dir: str, settings: dict) -> None:
    """Write the dataset's settings, or refuse to add to a dataset made with other settings."""
    path = os.path.join(output_dir, SETTINGS_FILE)
    if os.path.exists(path):
        try:
            with open(path) as f:
                existing = json.load(f)
        except (OSError, ValueError) as e:
            raise render.RenderError(f"{path}: unreadable dataset settings ({e})") from e
        keys = ("width", "height", "referenceSpp", "passes", "renderer", "assets")
        different = {k: (existing.get(k), settings[k]) for k in keys if existing.get(k) != settings[k]}
        if different:
            raise render.RenderError(f"{path}: this dataset was made with other settings "
                                     f"(existing, requested): {different}; use another --outputDir")
        merged = dict(existing)
        merged["families"] = sorted(set(existing.get("families", [])) | set(settings["families"]))
        merged["spp"] = sorted(set(existing.get("spp", [])) | set(settings["spp"]))
        settings = merged
    write_text_atomic(path, json.dumps(settings, indent=2, sort_keys=True) + "\n")


def render_job(family, variant, spp, scene_cache, settings, assets_dir):
    """Render one job: (layers, header attributes, seconds)."""
    key = (family, variant)
    if key not in scene_cache:
        scene_cache.clear()
        scene_cache[key] = scenes.load(family, variant=variant, assets_dir=assets_dir)
    scene, camera, label = scene_cache[key]
    if spp is None:
        spp, passes, seed = settings["referenceSpp"], settings["passes"], render.stream_seed(family, variant, "reference")
    else:
        passes, seed = settings["passes"], render.stream_seed(family, variant, "noisy", spp)
    method = "passes" if spp % passes == 0 and spp >= passes else "moments"
    start = time.perf_counter()
    layers = render.render_layers(scene, camera, settings["width"], settings["height"], spp, passes, seed, method)
    seconds = time.perf_counter() - start
    attributes = render.header_attributes(spp, passes, seed, label, method, seconds,
                                          scenes.assets_identity(family, assets_dir))
    return layers, attributes, seconds


def make_dataset(output_dir, families, variants, first_variant, spp_list, passes, reference_spp,
                 width, height, shard=0, num_shards=1, assets_dir=None, progress=True) -> dict:
    """Render this shard's missing files. Returns {"rendered", "skipped", "seconds"}."""
    if not 0 <= shard < num_shards:
        raise render.RenderError(f"--shard must be in [0, --numShards) (got {shard} of {num_shards})")
    if variants < 1 or any(s < 1 for s in spp_list) or reference_spp < 1:
        raise render.RenderError("--variants, --spp and --referenceSpp must be at least 1")
    render.mitsuba()
    for family in families:
        if family not in scenes.FAMILIES and not os.path.isfile(family):
            raise render.RenderError(f"unknown scene '{family}': give a Mitsuba 3 XML file or one of "
                                     f"{', '.join(scenes.FAMILIES)}")
    settings = {"width": width, "height": height, "referenceSpp": reference_spp, "passes": passes,
                "assets": scenes.Assets(assets_dir).identity,
                "families": list(families), "spp": sorted(spp_list),
                "renderer": render.renderer_name()}
    utilities.make_folder(output_dir)
    check_settings(output_dir, settings)

    mine = [j for i, j in enumerate(jobs(families, variants, first_variant, spp_list)) if i % num_shards == shard]
    todo = [j for j in mine if not os.path.exists(job_path(output_dir, *j))]
    cache = {}
    total_seconds = 0.0
    bar = tqdm(todo, desc=f"rendering (shard {shard}/{num_shards})", unit="render", disable=not progress)
    for family, variant, spp in bar:
        bar.set_postfix_str(f"{family}/{variant} {'reference' if spp is None else f'{spp} spp'}")
        layers, attributes, seconds = render_job(family, variant, spp, cache, settings, assets_dir)
        utilities.write_buffers(job_path(output_dir, family, variant, spp), layers, attributes)
        total_seconds += seconds
    return {"rendered": len(todo), "skipped": len(mine) - len(todo), "seconds": total_seconds}


def main(command: Command, arguments: list[str]) -> int:
    f = command
    try:
        spp_list = [int(s) for s in f.spp]
    except ValueError as e:
        raise UsageError(f"--spp must be a comma-separated list of integers (got {','.join(f.spp)})") from e
    summary = make_dataset(f.outputDir, f.families, f.variants, f.firstVariant, spp_list, f.passes,
                           f.referenceSpp, f.width, f.height, f.shard, f.numShards, f.assetsDir)
    print(f"{f.outputDir}: rendered {summary['rendered']} files in {summary['seconds']:.0f} s, "
          f"skipped {summary['skipped']} already there")
    return 0
