"""The shipped weights (weights/kpcn.weights.h5) denoise: on fresh renders of held-out variants, each
of the two networks lowers the error of its own component.

This is what caught the first shipped model: its specular network had collapsed to a one-hot
(identity) kernel, so the specular error after denoising was exactly the noisy input's.
"""

import os

import numpy as np
import pytest

from conftest import ROOT

import denoiser
import metrics
from renderer import render
from kpcnlib import exr, tiling

WEIGHTS = os.path.join(ROOT, "weights", "kpcn.weights.h5")


def component_error(estimate, reference, final_reference):
    """Squared error of one component relative to the final image (relMSE's normalisation, format §5),
    so the errors of the two components are on one scale."""
    return float(np.mean((estimate - reference) ** 2 / (final_reference ** 2 + metrics.RELMSE_EPSILON)))


@pytest.fixture(scope="module")
def shipped():
    return denoiser.load_model(WEIGHTS)


# studio (a glossy floor under an environment map) and gallery (a family never trained on);
# with the repository's assets and with procedural stand-ins (--assetsDir of a folder without assets).
# And the hand-written XML scenes (renderer/xml_scenes), from no family: their own assets.
XML_SCENES_DIR = os.path.join(ROOT, "renderer", "xml_scenes") + os.sep
XML_SCENES = [XML_SCENES_DIR + name for name in ("tabletop.xml", "hallway.xml")]


@pytest.mark.parametrize("family, variant, assets", [("studio", 100, "default"), ("studio", 100, "none"),
                                                     ("gallery", 0, "default"), ("gallery", 0, "none"),
                                                     (XML_SCENES[0], 0, "default"), (XML_SCENES[1], 0, "default")],
                         ids=["studio", "studio-procedural", "gallery", "gallery-procedural", "tabletop.xml",
                              "hallway.xml"])
def test_each_network_lowers_the_error_of_its_component(shipped, tmp_path, family, variant, assets):
    assets_dir = None if assets == "default" else str(tmp_path / "no-assets")
    paths = {}
    for role, spp, seed in (("noisy", 16, 1), ("reference", 512, 2)):
        paths[role] = str(tmp_path / f"{role}.exr")
        render.render_to_file(paths[role], family, spp, passes=4, seed=seed, width=96, height=96,
                              variant=variant, assets_dir=assets_dir)
    noisy = exr.read_buffers(paths["noisy"]).layers
    reference = exr.read_buffers(paths["reference"]).layers
    model, config = shipped
    out = tiling.denoise_image(model, config, noisy, exposure="auto")   # as the command line denoises
    final = reference["default"]
    errors = {}
    for name in ("diffuse", "specular"):
        errors[name] = (component_error(out[f"{name}Linear"], reference[name], final),
                        component_error(noisy[name], reference[name], final))
    assert errors["diffuse"][0] < 0.5 * errors["diffuse"][1], errors
    assert errors["specular"][0] < 0.8 * errors["specular"][1], errors
    assert component_error(out["default"], final, final) < 0.6 * component_error(noisy["default"], final, final)


def render_pair(tmp_path, scene, spp, passes, reference_spp=1024, size=96, variant=0):
    """A noisy frame and its reference at size x size, with different seeds: (noisy layers, reference RGB)."""
    paths = {}
    for role, count, seed, role_passes in (("noisy", spp, 1, passes), ("reference", reference_spp, 2, 4)):
        paths[role] = str(tmp_path / f"{role}.exr")
        render.render_to_file(paths[role], scene, count, passes=role_passes, seed=seed, width=size, height=size,
                              variant=variant)
    return exr.read_buffers(paths["noisy"]).layers, exr.read_buffers(paths["reference"]).layers["default"]


def relmse_of_each_method(shipped, noisy, reference) -> dict[str, float]:
    """relMSE (format §5) of the noisy frame, the shipped KPCN (as the command line denoises) and OIDN."""
    from reports.compare import oidn_denoise
    model, config = shipped
    kpcn = tiling.denoise_image(model, config, noisy, exposure="auto")["default"]
    oidn, _ = oidn_denoise(noisy)
    return {name: metrics.relmse(image, reference)
            for name, image in (("noisy", noisy["default"]), ("KPCN", kpcn), ("OIDN", oidn))}


# Issue 28's guards, from the targets on the held-out set: no frame worse than the noisy input, none
# above 2x Open Image Denoise. Measured with the weights of 2026-12-17 at 96x96 (1,024-spp references):
# gallery at 2 spp noisy 0.188, KPCN 0.0075, OIDN 0.0059; env_small_emitter at 16 spp noisy 0.048,
# KPCN 0.012, OIDN 0.051.
@pytest.mark.parametrize("scene, spp, passes", [("gallery", 2, 2),
                                                (XML_SCENES_DIR + "env_small_emitter.xml", 16, 4)],
                         ids=["2-spp", "small-emitter-in-view"])
def test_kpcn_beats_the_noisy_input_and_stays_within_twice_oidn(shipped, tmp_path, scene, spp, passes):
    noisy, reference = render_pair(tmp_path, scene, spp, passes)
    errors = relmse_of_each_method(shipped, noisy, reference)
    assert errors["KPCN"] < 0.5 * errors["noisy"], errors
    assert errors["KPCN"] <= 2.0 * errors["OIDN"], errors


# Fine geometry (studs, a grille and wires of one to two pixels) at 16 spp: the shipped KPCN smooths
# the detail away and ends above the noisy input (measured 0.025 against noisy 0.016, OIDN 0.011),
# issue 28's target not yet met. strict: the test fails as soon as the weights pass, so the mark is
# taken off then.
@pytest.mark.xfail(strict=True, reason="issue 28: the shipped KPCN smooths fine geometry away at 16 spp")
def test_kpcn_keeps_fine_geometry_at_16_spp(shipped, tmp_path):
    noisy, reference = render_pair(tmp_path, XML_SCENES_DIR + "fine_geometry.xml", 16, 4)
    errors = relmse_of_each_method(shipped, noisy, reference)
    assert errors["KPCN"] < errors["noisy"], errors
    assert errors["KPCN"] <= 2.0 * errors["OIDN"], errors
