"""Shared helpers for the tests."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from toolchain.design import Design, DesignChecks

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


def paper_design(**changes) -> Design:
    """The design of Lee and Chang, Sec. 4, built directly (ERRATA.md: b_m = -a_m1 = 4): r = 2,
    Ts = 1 ms, a_m = (-4, -2), b_hat = 4, L = 10 ms, K = (-100, -1000), alpha = 0.8, L* = 1 ms."""
    checks = DesignChecks(region={}, b_ratio_min=0.25, b_ratio_max=1.0, stable_ratio_interval=None,
                          spectral_radius_max=0.0, zero_dynamics="minimum_phase", failures=())
    values = dict(name="third_order", plant_file="plants/third_order.yaml", relative_degree=2, sample_time=0.001,
                  reference_coefficients=(-4.0, -2.0), reference_gain=4.0, b_hat=4.0, tdc_delay_samples=10,
                  tdo_gains=(-100.0, -1000.0), alpha=0.8, tdo_delay_samples=1, input_limits=None,
                  precision="double", checks=checks)
    values.update(changes)
    return Design(**values)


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
