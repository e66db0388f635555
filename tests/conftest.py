"""Test set-up: the repository root on sys.path, Mitsuba before TensorFlow, the `layers` fixture."""

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from helpers import random_layers  # noqa: E402

# Mitsuba's LLVM backend must be initialised before TensorFlow is imported (renderer.mitsuba).
import renderer  # noqa: E402

renderer.mitsuba()


@pytest.fixture
def layers():
    return random_layers(7, 9, seed=1)


def pytest_configure(config):
    # run by default; `-m "not slow"` leaves them out (each says how long it takes)
    config.addinivalue_line("markers", "slow: one of the slowest tests, 9-170 s each on the 2-core CPU")
