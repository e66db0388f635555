"""Test helpers: random buffer layers (every layer of format §1, random but plausible)."""

import numpy as np


def random_layers(height, width, seed=0):
    """Every format §1 layer, random but plausible: default = diffuse + specular."""
    rng = np.random.default_rng(seed)
    f = lambda *shape: rng.random((height, width) + shape, dtype=np.float32)  # noqa: E731
    diffuse = 2 * f(3)
    specular = 5 * f(3) ** 4
    normal = rng.normal(size=(height, width, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    layers = {
        "default": diffuse + specular,
        "diffuse": diffuse,
        "specular": specular,
        "albedo": f(3),
        "normal": normal,
        "depth": 10 * f(1),
    }
    for name in list(layers):
        layers[name + "Variance"] = 0.1 * f(1)
    return layers
