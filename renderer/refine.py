"""More samples for a dataset's references, added to the ones already there.

    python -m renderer refine --outputDir=data/heldout --references=random_1003=8192,hallway_0000=32768

Each named reference (<outputDir>/gt/<name>.exr, rendered by `python -m renderer dataset`) is
rendered again from its own scene with the samples it lacks, M = target - N, from a random stream
of its own (stream_seed(stem, variant, "reference", N): the N samples already there name it,
so a second refinement draws new ones), exposed by the factor the file records (kpcn.exposure:
the noisy renders of the variant were exposed by it too, so it must not change), and combined with
the file as one estimate of N + M samples:

    mean     = (N * old + M * new) / (N + M)                       every layer
    variance = (N^2 * old_var + M^2 * new_var) / (N + M)^2         every <layer>Variance (of a mean)

The file is replaced atomically (an interrupted run leaves the old reference) and its header says
kpcn.spp = N + M, with kpcn.refinements: the earlier counts, e.g. "4096+4096". A large M is rendered
in pieces of at most --chunkSpp samples, the file replaced after each (an interrupted run keeps the
pieces done). A reference that already has the target's samples is skipped, so the command resumes.
"""

from __future__ import annotations

import os
import time

import numpy as np

from initialize import Command, UsageError
from kpcnlib import exr
from kpcnlib.exposure import expose
from renderer import dataset, render, scenes

COMMAND = Command("python -m renderer refine", __doc__, tensorflow=False)
COMMAND.flag("string", "outputDir", "data/heldout", "The dataset folder (its gt/ and dataset.json).")
COMMAND.flag("list", "references", [], "name=target_spp pairs: a reference's file name without .exr and "
             "the samples it should have in all.")
COMMAND.flag("integer", "chunkSpp", 65536, "At most this many samples a piece: a reference is written after each, so "
             "a long refinement interrupted keeps its pieces (each piece's stream named by the samples before it).",
             lower_bound=1)
COMMAND.flag("string", "assetsDir", None, "Assets folder (default: the repository's assets/; the dataset's must match).")


def parse_targets(values: list[str]) -> dict[str, int]:
    targets = {}
    for value in values:
        name, _, count = value.partition("=")
        if not name or not count.isdigit() or int(count) < 1:
            raise UsageError(f"--references: '{value}' is not name=target_spp (e.g. random_1003=8192)")
        targets[name] = int(count)
    if not targets:
        raise UsageError("--references: name=target_spp pairs, e.g. random_1003=8192,hallway_0000=32768")
    return targets


def scene_of(name: str, settings: dict) -> tuple[str, int]:
    """A reference's family (as the dataset was given it: a family name or an XML path) and variant,
    from its file name <stem>_<variant>."""
    stem, _, variant = name.rpartition("_")
    if not variant.isdigit():
        raise UsageError(f"{name}: not a dataset reference name (<scene>_<variant>)")
    for family in settings.get("families", []):
        if dataset.scene_stem(family) == stem:
            return family, int(variant)
    raise UsageError(f"{name}: no family '{stem}' in the dataset's settings ({', '.join(settings.get('families', []))})")


def combine(old: dict[str, np.ndarray], n: int, new: dict[str, np.ndarray], m: int) -> dict[str, np.ndarray]:
    """Two independent estimates of n and m samples as one of n + m: the weighted mean of every layer,
    and of every variance of a mean (a <layer>Variance) (n^2 var_old + m^2 var_new) / (n + m)^2."""
    total = n + m
    out = {}
    for layer, values in old.items():
        a, b = np.asarray(values, np.float64), np.asarray(new[layer], np.float64)
        if layer.endswith("Variance"):
            out[layer] = ((n * n * a + m * m * b) / (total * total)).astype(np.float32)
        else:
            out[layer] = ((n * a + m * b) / total).astype(np.float32)
    return out


def refine(output_dir: str, name: str, target: int, assets_dir: str | None = None,
           chunk: int | None = None) -> dict:
    """Bring <output_dir>/gt/<name>.exr to `target` samples (module docstring), in pieces of at most
    `chunk` samples (None: one piece), the file written after each, so an interrupted run keeps the
    pieces done. Returns {"name", "before", "after", "seconds"} (after == before: nothing to do)."""
    path = os.path.join(output_dir, "gt", f"{name}.exr")
    if not os.path.isfile(path):
        raise UsageError(f"{path}: no such reference")
    settings = dataset.read_settings(output_dir, ("width", "height", "passes", "families"))
    old = exr.read_buffers(path)
    n = int(old.attributes.get("kpcn.spp", 0))
    if n < 1:
        raise UsageError(f"{path}: no kpcn.spp in its header (not a rendered reference)")
    if n >= target:
        return {"name": name, "before": n, "after": n, "seconds": 0.0}
    family, variant = scene_of(name, settings)
    render.mitsuba()
    # samples of another scene (other assets) or renderer would be averaged in without a trace; a
    # dataset that predates a key is taken as made with it
    now = {"assets": scenes.Assets(assets_dir).identity, "renderer": render.renderer_name()}
    different = dataset.different_settings(now | settings, now, keys=tuple(now))
    if different:
        raise UsageError(f"{os.path.join(output_dir, dataset.SETTINGS_FILE)}: the dataset was rendered with "
                         + "; ".join(f"{key} {then}, this refine would use {now[key]}"
                                     + (" (--assetsDir)" if key == "assets" else "")
                                     for key, (then, _) in different.items()))
    scene, camera, _ = dataset.load_scene(family, variant, settings, assets_dir, output_dir)
    factor = float(old.attributes.get("kpcn.exposure", 1.0))
    before, seconds = n, 0.0
    while n < target:
        m = min(target - n, chunk or target)
        # each piece's stream is named by the samples already there, as a second refine's would be
        seed = render.stream_seed(dataset.scene_stem(family), variant, "reference", n)
        method = dataset.variance_method(m, settings["passes"])
        start = time.perf_counter()
        new = render.render_layers(scene, camera, settings["width"], settings["height"], m,
                                   settings["passes"], seed, method)
        piece_seconds = time.perf_counter() - start
        seconds += piece_seconds
        new = expose(new, factor)
        missing = sorted(set(old.layers) - set(new))
        if missing:
            raise UsageError(f"{path}: layers {', '.join(missing)} that a render does not make")
        attributes = dict(old.attributes) | {
            "kpcn.spp": n + m, "kpcn.refinements": str(old.attributes.get("kpcn.refinements", n)) + f"+{m}",
            "kpcn.renderSeconds": float(old.attributes.get("kpcn.renderSeconds", 0.0)) + piece_seconds}
        exr.write_buffers(path, combine(old.layers, n, {k: new[k] for k in old.layers}, m), attributes)
        n += m
        if n < target:
            print(f"{name}: {n} of {target} spp ({seconds:.0f} s so far)", flush=True)
            old = exr.read_buffers(path)   # as written (float32), so the next piece is what a rerun would add
    return {"name": name, "before": before, "after": target, "seconds": seconds}


def main(command: Command, arguments: list[str]) -> int:
    for name, target in parse_targets(command.references).items():
        result = refine(command.outputDir, name, target, command.assetsDir, command.chunkSpp)
        if result["after"] == result["before"]:
            print(f"{name}: {result['before']} spp already (target {target}); skipped")
        else:
            print(f"{name}: {result['before']} -> {result['after']} spp in {result['seconds']:.0f} s", flush=True)
    return 0
