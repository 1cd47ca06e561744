"""The sampled closed loop around the plant itself: steady states and linearizations.

The design checks of design.py close the loop around the nominal chain y^(r) = b u; the functions
here work on the plant's own equations (the simulated plant where the plant file has one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .design import Design
from .reference import make_integrator, output_function, plant_function
from .spec import PlantSpec
from .verify import law_linearization


def steady_state(plant: PlantSpec, command: float, x_guess: np.ndarray, u_guess: float) -> tuple[np.ndarray, float]:
    """(x*, u*) with f(x*) + g(x*) u* = 0 and h(x*) = command (Newton, from the guess)."""
    n = len(plant.states)
    xdot, output = plant_function(plant, simulated=True), output_function(plant, simulated=True)
    unknown = ca.MX.sym("unknown", n + 1)
    equations = ca.vertcat(xdot(unknown[:n], unknown[n]), output(unknown[:n]) - command)
    solver = ca.rootfinder("steady_state", "newton", {"x": unknown, "g": equations})
    solution = np.array(solver(np.concatenate((x_guess, [u_guess])), [])).ravel()
    return solution[:n], float(solution[n])


def loop_linearization(plant: PlantSpec, design: Design, x: np.ndarray, u: float) -> np.ndarray:
    """Transition matrix of the sampled closed loop (plant over one sample, ZOH, and the reference
    law), linearized at the steady state (x, u); state [plant x, law state]."""
    simulation = plant.simulation
    plant_step = make_integrator(plant, design.sample_time, simulation.integrator, simulation.substeps,
                                 simulated=True)
    output = output_function(plant, simulated=True)
    xs, us = ca.MX.sym("x", len(plant.states)), ca.MX.sym("u")
    jacobians = ca.Function("plant_jacobians", [xs, us], [ca.jacobian(plant_step(xs, us), xs),
                                                          ca.jacobian(plant_step(xs, us), us),
                                                          ca.jacobian(output(xs), xs)])
    fx, fu, hx = (np.array(m, dtype=float) for m in jacobians(x, u))
    a, b, c, d = law_linearization(design)
    by, dy = b[:, :1], d[:, :1]                  # the law's response to y (r is held)
    return np.block([[fx + fu @ dy @ hx, fu @ c], [by @ hx, a]])


@dataclass(frozen=True)
class Mode:
    """The dominant eigenvalue of a sampled loop, per sample and per second."""
    spectral_radius: float
    growth_rate: float         # ln|lambda| / Ts [1/s]
    frequency: float           # |arg lambda| / Ts [rad/s]


def dominant_mode(matrix: np.ndarray, sample_time: float) -> Mode:
    """The eigenvalue of largest modulus of a sampled loop's transition matrix."""
    eigenvalues = np.linalg.eigvals(matrix)
    top = eigenvalues[np.argmax(np.abs(eigenvalues))]
    return Mode(float(abs(top)), math.log(abs(top)) / sample_time, abs(float(np.angle(top))) / sample_time)
