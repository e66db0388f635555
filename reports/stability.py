"""Numerical stability on extreme input: the cases of the stability suite and its report.

    python -m reports.stability [--precisions=float32,mixed_bfloat16] [--weights=weights/kpcn.weights.h5]

Every case builds the layers of a noisy buffer file that real renders produce now and then
(fireflies, black or constant images, NaN/Inf from broken shaders, degenerate sizes, the release's
file layouts, half floats) and runs it through the features (make_network_inputs), KPCN and DPCN
(whole-image evaluation: tiny random networks, and with --weights a trained model too), in float32 and bfloat16,
and a float32 KPCN that sees its input in signed log (--networkInputs=log-radiance).
The report prints, per case: input range, output range, NaN/Inf count of the output, warnings and
seconds. What each case must give is in EXPECTED: finite output, or the named error.

What the code does about each (documented where it happens):
- non-finite values in a buffer become 0, counted and warned about (read_buffers / make_network_inputs);
- float64 feature arithmetic, clamped to the float32 range when cast (no overflow to Inf);
- negative albedo clamped to 0 before the division by albedo + eps;
- network inputs clamped to +-MAX_NETWORK_INPUT inside FeedForward, so activations cannot overflow
  (the colour the kernels are applied to is not clamped);
- softmax and kernel application in float32 with max-subtraction (weights sum to 1, so KPCN keeps a
  constant image constant); DPCN's log-specular output clamped at 88 before exp;
- images smaller than the kernel or than a tile are extended by symmetric reflection.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import warnings

if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402

import denoiser  # noqa: E402
from initialize import Command, Config, UsageError  # noqa: E402
from kpcnlib import exr, tiling
import model as kpcn
import utilities


def synthetic_frame(height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The layers of a small, plausible noisy render that the cases then make extreme.

    A glossy sphere in front of a checkered wall, lit from the upper left: sphere normals and depth,
    a Lambertian diffuse component and a Blinn-Phong highlight in the specular one, each multiplied
    by independent noise of mean 1; the variance layers are that noise's variance of each layer.
    default = diffuse + specular. Every layer H x W x 3 or H x W x 1, float32, any size down to 1x1.
    """
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = (2 * x + 1) / max(width, 1) - 1, (2 * y + 1) / max(height, 1) - 1
    radius2 = (u ** 2 + v ** 2) / 0.6
    sphere = radius2 < 1
    nz = np.sqrt(np.clip(1 - radius2, 0, 1))
    normal = np.where(sphere[..., None], np.stack([u, -v, nz], -1) / np.sqrt(0.6 + nz[..., None] ** 2 * 0.4),
                      np.array([0.0, 0.0, 1.0]))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    checker = ((np.floor(x / 4) + np.floor(y / 4)) % 2)[..., None]
    albedo = np.where(sphere[..., None], rng.uniform(0.2, 0.8, 3), 0.2 + 0.5 * checker * rng.uniform(0.5, 1, 3))
    light = np.array([-0.5, 0.5, 0.7]) / np.linalg.norm([-0.5, 0.5, 0.7])
    shade = np.maximum(normal @ light, 0)[..., None] * 2 + 0.1
    half = (light + [0, 0, 1]) / np.linalg.norm(light + [0, 0, 1])
    highlight = np.where(sphere, 5 * np.maximum(normal @ half, 0) ** 40, 0)[..., None] * np.ones(3)
    depth = np.where(sphere, 3 - nz, 4.0)[..., None]
    clean = {"diffuse": albedo * shade, "specular": highlight, "albedo": albedo, "normal": normal, "depth": depth}
    noise_variance = {"diffuse": 0.3, "specular": 1.0, "albedo": 0.01, "normal": 0.001, "depth": 0.001}
    layers, variances = {}, {}
    for name, value in clean.items():
        relative = noise_variance[name]
        # gamma noise of mean 1 and variance `relative`: non-negative, as radiance is
        noise = rng.gamma(1 / relative, relative, value.shape) if name in ("diffuse", "specular") else \
            1 + rng.normal(0, np.sqrt(relative), value.shape)
        layers[name] = value * noise
        variances[name] = relative * np.mean(value ** 2, axis=-1, keepdims=True)
    layers["default"] = layers["diffuse"] + layers["specular"]
    variances["default"] = variances["diffuse"] + variances["specular"]
    layers.update({f"{name}Variance": value for name, value in variances.items()})
    return {name: value.astype(np.float32) for name, value in layers.items()}


# Cases: name -> function(rng) -> layers. Sizes are small so the suite runs in seconds.


def _with(layers, **changes):
    out = {k: v.copy() for k, v in layers.items()}
    for name, value in changes.items():
        out[name] = np.broadcast_to(np.asarray(value, np.float32), out[name].shape).copy()
    if "diffuse" in changes or "specular" in changes:
        out["default"] = out["diffuse"] + out["specular"]
    return out


def _fireflies(rng):
    layers = synthetic_frame(24, 24, seed=1)
    for name in ("default", "diffuse", "specular"):
        layers[name][rng.integers(0, 24, 12), rng.integers(0, 24, 12)] = 1e6
    layers["diffuse"][:8] *= 1e-8
    layers["specular"][:8] *= 1e-8
    layers["default"] = layers["diffuse"] + layers["specular"]
    return layers


def _poisoned(value):
    def make(rng):
        layers = synthetic_frame(20, 22, seed=2)
        for name in layers:
            flat = layers[name].reshape(-1)
            flat[rng.choice(flat.size, max(1, flat.size // 20), replace=False)] = value
        return layers
    return make


def _constant(rng):
    layers = synthetic_frame(23, 19, seed=3)
    return _with(layers, diffuse=0.3, specular=0.2, albedo=0.5, normal=[0, 0, 1], depth=2.0,
                 **{f"{n}Variance": 0.0 for n in exr.FEATURE_LAYERS})


CASES = {
    "fireflies 1e6, radiance 1e-8": _fireflies,
    "zero albedo": lambda rng: _with(synthetic_frame(20, 20, seed=4), albedo=0.0),
    "albedo of 1": lambda rng: _with(synthetic_frame(20, 20, seed=5), albedo=1.0),
    "black image": lambda rng: _with(synthetic_frame(20, 20, seed=6), diffuse=0.0, specular=0.0),
    "constant image": _constant,
    "NaN in every layer": _poisoned(np.nan),
    "+Inf in every layer": _poisoned(np.inf),
    "-Inf in every layer": _poisoned(-np.inf),
    "negative values in every layer": _poisoned(-5.0),
    "specular zero everywhere": lambda rng: _with(synthetic_frame(20, 20, seed=7), specular=0.0),
    "huge variances (3e38)": lambda rng: _with(synthetic_frame(20, 20, seed=8),
                                               **{f"{n}Variance": 3e38 for n in exr.FEATURE_LAYERS}),
    "float32-max radiance": lambda rng: _with(synthetic_frame(16, 16, seed=9), diffuse=3e38, specular=3e38),
    "smaller than a patch (40x30)": lambda rng: synthetic_frame(30, 40, seed=10),
    "smaller than the kernel (7x5)": lambda rng: synthetic_frame(5, 7, seed=11),
    "odd, non-square (13x29)": lambda rng: synthetic_frame(29, 13, seed=12),
    "1 pixel wide (1x17)": lambda rng: synthetic_frame(17, 1, seed=13),
    "1 pixel (1x1)": lambda rng: synthetic_frame(1, 1, seed=14),
}
# Cases that go through a file (half floats, the release's layouts): name -> how it is written.
FILE_CASES = ("half-float EXR", "release layout (R/G/B, X/Y/Z normal, Z depth, RGB variances)")

# What the code does with each case (all end with finite output of the input's size).
BEHAVIOUR = {
    "fireflies 1e6, radiance 1e-8": "kept as they are; log(1 + x) compresses the specular fireflies, "
                                    "the diffuse ones are divided by albedo + eps in float64",
    "zero albedo": "diffuse divided by eps = 0.00316 (colour up to ~300x larger), remodulated by eps",
    "albedo of 1": "no special case",
    "black image": "both components are zero everywhere: KPCN runs neither network (a kernel average of "
                   "zeros is 0), output 0; DPCN runs both and returns what they predict, finite",
    "constant image": "KPCN weights sum to 1, so the constant comes back (up to float rounding)",
    "NaN in every layer": "set to 0 with a NonFiniteInputWarning (file reads) or silently in "
                          "make_network_inputs (arrays), counted per layer",
    "+Inf in every layer": "as NaN",
    "-Inf in every layer": "as NaN",
    "negative values in every layer": "negative albedo clamped to 0; negative specular clamped to 0 "
                                      "before the log; other layers used as they are",
    "specular zero everywhere": "KPCN's specular network does not run (output 0; DPCN's does); in 'paper' mode the "
                                "variance division by (0 + 1e-5)^2 gives up to ~1e10, which stays finite",
    "huge variances (3e38)": "features clamped to the float32 range, network inputs to +-1e10 "
                             "(model.MAX_NETWORK_INPUT); without that clamp the convolutions overflow to NaN",
    "float32-max radiance": "features clamped to the float32 range; the kernel sum stays finite "
                            "(weights sum to 1); DPCN's log output clamped at 88 before exp",
    "smaller than a patch (40x30)": "evaluation needs no minimum size (training skips such frames)",
    "smaller than the kernel (7x5)": "the borders are extended by symmetric reflection, repeated as needed",
    "odd, non-square (13x29)": "no special case",
    "1 pixel wide (1x17)": "reflection repeats the single column",
    "1 pixel (1x1)": "reflection repeats the single pixel",
    "half-float EXR": "half floats read as float32; values above 65504 were stored as Inf and become 0 "
                      "with a warning",
    "release layout (R/G/B, X/Y/Z normal, Z depth, RGB variances)": "read as the same layers "
                                                                    "(3-channel variances averaged)",
}


def write_release_layout(path: str, layers: dict[str, np.ndarray]) -> None:
    """The KPCN release's channel names: beauty as plain R/G/B, normal X/Y/Z, depth Z, 3-channel variances."""
    channels = {}
    for name, array in layers.items():
        if name == "default":
            names = [f"{c}" for c in "RGB"]
        elif name == "normal":
            names = [f"normal.{c}" for c in "XYZ"]
        elif name == "depth":
            names = ["depth.Z"]
        elif name.endswith("Variance"):
            array = np.repeat(array, 3, axis=-1)
            names = [f"{name}.{c}" for c in "RGB"]
        else:
            names = [f"{name}.{c}" for c in "RGB"]
        for i, channel in enumerate(names):
            channels[channel] = np.ascontiguousarray(array[..., i], np.float32)
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels).write(path)


def case_layers(name: str, folder: str | None = None) -> tuple[dict[str, np.ndarray], list[str]]:
    """The layers of a case (file cases are written to and read back from `folder`) and the warnings."""
    rng = np.random.default_rng(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if name in CASES:
            layers = CASES[name](rng)
        else:
            folder = folder or tempfile.mkdtemp()
            path = os.path.join(folder, name.split(" ")[0].replace("-", "_") + ".exr")
            source = _fireflies(rng) if name == "half-float EXR" else synthetic_frame(18, 21, seed=15)
            if name == "half-float EXR":
                exr.write_buffers(path, source, half=True)     # 1e6 overflows half: Inf on read
            else:
                write_release_layout(path, source)
            layers = exr.read_buffers(path).layers
    return layers, [str(w.message) for w in caught]


def run_case(name: str, models: dict, folder: str | None = None) -> dict:
    """One case through the features and each model; ranges, non-finite counts, warnings, seconds."""

    layers, messages = case_layers(name, folder)
    finite_in = [v[np.isfinite(v)] for v in layers.values()]
    values = np.concatenate([v.ravel() for v in finite_in]) if finite_in else np.zeros(1)
    row = {"case": name, "size": list(layers["diffuse"].shape[:2]),
           "input range": (float(values.min()), float(values.max())),
           "input non-finite": int(sum(np.size(v) - np.isfinite(v).sum() for v in layers.values()))}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        start = time.perf_counter()
        features = utilities.make_network_inputs(layers)
        row["features non-finite"] = int(sum(np.size(v) - np.isfinite(v).sum() for v in features.values()))
        row["features seconds"] = time.perf_counter() - start
        for label, (model, config) in models.items():
            start = time.perf_counter()
            result = tiling.denoise_image(model, config, layers, tile_size=16, exposure="auto")   # as the CLI
            out = result["default"]
            row[f"{label} output range"] = (float(np.nanmin(out)), float(np.nanmax(out))) if out.size else (0, 0)
            row[f"{label} non-finite"] = int(out.size - np.isfinite(out).sum())
            row[f"{label} seconds"] = time.perf_counter() - start
            row[f"{label} output"] = out
            row[f"{label} skipped"] = result["skipped"]
    row["warnings"] = messages + [str(w.message) for w in caught]
    return row


TINY_PRECISIONS = ("float32", "mixed_bfloat16")


def tiny_models(precisions=TINY_PRECISIONS, seed: int = 0) -> dict:
    """Random tiny KPCN and DPCN networks, weights spread so that outputs vary (not trained); and a
    float32 KPCN that sees its input in signed log (--networkInputs=log-radiance, the recipe's)."""
    models = {}
    rng = np.random.default_rng(seed)
    variants = [(precision, architecture, "paper") for precision in precisions for architecture in ("KPCN", "DPCN")]
    for precision, architecture, inputs in variants + ([("float32", "KPCN", "log-radiance")]
                                                       if "float32" in precisions else []):
        config = Config.defaults(model=architecture, reconPatchSize=5, numLayers=3, numKernels=8, kernelSize=3,
                                 patchSize=13, precision=precision, networkInputs=inputs)
        net = kpcn.Denoiser(config)
        for v in net.weights:
            v.assign(rng.normal(0, 0.3, v.shape).astype(np.float32))
        label = f"{architecture} {'bf16' if precision != 'float32' else 'f32'}" + ("" if inputs == "paper" else " log")
        models[label] = (net, config)
    return models


def report(models: dict | None = None) -> list[dict]:
    """Print one line per case and model; returns the rows."""
    models = models or tiny_models()
    rows = []
    print(f"{'case':<62} {'size':>7} {'input range':>21} {'in NaN/Inf':>10}  " + "  ".join(
        f"{label + ' output range':>30} {'NaN/Inf':>7}" for label in models) + f" {'warnings':>8} {'seconds':>7}")
    for name in list(CASES) + list(FILE_CASES):
        row = run_case(name, models)
        row["behaviour"] = BEHAVIOUR[name]
        rows.append(row)
        seconds = row["features seconds"] + sum(row[f"{m} seconds"] for m in models)
        low, high = row["input range"]
        print(f"{name:<62} {'x'.join(map(str, row['size'][::-1])):>7} {f'[{low:.3g}, {high:.3g}]':>21} "
              f"{row['input non-finite']:>10}  " + "  ".join(
                  f"{'[%.3g, %.3g]' % row[f'{m} output range']:>30} {row[f'{m} non-finite']:>7}" for m in models)
              + f" {len(row['warnings']):>8} {seconds:>7.2f}")
    print("\nWhat each case does:")
    for row in rows:
        print(f"  {row['case']}: {row['behaviour']}")
    return rows


COMMAND = Command("python -m reports.stability", __doc__)
COMMAND.flag("list", "precisions", list(TINY_PRECISIONS), "Precisions of the tiny models, some of "
             + ",".join(TINY_PRECISIONS) + ".")
COMMAND.flag("string", "weights", None, "Also run a trained model (weights with its config beside).")


def main(command: Command, arguments: list[str]) -> int:
    unknown = [p for p in command.precisions if p not in TINY_PRECISIONS]
    if unknown or not command.precisions:
        raise UsageError(f"--precisions={','.join(command.precisions)}: some of {','.join(TINY_PRECISIONS)}")
    models = tiny_models(tuple(command.precisions))
    if command.weights:
        models["trained"] = denoiser.load_model(command.weights)
    rows = report(models)
    bad = [r["case"] for r in rows for m in models if r[f"{m} non-finite"]]
    print(f"{len(rows)} cases x {len(models)} models: " + (f"NON-FINITE OUTPUT in {sorted(set(bad))}" if bad
                                                          else "every output finite"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
