r"""Render a dataset of randomized scene variants as noisy/reference buffer-file pairs.

    python -m renderer dataset --outputDir=data/train --families=cornell,studio,caustics,textured,clutter \
        --variants=20 --spp=4,16,64 --referenceSpp=1024 --width=256 --height=256 [--shard=0 --numShards=2]

Layout (what `utilities.GenerateTrainingData` reads as inputDir / gtDir):

    <outputDir>/input/<family>_<variant:04d>_<spp>spp.exr   noisy renders, one per spp
    <outputDir>/gt/<family>_<variant:04d>.exr               the reference of that variant
    <outputDir>/dataset.json                            the settings (a resumed run must match)
    <outputDir>/scenes/random_<variant:04d>.xml         the `random` family's scenes (Mitsuba XML),
    <outputDir>/scenes/textures/                        with the bitmaps they draw

The `random` family (renderer/random_scenes.py) draws every variant anew from (variant,
--sceneSeed) and writes it as XML before its first render; its renders are made from that file,
which `python -m renderer render --scene=<outputDir>/scenes/random_<variant>.xml` renders again
(with a noisy file's kpcn.seed, kpcn.spp and kpcn.passes: the same image). A resumed run keeps the
files it finds; the XML files name the assets relative to their folder, and a run on a dataset folder
moved or copied to another depth re-points that one path (random_scenes.repoint_assets).

A noisy file's reference is the file of the same name in gt/, else the name without the
`_<spp>spp` suffix (utilities.reference_for). Every file is written atomically, so an interrupted
run leaves only complete files; running the same command again skips them and renders the rest.
Variants are dealt round-robin to `--numShards` processes or machines by `--shard`.
Seeds: noisy render stream_seed(stem, variant, "noisy", spp), reference
stream_seed(stem, variant, "reference"), stem the family's name or the XML file's name without
folder and .xml (scene_stem; before 2026-12-16 an XML scene's seeds came from its path as given):
no two renders share random streams.

Exposure (`--exposure=auto`, the default): a variant's reference decides one factor for all its
renders, the power of two nearest to EXPOSURE_TARGET / (the 90th percentile of the reference's
luminance), within 2^-8..2^8. Light transport is linear in the emitters, so scaling default,
diffuse and specular by s (their variances by s^2) is the render of the scene with every emitter
s times brighter; a power of two scales floats exactly. The rule keeps a frame from being mostly
clipped at exposure 1 (at most about 10% of its pixels above 0.8) or mostly black. The factor is
in every file's `kpcn.exposure` attribute.
"""

from __future__ import annotations

import json
import os
import time

from tqdm import tqdm

from initialize import Command, UsageError
from kpcnlib import exr
# The exposure rule lives beside its inverse in kpcnlib/exposure.py (evaluation applies it too).
from kpcnlib.exposure import expose, exposure_for
from kpcnlib.files import make_folder, read_json, write_text_atomic
from renderer import render, scenes

# Its own flag set: these names (outputDir, width, ...) mean other things in initialize.py.
COMMAND = Command("python -m renderer dataset", __doc__, tensorflow=False)
COMMAND.flag("string", "outputDir", "data/train", "Dataset folder (input/, gt/ and dataset.json go there).")
COMMAND.flag("list", "families", ["cornell", "studio", "caustics", "textured", "clutter"],
             "Built-in scene families (renderer/scenes.py FAMILIES) or Mitsuba XML files.")
COMMAND.flag("integer", "variants", 10, "Randomized variants per family.")
COMMAND.flag("integer", "firstVariant", 0, "Index of the first variant (a test set uses other indices).")
COMMAND.flag("list", "spp", ["4", "16", "64"], "Sample counts of the noisy renders.")
COMMAND.flag("integer", "passes", 4, "Variance passes of the noisy renders (where they do not divide an spp, "
             "per-sample moments; 0: the renderer's rule, as `render` without --passes: up to 4 passes of as "
             "equal sizes as spp allows, one render at 1 spp; with --halfBuffers, 2 spp and every multiple "
             "of 4 get half buffers).")
COMMAND.flag("list", "referenceSpp", ["1024"], "Samples per pixel of the references: N for every family, "
             "then family=N pairs for families that need more (e.g. 1024,caustics=8192; measure with "
             "python -m reports.convergence).")
COMMAND.flag("integer", "width", 256, "Image width.", lower_bound=1)
COMMAND.flag("integer", "height", 256, "Image height.", lower_bound=1)
COMMAND.flag("integer", "shard", 0, "This process's shard, in [0, numShards).")
COMMAND.flag("integer", "numShards", 1, "Number of processes or machines sharing the jobs.")
COMMAND.flag("string", "assetsDir", None, "Assets folder for the families (default: the repository's "
             "assets/); recorded in dataset.json, and a dataset refuses renders of other assets.")

COMMAND.flag("enum", "exposure", "auto", ["auto", "none"], "Scale each variant's radiance by a power of two "
             "chosen from its reference (auto, see above) or leave it as rendered (none).")
COMMAND.flag("boolean", "halfBuffers", False, "Also write the half buffers (format §1) into the noisy renders "
             "whose --passes split in two (for NFOR, baselines/nfor.py); not into references.")
COMMAND.flag("integer", "sceneSeed", 0, "Seed of the random family's scenes: variant V of seed S is one "
             "scene (recorded in dataset.json; other families ignore it).")
COMMAND.flag("float", "gapRooms", 0.0, "The random family's share of room settings lit only through a gap (a door "
             "ajar, a window, a skylight; renderer/random_scenes.py), drawn from a stream of its own: 0 (the "
             "datasets so far) draws every variant as before, others change only the rooms chosen. Recorded in "
             "dataset.json.", lower_bound=0.0, upper_bound=1.0)

SETTINGS_FILE = "dataset.json"
def jobs(families, variants, first_variant, spp_list):
    """Every render of the dataset, in a fixed order: (family, variant, spp or None=reference)."""
    out = []
    for family in families:
        for variant in range(first_variant, first_variant + variants):
            out.append((family, variant, None))
            out += [(family, variant, spp) for spp in spp_list]
    return out


def parse_reference_spp(values: list[str]) -> dict[str, int]:
    """--referenceSpp's list: "N" for every family ("*"), then "family=N" pairs."""
    counts = {}
    try:
        for value in values:
            family, _, count = value.rpartition("=")
            counts[family or "*"] = int(count)
    except ValueError as e:
        raise UsageError(f"--referenceSpp must be N or family=N entries (got {','.join(values)})") from e
    if "*" not in counts:
        raise UsageError("--referenceSpp needs a count for every family first (e.g. 1024,caustics=8192)")
    return counts


def reference_spp_of(setting, family: str) -> int:
    """The reference spp of a family from the dataset setting (a number, or family -> number with "*")."""
    if isinstance(setting, int):
        return setting
    return setting.get(scene_stem(family), setting["*"])


def shard_jobs(all_jobs, shard: int, num_shards: int):
    """The jobs of one shard, dealt round-robin by variant: a variant's noisy renders take their
    exposure from its reference, so one shard renders them all, the reference first."""
    variants = {key: i for i, key in enumerate(dict.fromkeys(job[:2] for job in all_jobs))}
    return [job for job in all_jobs if variants[job[:2]] % num_shards == shard]


def scene_path(output_dir: str, family: str, variant: int) -> str:
    """The XML file of a `random` variant: <outputDir>/scenes/random_<variant:04d>.xml."""
    return os.path.join(output_dir, "scenes", f"{scene_stem(family)}_{variant:04d}.xml")


def scene_stem(family: str) -> str:
    """The name a family's files carry and its seeds are drawn from: a family's name, or an XML file's
    name without its folder and .xml (so a scene renders alike wherever the repository or the file lies)."""
    return os.path.splitext(os.path.basename(family))[0]


def job_path(output_dir: str, family: str, variant: int, spp: int | None) -> str:
    stem = f"{scene_stem(family)}_{variant:04d}"
    if spp is None:
        return os.path.join(output_dir, "gt", stem + ".exr")
    return os.path.join(output_dir, "input", f"{stem}_{spp}spp.exr")


def read_settings(output_dir: str, required: tuple[str, ...] = ()) -> dict:
    """The settings a dataset folder was rendered with (its dataset.json); RenderError naming the
    file when it is missing, unreadable, not an object or lacks one of `required`."""
    path = os.path.join(output_dir, SETTINGS_FILE)
    if not os.path.exists(path):
        raise render.RenderError(f"{path}: no such file (not a dataset folder of `python -m renderer dataset`)")
    settings = read_json(path)
    missing = [key for key in required if key not in settings]
    if missing:
        raise render.RenderError(f"{path}: dataset settings without {', '.join(missing)}")
    return settings


# the settings a render must share with the dataset it is added to, and what a dataset made before
# a key existed was made with: left as rendered (before the exposure rule), the random family's one
# seed, no rooms lit through a gap
SHARED_SETTINGS = ("width", "height", "referenceSpp", "passes", "renderer", "assets", "exposure", "sceneSeed",
                   "gapRooms")
SETTINGS_BEFORE = {"exposure": "none", "sceneSeed": 0, "gapRooms": 0.0}


def different_settings(existing: dict, requested: dict, keys=SHARED_SETTINGS) -> dict:
    """{key: (existing, requested)} for each of `keys` whose value in a dataset's settings differs
    from the one requested (a key the dataset predates: its SETTINGS_BEFORE value)."""
    existing = SETTINGS_BEFORE | existing
    requested = {k: requested.get(k, SETTINGS_BEFORE.get(k)) for k in keys}
    return {k: (existing.get(k), requested[k]) for k in keys if existing.get(k) != requested[k]}


def check_settings(output_dir: str, settings: dict) -> None:
    """Write the dataset's settings, or refuse to add to a dataset made with other settings."""
    path = os.path.join(output_dir, SETTINGS_FILE)
    if os.path.exists(path):
        existing = read_settings(output_dir)
        different = different_settings(existing, settings)
        if different:
            raise render.RenderError(f"{path}: this dataset was made with other settings "
                                     f"(existing, requested): {different}; use another --outputDir")
        merged = SETTINGS_BEFORE | existing
        merged["families"] = sorted(set(existing.get("families", [])) | set(settings["families"]))
        merged["spp"] = sorted(set(existing.get("spp", [])) | set(settings["spp"]))
        settings = merged
    write_text_atomic(path, json.dumps(settings, indent=2, sort_keys=True) + "\n")


def variance_method(spp: int, passes: int) -> str:
    """The renderer's --varianceMethod for a render of `spp` samples: "passes" where `passes` divides
    spp or is 0 (render.AUTO: the renderer's own split, one render with the spatial estimate at
    1 spp), "moments" (one render, per-sample moments) otherwise."""
    return "passes" if passes == render.AUTO or (spp % passes == 0 and spp >= passes) else "moments"


def load_scene(family, variant, settings, assets_dir, output_dir=None):
    """(scene, camera, label) of a dataset's variant: the `random` family's from its XML in the
    dataset folder (drawn and written there first), the others' from their family or file."""
    if family != scenes.random_scenes.FAMILY:
        return scenes.load(family, variant=variant, assets_dir=assets_dir)
    if output_dir is None:
        raise render.RenderError("the random family's renders need the dataset folder for their XML")
    return scenes.load(family, variant=variant, assets_dir=assets_dir,
                       scene_path=scene_path(output_dir, family, variant), seed=settings.get("sceneSeed", 0),
                       gap_rooms=settings.get("gapRooms", 0.0))


def render_job(family, variant, spp, scene_cache, settings, assets_dir, output_dir=None):
    """Render one job: (layers, header attributes, seconds). With settings["exposure"] 'auto' a
    reference sets the variant's exposure and a noisy render takes it from the reference's file
    in output_dir (rendered first: jobs() puts it before its noisy renders)."""
    key = (family, variant)
    if key not in scene_cache:
        scene_cache.clear()
        scene_cache[key] = load_scene(family, variant, settings, assets_dir, output_dir)
    scene, camera, label = scene_cache[key]
    is_reference = spp is None
    if spp is None:
        spp, passes, seed = (reference_spp_of(settings["referenceSpp"], family), settings["passes"],
                             render.stream_seed(scene_stem(family), variant, "reference"))
    else:
        passes, seed = settings["passes"], render.stream_seed(scene_stem(family), variant, "noisy", spp)
    method = variance_method(spp, passes)
    # the half buffers NFOR needs, for the noisy renders whose passes split in two equal halves
    sizes = render.pass_sizes(spp, passes, method)
    halves = (settings.get("halfBuffers", False) and not is_reference and len(sizes) % 2 == 0
              and len(set(sizes)) == 1)
    start = time.perf_counter()
    layers = render.render_layers(scene, camera, settings["width"], settings["height"], spp, passes, seed, method,
                                  half_buffers=halves)
    seconds = time.perf_counter() - start
    attributes = render.header_attributes(spp, passes, seed, label, method, seconds,
                                          scenes.assets_identity(family, assets_dir))
    if settings.get("exposure", "none") == "auto":
        if is_reference:
            factor = exposure_for(layers["default"])
        else:
            reference = job_path(output_dir, family, variant, None)
            factor = float(exr.read_buffers(reference, ("default",)).attributes.get("kpcn.exposure", 1.0))
        layers = expose(layers, factor)
        attributes["kpcn.exposure"] = factor
    return layers, attributes, seconds


def make_dataset(output_dir, families, variants, first_variant, spp_list, passes, reference_spp,
                 width, height, shard=0, num_shards=1, assets_dir=None, progress=True, exposure="auto",
                 scene_seed=0, half_buffers=False, gap_rooms=0.0) -> dict:
    """Render this shard's missing files. Returns {"rendered", "skipped", "seconds"}."""
    if not 0 <= shard < num_shards:
        raise render.RenderError(f"--shard must be in [0, --numShards) (got {shard} of {num_shards})")
    if isinstance(reference_spp, int):
        reference_spp = {"*": reference_spp}
    if variants < 1 or any(s < 1 for s in spp_list) or min(reference_spp.values()) < 1:
        raise render.RenderError("--variants, --spp and --referenceSpp must be at least 1")
    # before dataset.json is written: a refused value there would make every corrected rerun "other settings"
    if passes != render.AUTO and passes < 2:
        raise render.RenderError(f"--passes must be 0 (the renderer's rule) or at least 2 (got {passes})")
    render.check_size(width, height)
    # one number when every family has it (as datasets made before per-family counts record it)
    reference_spp = reference_spp["*"] if set(reference_spp) == {"*"} else dict(sorted(reference_spp.items()))
    render.mitsuba()
    for family in families:
        if family not in scenes.FAMILIES and not os.path.isfile(family):
            raise render.RenderError(f"unknown scene '{family}': give a Mitsuba 3 XML file or one of "
                                     f"{', '.join(scenes.FAMILIES)}")
    settings = {"width": width, "height": height, "referenceSpp": reference_spp, "passes": passes,
                "assets": scenes.Assets(assets_dir).identity,
                "families": list(families), "spp": sorted(spp_list), "exposure": exposure,
                "renderer": render.renderer_name(), "sceneSeed": int(scene_seed), "halfBuffers": bool(half_buffers),
                "gapRooms": float(gap_rooms)}
    make_folder(output_dir)
    check_settings(output_dir, settings)

    mine = shard_jobs(jobs(families, variants, first_variant, spp_list), shard, num_shards)
    todo = [j for j in mine if not os.path.exists(job_path(output_dir, *j))]
    cache = {}
    total_seconds = 0.0
    bar = tqdm(todo, desc=f"rendering (shard {shard}/{num_shards})", unit="render", disable=not progress)
    for family, variant, spp in bar:
        bar.set_postfix_str(f"{family}/{variant} {'reference' if spp is None else f'{spp} spp'}")
        layers, attributes, seconds = render_job(family, variant, spp, cache, settings, assets_dir, output_dir)
        exr.write_buffers(job_path(output_dir, family, variant, spp), layers, attributes)
        total_seconds += seconds
    return {"rendered": len(todo), "skipped": len(mine) - len(todo), "seconds": total_seconds}


def main(command: Command, arguments: list[str]) -> int:
    f = command
    try:
        spp_list = [int(s) for s in f.spp]
    except ValueError as e:
        raise UsageError(f"--spp must be a comma-separated list of integers (got {','.join(f.spp)})") from e
    summary = make_dataset(f.outputDir, f.families, f.variants, f.firstVariant, spp_list, f.passes,
                           parse_reference_spp(f.referenceSpp), f.width, f.height, f.shard, f.numShards, f.assetsDir,
                           exposure=f.exposure, scene_seed=f.sceneSeed, half_buffers=f.halfBuffers,
                           gap_rooms=f.gapRooms)
    print(f"{f.outputDir}: rendered {summary['rendered']} files in {summary['seconds']:.0f} s, "
          f"skipped {summary['skipped']} already there")
    return 0
