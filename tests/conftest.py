"""Shared test helpers: the repository root on sys.path, and random buffer layers."""

import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def random_layers(height, width, seed=0):
    """Every SPEC section 1 layer, random but plausible: default = diffuse + specular."""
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


@pytest.fixture
def layers():
    return random_layers(7, 9, seed=1)
