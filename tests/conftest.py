"""Shared helpers for the tests."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "plants"

MINIMAL = """\
name: demo
states: [x1, x2]
inputs: [u]
outputs: [y]
f: [x2, -x1]
g: [0, 1]
h: [x1]
"""


@pytest.fixture
def plant_file(tmp_path):
    """Write plant text to a file and return its path."""
    def write(text: str, name: str = "plant.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path
    return write


# Hypothesis budgets. `make test` uses "default" (a few thousand examples across the fuzz tests);
# `make fuzz` sets IOL_GEN_FUZZ=1 for "fuzz" (about 25 times more). HYPOTHESIS_PROFILE names
# a profile directly. Fuzz tests scale their example counts from settings().max_examples.
from hypothesis import HealthCheck, settings  # noqa: E402

# "default" is derandomized: make test (and CI) runs the same examples every time; make fuzz explores.
settings.register_profile("default", max_examples=200, deadline=None, print_blob=True, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.register_profile("fuzz", max_examples=5000, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE")
                      or ("fuzz" if os.environ.get("IOL_GEN_FUZZ") == "1" else "default"))
