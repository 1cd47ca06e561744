"""The simulation block's command and start: the command r_k at the sample times (step, ramp, sine, square, or
samples from a CSV, starting from the initial output), how far it moves, and the initial state over the
operating point. The ideal run of the check region, the simulation and the sweeps all run from these.
"""
from __future__ import annotations

import numpy as np

from .spec import PlantSpec, SimulationSpec

TIME_SLACK = 1e-9          # of a sample: a command time that close to t_k counts as reached at t_k


def initial_state(plant: PlantSpec) -> np.ndarray:
    """simulation.initial_state over the operating point."""
    given = plant.simulation.initial_state if plant.simulation else {}
    return np.array([given.get(s.name, plant.operating_point[s]) for s in plant.states], dtype=float)


def command(simulation: SimulationSpec, sample_time: float, samples: int, y0: float) -> np.ndarray:
    """r_k at t_k = k Ts for simulation.reference, starting from the initial output y0:
    step: y0 before `time`, `value` from then on; ramp: y0 + slope t; sine: y0 + A sin(2 pi f t);
    square: y0 + A over the first half of each period, y0 - A over the second; samples: the value of
    the CSV's last row with t_i <= t_k (zero-order hold; the last value after the last row)."""
    t = np.arange(samples) * sample_time
    reached = t + TIME_SLACK * sample_time
    kind, amplitude = simulation.reference_kind, simulation.reference_amplitude
    if kind == "step":
        return np.where(reached >= simulation.reference_time, simulation.reference_value, y0)
    if kind == "ramp":
        return y0 + simulation.reference_slope * t
    if kind == "sine":
        return y0 + amplitude * np.sin(2.0 * np.pi * simulation.reference_frequency * t)
    if kind == "square":
        first_half = np.mod(reached, simulation.reference_period) < simulation.reference_period / 2.0
        return y0 + np.where(first_half, amplitude, -amplitude)
    times, values = (np.array(column) for column in zip(*simulation.reference_samples))
    return values[np.searchsorted(times, reached, side="right") - 1]


def command_range(simulation: SimulationSpec, y0: float) -> float:
    """How far the command moves: |value - y0| (step), |slope| duration (ramp), 2 |A| (sine, square),
    max - min of the CSV's values (samples)."""
    kind = simulation.reference_kind
    if kind == "step":
        return abs(simulation.reference_value - y0)
    if kind == "ramp":
        return abs(simulation.reference_slope) * simulation.duration
    if kind in ("sine", "square"):
        return 2.0 * abs(simulation.reference_amplitude)
    return float(np.ptp([r for _, r in simulation.reference_samples]))
