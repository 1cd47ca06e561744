"""Measurements on a simulated run: step-response figures, ITAE, and the growth of an oscillation.

All work on sampled arrays (t, y, ...) as simulate returns them, so they apply to any run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RISE_BAND = (0.1, 0.9)        # the textbook rise time: from 10 % to 90 % of the step
SETTLING_BAND = 0.02          # settled: within 2 % of the step for good
FINAL_WINDOW = 0.1            # steady state: the mean over the last 10 % of the run


def _progress(y: np.ndarray, command: float) -> np.ndarray:
    """The fraction of the step from y[0] to `command` that y has covered at each sample."""
    return (y - y[0]) / (command - y[0])


def rise_time(t: np.ndarray, y: np.ndarray, command: float, low: float = 0.0, high: float = 0.9) -> float | None:
    """Time from the first sample where y has covered `low` of the step from y[0] to `command` to
    the first where it has covered `high`; None if it never does. The default is the time to 90 %."""
    progress = _progress(y, command)
    first_low, first_high = (np.flatnonzero(progress >= level) for level in (low, high))
    return float(t[first_high[0]] - t[first_low[0]]) if first_high.size else None


def settling_time(t: np.ndarray, y: np.ndarray, command: float, band: float = SETTLING_BAND) -> float | None:
    """The first t_k from which y stays within `band` of the step around `command`; None if it
    is still outside at the last sample."""
    outside = np.flatnonzero(np.abs(y - command) > band * abs(command - y[0]))
    if not outside.size:
        return float(t[0])
    return float(t[outside[-1] + 1]) if outside[-1] + 1 < len(t) else None


def overshoot(y: np.ndarray, command: float) -> float:
    """How far y goes past `command`, as a fraction of the step from y[0] (0 if it never does)."""
    return float(max(0.0, np.max(_progress(y, command)) - 1.0))


def steady_state_error(y: np.ndarray, command: float, window: float = FINAL_WINDOW) -> float:
    """command - the mean of y over the last `window` fraction of the run."""
    return float(command - np.mean(y[int(len(y) * (1 - window)):]))


def itae(t: np.ndarray, error: np.ndarray, sample_time: float) -> float:
    """The integral of t |error| dt (rectangle rule)."""
    return float(np.sum(t * np.abs(error)) * sample_time)


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures of y from y(0) towards the command (times in s, errors in the output's unit)."""
    rise_time: float | None          # RISE_BAND of the step; None if its top is never reached
    overshoot: float                 # (max y - command) / step, >= 0
    settling_time: float | None      # from which y stays within SETTLING_BAND of the step; None if never
    steady_state_error: float        # command - mean y over the last FINAL_WINDOW of the run
    tracking_rms: float              # rms of y - y_m (NaN without y_m)


def step_metrics(t: np.ndarray, y: np.ndarray, command: float, y_m: np.ndarray | None = None) -> StepMetrics:
    """The StepMetrics of y(t) from y[0] towards `command`; the rms against y_m when given (else NaN)."""
    rms = float(np.sqrt(np.mean((y - y_m) ** 2))) if y_m is not None else math.nan
    return StepMetrics(rise_time(t, y, command, *RISE_BAND), overshoot(y, command), settling_time(t, y, command),
                       steady_state_error(y, command), rms)


@dataclass(frozen=True)
class Growth:
    """The growth of an oscillating error measured over a long run."""
    seconds: np.ndarray        # start of each one-second window
    amplitude: np.ndarray      # half the range of the error in each window
    window: tuple[float, float]    # where the growth was fitted [s]
    growth_rate: float         # least-squares slope of ln(amplitude) [1/s]
    frequency: float           # dominant frequency of the error in the fitted window [rad/s]
    final_amplitude: float     # max |error| over the last 10 s


def measured_growth(error: np.ndarray, sample_time: float) -> Growth:
    """The growth of an oscillating error sampled every `sample_time`: fitted from the quietest
    second after the transient (t >= 2 s) to the first second where the amplitude (half the range
    within the second) exceeds a tenth of its value over the last 10 s."""
    per_second = int(round(1.0 / sample_time))
    windows = len(error) // per_second
    amplitude = np.array([np.ptp(error[k * per_second:(k + 1) * per_second]) / 2 for k in range(windows)])
    final = float(np.max(np.abs(error[-10 * per_second:])))
    start = 2 + int(np.argmin(amplitude[2:]))
    above = np.flatnonzero(amplitude[start:] > final / 10)
    end = start + int(above[0]) if above.size else windows - 1
    seconds = np.arange(windows, dtype=float)
    slope = float(np.polyfit(seconds[start:end + 1], np.log(amplitude[start:end + 1]), 1)[0])
    return Growth(seconds, amplitude, (float(start), float(end + 1)), slope,
                  dominant_frequency(error[start * per_second:(end + 1) * per_second], sample_time), final)


def dominant_frequency(signal: np.ndarray, sample_time: float) -> float:
    """The frequency [rad/s] of the largest peak of the detrended, Hann-windowed, 16-fold padded spectrum."""
    samples = np.arange(len(signal))
    detrended = signal - np.polyval(np.polyfit(samples, signal, 1), samples)
    padded = 16 * len(signal)
    spectrum = np.abs(np.fft.rfft(detrended * np.hanning(len(signal)), padded))
    return float(2 * np.pi * np.fft.rfftfreq(padded, sample_time)[np.argmax(spectrum)])
