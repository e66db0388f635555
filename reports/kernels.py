"""A picture of the kernels KPCN predicts (eq. 2): what each network averages, pixel by pixel.

    python -m reports.kernels --input=NOISY.exr --output=docs/kernels.png [--weights=W] [--pixels=y,x;y,x]

Writes a PNG: the noisy image with marked pixels and, for each of them, the diffuse and the
specular k x k kernel (the softmax weights of eq. 2, on a linear and a log scale) beside the noisy
neighbourhood they average (the component's transformed colour, eq. 3). Without --pixels four are
picked from the buffers: an edge (the largest normal and depth change), a flat region (the least
change of every feature and colour, among lit surface pixels), a texture (the largest albedo change
where the normal does not change; none in a frame without texture) and a highlight (the brightest
specular pixel).
"""

from __future__ import annotations

import sys

if __name__ == "__main__":   # a command: TensorFlow loaded with its start-up lines hidden (--verbose shows them)
    import initialize

    initialize.quiet_start(sys.argv)

import matplotlib.pyplot as plt  # noqa: E402  (the imports below load TensorFlow)
import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

import denoiser  # noqa: E402
import metrics  # noqa: E402
import utilities  # noqa: E402
from initialize import SHIPPED_WEIGHTS, Command  # noqa: E402
from kpcnlib import exr, tiling  # noqa: E402
from kpcnlib.errors import KpcnError  # noqa: E402
from kpcnlib.files import atomic_output  # noqa: E402

COMMAND = Command("python -m reports.kernels", __doc__)
COMMAND.flag("string", "input", None, "The noisy buffer file.")
COMMAND.flag("string", "output", "out/kernels.png", "PNG to write.")
COMMAND.flag("string", "weights", SHIPPED_WEIGHTS, "The KPCN model (weights file).")
COMMAND.flag("string", "pixels", "", "Pixels to show as 'y,x;y,x;...' (default: picked, see above).")

COMPONENTS = (("diffuse", "diffInput", "diffuseNetwork"), ("specular", "specInput", "specularNetwork"))


def kernel_at(model, config, layers: dict, y: int, x: int) -> dict:
    """The kernels of both networks at pixel (y, x) of a frame, and the neighbourhoods they weigh.

    The network sees the frame around the pixel within its receptive radius m (reflected at the
    borders, as denoise_image extends a frame), with the features of utilities.make_network_inputs
    and the whole frame's depth scale, so these are the kernels denoising the frame applies there.
    Returns {component: {"kernel": k x k softmax weights (eq. 2, sum 1), "colour": k x k x 3 noisy
    transformed colour under it, "output": the 3 values of eq. 3 (their weighted sum)}}."""
    height, width = layers["diffuse"].shape[:2]
    m, k = config.receptiveRadius, config.reconPatchSize
    half = k // 2
    rows = tiling.reflect_index(np.arange(y - m - 1, y + m + 1), height)
    cols = tiling.reflect_index(np.arange(x - m - 1, x + m + 1), width)
    window = {name: layers[name][np.ix_(rows, cols)] for name in exr.REQUIRED_NOISY_LAYERS}
    features = utilities.make_network_inputs(window, config.specularVarianceMode,
                                             depth_scale=utilities.depth_scale(layers["depth"]),
                                             decomposition=config.decomposition)
    result = {}
    for component, key, network in COMPONENTS:
        data = features[key][1:, 1:]                       # (2m + 1)^2 window centred on the pixel
        logits = getattr(model, network)(tf.constant(data[None]), training=False)
        centre = tf.cast(logits[0, m - config.outputTrim, m - config.outputTrim], tf.float32)   # the output lacks a border
        kernel = tf.nn.softmax(centre).numpy().reshape(k, k)
        colour = data[m - half:m + half + 1, m - half:m + half + 1, :config.outputChannels]
        result[component] = {"kernel": kernel, "colour": colour,
                             "output": np.einsum("ij,ijc->c", kernel.astype(np.float64), colour)}
    return result


def pick_pixels(layers: dict, margin: int = 10) -> dict[str, tuple[int, int]]:
    """An edge, a flat region, a texture and a highlight of a frame (see the module docstring),
    at least `margin` pixels from the border."""
    def change(name):   # per-pixel gradient magnitude of a layer, H x W
        g = utilities.CalcGrad(np.asarray(layers[name], np.float64))
        return np.sqrt(np.sum(g ** 2, axis=-1))

    normal, depth, albedo = change("normal"), change("depth") / max(utilities.depth_scale(layers["depth"]), 1e-9), change("albedo")
    luminance = layers["default"].mean(axis=-1)
    colour = change("default") / (luminance + 1e-2)
    inside = np.zeros(normal.shape, bool)
    inside[margin:-margin, margin:-margin] = True
    if not inside.any():
        raise KpcnError(f"a frame of {normal.shape[1]}x{normal.shape[0]} is too small to pick pixels from")

    def best(score, where=True):
        score = np.where(inside & where, score, -np.inf)
        return tuple(int(v) for v in np.unravel_index(np.argmax(score), score.shape))

    surface = (layers["albedo"].mean(axis=-1) > 0.01) & (layers["depth"][..., 0] > 0)   # not the background
    lit = surface & (luminance > np.percentile(luminance[surface], 25) if surface.any() else False)
    picked = {"edge": best(normal + depth),
              "flat": best(-(normal + depth + albedo + colour), lit if np.any(lit & inside) else True)}
    smooth = surface & (normal <= np.percentile(normal, 50))
    if np.any(np.where(inside & smooth, albedo, 0) > 0):   # a frame without texture has no texture pixel
        picked["texture"] = best(albedo, smooth)
    picked["highlight"] = best(layers["specular"].mean(axis=-1))
    return picked


def draw(layers: dict, kernels: dict, path: str) -> None:
    """The picture: the noisy image with the pixels marked; per pixel, for each component, the
    neighbourhood and the kernel on a linear and a log scale."""
    names = list(kernels)
    figure = plt.figure(figsize=(15, 2.6 * len(names) + 0.5))
    grid = figure.add_gridspec(len(names), 7, width_ratios=[2.2, 1, 1, 1, 1, 1, 1])
    image = figure.add_subplot(grid[:, 0])
    image.imshow(metrics.ldr(layers["default"]))
    for name, (y, x) in ((name, entry["pixel"]) for name, entry in kernels.items()):
        image.plot(x, y, "o", markersize=9, markerfacecolor="none", markeredgewidth=2)
        image.annotate(name, (x, y), xytext=(6, -6), textcoords="offset points", color="yellow", fontsize=9)
    image.set_title("noisy input")
    image.axis("off")
    for row, name in enumerate(names):
        for c, component in enumerate(("diffuse", "specular")):
            entry = kernels[name]["kernels"][component]
            kernel = entry["kernel"]
            colour = entry["colour"]
            shown = colour / max(float(np.percentile(colour, 99)), 1e-6)
            panels = [(metrics.ldr(shown), f"{name}: {component} neighbourhood", None),
                      (kernel, f"{component} kernel", "linear"),
                      (np.log10(np.maximum(kernel, 1e-8)), f"{component} kernel, log10", "log")]
            for p, (data, title, scale) in enumerate(panels):
                ax = figure.add_subplot(grid[row, 1 + 3 * c + p])
                ax.imshow(data, cmap=None if scale is None else "magma", interpolation="nearest",
                          vmin=-8 if scale == "log" else None)
                ax.set_title(title, fontsize=8)
                ax.axis("off")
    figure.tight_layout()
    with atomic_output(path, ".tmp.png") as tmp:
        figure.savefig(tmp, dpi=90)
    plt.close(figure)


def parse_pixels(text: str) -> dict[str, tuple[int, int]]:
    pixels = {}
    for item in filter(None, (s.strip() for s in text.split(";"))):
        try:
            y, x = (int(v) for v in item.split(","))
        except ValueError:
            raise KpcnError(f"--pixels: '{item}' is not y,x") from None
        pixels[f"({y},{x})"] = (y, x)
    return pixels


def main(command: Command, arguments: list[str]) -> int:
    if not command.input:
        raise KpcnError("--input=NOISY.exr is required")
    layers = exr.read_buffers(command.input).layers
    model, config = denoiser.load_model(command.weights, "float32")
    if config.model != "KPCN":
        raise KpcnError(f"{command.weights}: a {config.model}, which predicts colours, not kernels")
    height, width = layers["diffuse"].shape[:2]
    pixels = parse_pixels(command.pixels) if command.pixels else pick_pixels(layers)
    for name, (y, x) in pixels.items():
        if not (0 <= y < height and 0 <= x < width):
            raise KpcnError(f"--pixels: {name} is outside the {width}x{height} frame {command.input}")
    kernels = {name: {"pixel": (y, x), "kernels": kernel_at(model, config, layers, y, x)}
               for name, (y, x) in pixels.items()}
    draw(layers, kernels, command.output)
    print(f"wrote {command.output}: " + ", ".join(f"{n} at {p}" for n, p in pixels.items()))
    return 0


if __name__ == "__main__":
    sys.exit(COMMAND.run(main, sys.argv))
