"""Shared test helpers: the repository root on sys.path, and random buffer layers."""

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from stability import random_layers  # noqa: E402,F401  (every SPEC layer, random but plausible)

# Mitsuba's LLVM backend must be initialised before TensorFlow is imported (render.mitsuba).
import render  # noqa: E402

render.mitsuba()


@pytest.fixture
def layers():
    return random_layers(7, 9, seed=1)
