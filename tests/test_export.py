"""The SavedModel's denoise_buffers endpoint: a buffer file's layers in, the denoised frame out, with
eq. 6, the exposure, the padding and the crop inside the graph (kpcnlib.export)."""

import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

import model as kpcn
from conftest import ROOT
from denoiser import config_path_for_weights, load_model
from helpers import random_layers
from initialize import Config
from kpcnlib.errors import OutputError
from kpcnlib.export import BUFFER_INPUTS, ExportedDenoiser, denoise_buffers, export_saved_model
from kpcnlib.exposure import EXPOSURE_LIMIT, RADIANCE_LAYERS, expose, exposure_for
from kpcnlib.exr import read_buffers, write_buffers
from kpcnlib.numeric import finite
from kpcnlib.tiling import converged_pixels, denoise_image

NETWORK = dict(reconPatchSize=5, numLayers=3, numKernels=8, kernelSize=3, patchSize=13, precision="float32")
# the endpoint's outputs and denoise_image's arrays of the same values
OUTPUTS = {"default": "default", "diffuse": "diffuseLinear", "specular": "specularLinear"}
ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny KPCN with random weights (biases too, so every output pixel differs), its weights file
    and config, and its SavedModel, loaded."""
    folder = tmp_path_factory.mktemp("export")
    config = Config.defaults(**NETWORK)
    model, weights = random_model(config, str(folder / "tiny.weights.h5"), seed=0)
    path = export_saved_model(model, config, str(folder / "tiny.savedmodel"))
    return model, config, weights, path, tf.saved_model.load(path)


def random_model(config, weights: str, seed: int):
    """A model of `config` with random weights and biases, saved to `weights` with its config beside."""
    model = kpcn.Denoiser(config)
    rng = np.random.default_rng(seed)
    for v in model.weights:
        v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
    model.save_weights(weights)
    config.save(config_path_for_weights(weights))
    return model, weights


def frame(height=20, width=30, seed=3):
    """Random layers with converged pixels (a lit block whose variances are all zero) and a black
    one with zero variances (not converged)."""
    layers = random_layers(height, width, seed=seed)
    for name in ("defaultVariance", "diffuseVariance", "specularVariance"):
        layers[name][2:6, 3:9] = 0
        layers[name][-4:, -5:] = 0
    for name in RADIANCE_LAYERS:
        layers[name][-4:, -5:] = 0
    return layers


def endpoint(module, layers, passthrough=True):
    out = module.denoise_buffers(**{name: tf.constant(layers[name]) for name in BUFFER_INPUTS},
                                 convergedPassthrough=tf.constant(passthrough))
    return {key: value.numpy() for key, value in out.items()}


def assert_matches(out, expected, scale=1.0):
    """Within 1e-5 relative (and 1e-6 of the frame's brightness for values near zero)."""
    for key, name in OUTPUTS.items():
        assert out[key].shape == expected[name].shape and out[key].dtype == np.float32, key
        np.testing.assert_allclose(out[key], expected[name], rtol=1e-5, atol=1e-6 * scale, err_msg=key)
    assert float(out["exposure"]) == expected["exposure"]


@pytest.mark.parametrize("passthrough", [True, False])
@pytest.mark.parametrize("size", [(20, 30), (3, 7)])
def test_the_endpoint_is_denoise_image_with_auto_exposure(tiny, passthrough, size):
    """(3, 7): a frame smaller than the reflection padding (m = 5), which reflects more than once."""
    model, config, *_, module = tiny
    layers = frame(*size)
    expected = denoise_image(model, config, layers, exposure="auto", converged_passthrough=passthrough)
    assert expected["exposure"] != 1.0                   # the exposure matters to this test
    assert expected["convergedPixels"] == (24 * passthrough if size == (20, 30) else 0)
    out = endpoint(module, layers, passthrough)
    assert_matches(out, expected)
    if passthrough and size == (20, 30):
        # the converged pixels keep their noisy value; the others are denoised
        converged = converged_pixels(layers)
        np.testing.assert_allclose(out["default"][converged], layers["default"][converged], rtol=1e-6)
        assert np.abs(out["default"][~converged] - layers["default"][~converged]).mean() > 1e-2


@pytest.mark.parametrize("stops", [-5, 3, 12])
def test_the_endpoint_follows_the_exposure_of_the_frame(tiny, stops):
    """The same frame 2^k times brighter: the exposure rule gives it 2^-k times the factor (clamped
    at EXPOSURE_LIMIT stops for k = 12), and the endpoint still equals denoise_image."""
    model, config, *_, module = tiny
    layers = frame()
    brighter = expose(layers, 2.0 ** stops)
    expected = denoise_image(model, config, brighter, exposure="auto", converged_passthrough=True)
    assert expected["exposure"] == exposure_for(brighter["default"])
    assert_matches(endpoint(module, brighter), expected, scale=2.0 ** stops)
    if stops == 12:
        assert expected["exposure"] == 2.0 ** -EXPOSURE_LIMIT


def test_non_finite_and_huge_values_give_a_finite_frame_equal_to_the_command_lines(tiny):
    """NaN and Inf become 0 as read_buffers makes them (the command line reads files); float32's
    largest values stay finite through the exposure (x 2^8 here: a dark frame) and eq. 6."""
    model, config, *_, module = tiny
    layers = {k: v * (1e-4 if k in RADIANCE_LAYERS else 1) for k, v in frame().items()}
    for name in BUFFER_INPUTS:
        layers[name][1, 2] = np.nan
        layers[name][7, 11] = np.inf
        layers[name][9, 20] = -np.inf
    for name in ("default", "diffuse", "specular", "depth", "specularVariance"):
        layers[name][4, 25] = 3e38
    read = {name: finite(v, np.float32) for name, v in layers.items()}   # what read_buffers gives
    with np.errstate(over="ignore"):   # 3e38 x 2^8 in kpcnlib.exposure.expose, clamped there
        expected = denoise_image(model, config, read, exposure="auto", converged_passthrough=True)
    assert expected["exposure"] == 2.0 ** EXPOSURE_LIMIT
    out = endpoint(module, layers)
    for key in OUTPUTS:
        assert np.all(np.isfinite(out[key])), key
    assert_matches(out, expected)


def test_a_black_frame_has_exposure_one_and_gives_black(tiny):
    *_, module = tiny
    layers = frame()
    for name in RADIANCE_LAYERS:
        layers[name][:] = 0
    out = endpoint(module, layers)
    assert float(out["exposure"]) == 1.0 and not np.any(out["default"])


def test_layers_of_another_size_are_refused_by_name(tiny):
    *_, module = tiny
    layers = frame()
    layers["albedoVariance"] = layers["albedoVariance"][:, 1:]
    with pytest.raises(tf.errors.InvalidArgumentError, match="albedoVariance: not the size of default"):
        endpoint(module, layers)


@pytest.mark.parametrize("settings", [dict(specularVarianceMode="delta"), dict(decomposition="none")])
def test_the_graph_follows_the_features_settings_of_the_config(tiny, settings):
    """The graph of the endpoint (denoise_buffers) with the other eq. 5 variance and without the split."""
    model, config, *_ = tiny
    config = config.replace(**settings)
    c = config.outputChannels
    components = {name: (lambda network: lambda window: kpcn.reconstruct_component(
        network(window, training=False), window[..., :c], config))(getattr(model, f"{name}Network"))
        for name in ("diffuse", "specular")}
    layers = frame()
    run = tf.function(lambda layers: denoise_buffers(components, config, layers, True))
    out = {k: v.numpy() for k, v in run({k: tf.constant(v) for k, v in layers.items()}).items()}
    expected = denoise_image(model, config, layers, exposure="auto", converged_passthrough=True)
    assert_matches(out, expected)
    baseline = denoise_image(model, config.replace(specularVarianceMode="paper", decomposition="diffuse-specular"),
                             layers, exposure="auto", converged_passthrough=True)
    assert np.abs(baseline["default"] - expected["default"]).max() > 1e-4   # the setting matters


def test_a_compressed_input_model_exports_and_reloads_its_input_transform(tmp_path):
    """--networkInputs lives in the networks (model.compress_network_input): the SavedModel's endpoint
    and a model rebuilt from the weights' config both compute it, and it changes the frame."""
    config = Config.defaults(**NETWORK, networkInputs="log-radiance")
    model, weights = random_model(config, str(tmp_path / "log.weights.h5"), seed=1)
    layers = frame()
    expected = denoise_image(model, config, layers, exposure="auto", converged_passthrough=True)
    module = tf.saved_model.load(export_saved_model(model, config, str(tmp_path / "log.savedmodel")))
    assert_matches(endpoint(module, layers), expected)
    reloaded, reloaded_config = load_model(weights)
    assert reloaded_config.networkInputs == "log-radiance"
    assert_matches(endpoint(module, layers), denoise_image(reloaded, reloaded_config, layers, exposure="auto",
                                                           converged_passthrough=True))
    linear = kpcn.Denoiser(config.replace(networkInputs="paper"))
    linear.set_weights(model.get_weights())
    paper = denoise_image(linear, config.replace(networkInputs="paper"), layers, exposure="auto",
                          converged_passthrough=True)
    assert np.abs(paper["default"] - expected["default"]).max() > 1e-4   # the setting matters


def test_the_exported_folder_still_evaluates_as_weights(tiny):
    model, config, _, path, _ = tiny
    layers = frame()
    exported = ExportedDenoiser(path)
    for tile_size in (8, None):
        np.testing.assert_allclose(denoise_image(exported, exported.config, layers, tile_size=tile_size)["default"],
                                   denoise_image(model, config, layers, tile_size=tile_size)["default"],
                                   rtol=1e-5, atol=1e-6)


BARE_SCRIPT = """
import os
import sys

import numpy as np
import OpenEXR
import tensorflow as tf

model_path, buffer_path, output_path = sys.argv[1:]
exr = OpenEXR.File(buffer_path, separate_channels=True)
channels = exr.channels()
layers = {}
for name in ("default", "diffuse", "specular", "albedo", "normal", "depth"):
    for layer in (name, name + "Variance"):
        planes = ("R", "G", "B") if layer == name and name != "depth" else ("Y",)
        layers[layer] = np.stack([channels[f"{layer}.{c}"].pixels for c in planes], axis=-1).astype(np.float32)
spp = exr.header().get("kpcn.spp", 2)
module = tf.saved_model.load(model_path)
out = module.denoise_buffers(**layers, convergedPassthrough=spp > 1)
np.savez(output_path, **{key: value.numpy() for key, value in out.items()})
print("project code loaded:", [m for m in ("denoiser", "model", "utilities", "initialize", "kpcnlib",
                                           "weighted_average") if m in sys.modules])
print("repository on the path:", any(os.path.exists(os.path.join(p or ".", "denoiser.py")) for p in sys.path))
"""


@pytest.mark.slow
def test_a_bare_process_denoises_a_buffer_file_as_the_command_line_does(tiny, tmp_path):
    """TensorFlow, NumPy and OpenEXR alone: the SavedModel and a buffer file read with OpenEXR give
    what `denoiser.py --precision=float32` writes (tiled, with the converged passthrough at 4 spp).
    About 40 s: two processes that import TensorFlow, run side by side."""
    _, _, weights, path, _ = tiny
    layers = frame(23, 31, seed=9)
    assert converged_pixels(layers).sum() == 24
    write_buffers(f"{tmp_path}/noisy.exr", layers, {"kpcn.spp": 4})
    script = tmp_path / "bare.py"
    script.write_text(BARE_SCRIPT)
    def run(command, **kwargs):
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)

    cli = run([sys.executable, "denoiser.py", f"--input={tmp_path}/noisy.exr", f"--weights={weights}",
               f"--output={tmp_path}/out/den.exr", "--precision=float32", "--tileSize=8"], cwd=ROOT, env=ENV)
    # -I: isolated, so neither the repository nor the script's folder is on the path
    bare = run([sys.executable, "-I", str(script), path, f"{tmp_path}/noisy.exr", f"{tmp_path}/out.npz"],
               cwd=tmp_path, env={k: v for k, v in ENV.items() if k != "PYTHONPATH"})
    (_, cli_err), (bare_out, bare_err) = cli.communicate(timeout=300), bare.communicate(timeout=300)
    assert cli.returncode == 0, cli_err[-3000:]
    assert bare.returncode == 0, bare_err[-3000:]
    assert "project code loaded: []" in bare_out and "repository on the path: False" in bare_out, bare_out
    expected = read_buffers(f"{tmp_path}/out/den.exr", required=tuple(OUTPUTS)).layers
    out = np.load(tmp_path / "out.npz")
    assert float(out["exposure"]) == exposure_for(layers["default"]) != 1.0
    for key in OUTPUTS:
        np.testing.assert_allclose(out[key], expected[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_an_export_replaces_an_exported_model_but_never_another_folder(tiny, tmp_path):
    model, config, _, path, _ = tiny
    again = export_saved_model(model, config, path)            # an exported model: replaced whole
    assert again == path and os.path.isfile(os.path.join(path, "kpcn.config.json"))
    other = tmp_path / "renders"
    other.mkdir()
    (other / "keep.exr").write_text("a user's file")
    with pytest.raises(OutputError, match="renders: exists and is not an exported model"):
        export_saved_model(model, config, str(other))
    assert (other / "keep.exr").read_text() == "a user's file"
    assert not os.path.exists(f"{other}.tmp-export")
    assert not os.path.exists(f"{path}.old-export") and not os.path.exists(f"{path}.tmp-export")
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(OutputError, match="a_file/x.savedmodel: cannot write the SavedModel"):
        export_saved_model(model, config, str(blocker / "x.savedmodel"))   # TensorFlow's error, in one line


def test_the_export_command_refuses_an_existing_output_without_overwrite(tiny, tmp_path, capsys):
    import denoiser

    _, _, weights, path, _ = tiny
    stamp = os.path.getmtime(os.path.join(path, "saved_model.pb"))
    argv = ["denoiser.py", "--mode=export", f"--weights={weights}", f"--output={path}"]
    assert denoiser.DENOISER.run(denoiser.main, argv) == 2
    assert f"--output={path} exists; --overwrite replaces it" in capsys.readouterr().err
    assert os.path.getmtime(os.path.join(path, "saved_model.pb")) == stamp


def test_rows_evaluation_of_an_exported_model_is_one_line(tiny, tmp_path, capsys):
    import denoiser

    path = tiny[3]
    write_buffers(str(tmp_path / "noisy.exr"), frame())
    argv = ["denoiser.py", f"--input={tmp_path}/noisy.exr", f"--output={tmp_path}/out.exr", f"--weights={path}",
            "--evaluation=rows"]
    assert denoiser.DENOISER.run(denoiser.main, argv) == 2
    assert capsys.readouterr().err == (f"python denoiser.py: --evaluation=rows: --weights={path} is an exported model, "
                                       "which evaluates by tiles only (--evaluation=tiles or auto)\n")
    assert denoiser.DENOISER.run(denoiser.main, argv[:-1] + ["--evaluation=tiles"]) == 0
