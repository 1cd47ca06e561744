"""toolchain.metrics against textbook step responses and signals built with known figures.

(measured_growth on a growing oscillation and the time to 90 % are tested in test_verify.py.)
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from toolchain.metrics import (dominant_frequency, itae, overshoot, rise_time, settling_time, steady_state_error,
                               step_metrics)

TAU, DT = 0.2, 1e-4


def first_order_step(duration: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0, duration, DT)
    return t, 1 - np.exp(-t / TAU)


def test_step_metrics_of_a_first_order_step():
    """y = 1 - exp(-t/tau): 10-90 % rise tau ln 9, 2 % settling tau ln 50 (textbook)."""
    t, y = first_order_step()
    m = step_metrics(t, y, 1.0, y)
    assert m.rise_time == pytest.approx(TAU * math.log(9), abs=2 * DT)
    assert m.settling_time == pytest.approx(TAU * math.log(50), abs=2 * DT)
    assert m.overshoot == 0 and m.tracking_rms == 0
    assert m.steady_state_error == pytest.approx(np.mean(np.exp(-t[-len(t) // 10:] / TAU)), rel=1e-9)
    assert math.isnan(step_metrics(t, y, 1.0).tracking_rms)


def test_time_to_a_fraction_of_the_step():
    """The default rise time runs from the start to 90 %: tau ln 10; 0 -> 63.2 % is tau."""
    t, y = first_order_step()
    assert rise_time(t, y, 1.0) == pytest.approx(TAU * math.log(10), abs=2 * DT)
    assert rise_time(t, y, 1.0, high=1 - math.exp(-1)) == pytest.approx(TAU, abs=2 * DT)


def test_step_metrics_overshoot_of_a_second_order_step():
    """Peak overshoot exp(-pi zeta / sqrt(1 - zeta^2)) (textbook)."""
    zeta, wn, dt = 0.3, 20.0, 1e-5
    t = np.arange(0, 2, dt)
    wd = wn * math.sqrt(1 - zeta ** 2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))
    m = step_metrics(t, 2.0 + 0.5 * y, 2.5)          # offset and scaled: the metrics are relative
    assert m.overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), rel=1e-4)


def test_a_falling_step_is_measured_like_a_rising_one():
    """The mirror image of the first-order step (from 1 down to 0) has the same rise, settling, overshoot."""
    t, y = first_order_step()
    rising, falling = step_metrics(t, y, 1.0), step_metrics(t, 1.0 - y, 0.0)
    assert falling.rise_time == rising.rise_time and falling.settling_time == rising.settling_time
    assert falling.overshoot == rising.overshoot == 0
    assert falling.steady_state_error == pytest.approx(-rising.steady_state_error, rel=1e-12)


def test_settling_is_the_last_entry_into_the_band():
    """0 until t = 0.3, 1.1 (outside the 2 % band) until 0.5, then 1.01 (inside): settled at 0.5;
    the same with one sample outside at the end never settles."""
    t = np.arange(100) * 0.01
    y = np.where(t < 0.295, 0.0, np.where(t < 0.495, 1.1, 1.01))
    assert settling_time(t, y, 1.0) == pytest.approx(0.5)
    y[-1] = 1.1
    assert settling_time(t, y, 1.0) is None


def test_overshoot_and_steady_state_error_of_a_hand_made_response():
    """Up to 1.3 (30 % over a unit step), then at 0.98 for the last 20 % of the run."""
    y = np.concatenate((np.linspace(0, 1.3, 40), np.linspace(1.3, 0.98, 40), np.full(20, 0.98)))
    assert overshoot(y, 1.0) == pytest.approx(0.3, rel=1e-12)
    assert steady_state_error(y, 1.0) == pytest.approx(0.02, rel=1e-12)


def test_itae_of_a_first_order_step_is_its_integral():
    """The error exp(-t/tau) over [0, T]: integral of t exp(-t/tau) = tau^2 (1 - (1 + T/tau) exp(-T/tau)).
    Over 15 time constants the rectangle rule's first-order error term, dt/2 (f(0) - f(T)), is about 1e-9 of it."""
    t, y = first_order_step(3.0)
    horizon = len(t) * DT
    expected = TAU ** 2 * (1 - (1 + horizon / TAU) * math.exp(-horizon / TAU))
    assert itae(t, 1.0 - y, DT) == pytest.approx(expected, rel=1e-6)


def test_dominant_frequency_of_a_sine_on_a_ramp():
    """30 rad/s on a linear drift (removed before the spectrum), 2 s at 1 kHz: the padded bins are 0.2 rad/s apart."""
    t = np.arange(2000) * 1e-3
    assert dominant_frequency(0.5 * t + 0.01 * np.sin(30.0 * t), 1e-3) == pytest.approx(30.0, abs=0.2)
