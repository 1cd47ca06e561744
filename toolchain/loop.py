"""The sampled closed loop around the plant itself: steady states and linearizations.

The nominal check of design.py closes the loop around the chain y^(r) = b u; the functions here work
on the plant's own equations: the design model (f, g, h, parameters at nominal values) for the
design check, or the simulated plant (simulation.plant where the plant file has one) for the studies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .design import Design, PlantLinearization, PlantPoint, SampledPlant
from .plant_model import discretize_zoh, make_integrator, output_function, plant_function
from .reference import law_linearization
from .spec import PlantSpec

EQUILIBRIUM_TOLERANCE = 1e-9      # relative residual of f + g u (and of h - y_ref) at an equilibrium
NEWTON_ITERATIONS = 50
NEWTON_STEP_TOLERANCE = 1e-14     # relative: Newton stops when its step is this small
SAME_POINT_TOLERANCE = 1e-9       # relative distance under which two points are one


def steady_state(plant: PlantSpec, command: float, x_guess: np.ndarray, u_guess: float,
                 simulated: bool = True) -> tuple[np.ndarray, float]:
    """(x*, u*) with f(x*) + g(x*) u* = 0 and h(x*) = command, on the simulated plant or, with
    `simulated=False`, on the design model. Newton from the guess, each step the least-squares step of
    smallest norm: where the steady states form a continuum (the pneumatic cylinder's chamber pressures
    at rest) it gives one near the guess. Raises RuntimeError where it does not converge to a root."""
    n = len(plant.states)
    xdot, output = plant_function(plant, simulated=simulated), output_function(plant, simulated=simulated)
    unknown = ca.SX.sym("unknown", n + 1)
    equations = ca.vertcat(xdot(unknown[:n], unknown[n]), output(unknown[:n]) - command)
    point = newton_root(equations, unknown, np.concatenate((np.asarray(x_guess, dtype=float), [float(u_guess)])))
    if point is None:
        raise RuntimeError(f"Newton found no steady state with output {command:g} from the guess")
    return point[:n], float(point[n])


def newton_root(equations: ca.SX, unknown: ca.SX, point: np.ndarray) -> np.ndarray | None:
    """A root of `equations` (in `unknown`) by Newton from `point`, each step the least-squares step of smallest
    norm; None where it does not converge to one (residual within EQUILIBRIUM_TOLERANCE of the linear terms)."""
    newton = ca.Function("steady_state", [unknown], [equations, ca.jacobian(equations, unknown)])
    with np.errstate(over="ignore", invalid="ignore"):    # near the double range the norms are inf: no root
        for _ in range(NEWTON_ITERATIONS):
            residual, jacobian = (np.array(m, dtype=float) for m in newton(point))
            if not (np.all(np.isfinite(residual)) and np.all(np.isfinite(jacobian))):
                break
            step = np.linalg.lstsq(jacobian, -residual.ravel(), rcond=None)[0]
            point = point + step
            if np.linalg.norm(step) <= NEWTON_STEP_TOLERANCE * (1.0 + np.linalg.norm(point)):
                residual, jacobian = (np.array(m, dtype=float) for m in newton(point))
                scale = np.linalg.norm(jacobian) * (1.0 + np.linalg.norm(point))      # the size of the linear terms
                if np.linalg.norm(residual) <= EQUILIBRIUM_TOLERANCE * scale:
                    return point
                break
    return None


def equilibrium_input(f: np.ndarray, g: np.ndarray) -> float | None:
    """The u with f + g u = 0 (least squares), where it vanishes to EQUILIBRIUM_TOLERANCE of the size
    of its terms (|f| + |g| |u|, at least 1: a residual of rounding size is rest); None elsewhere."""
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(g))):
        return None
    u = 0.0 - float(g @ f / (g @ g)) if g @ g > 0 else 0.0           # 0.0 - : no -0.0 at f = 0
    scale = max(1.0, float(np.linalg.norm(f) + np.linalg.norm(g) * abs(u)))
    return u if np.linalg.norm(f + g * u) <= EQUILIBRIUM_TOLERANCE * scale else None


def plant_linearization(plant: PlantSpec, design: Design) -> PlantLinearization:
    """The points where design.py checks the law around the plant itself, each linearized (exact
    Jacobians of the design model, by CasADi) and sampled at the design's sample time (ZOH):

    - the operating point, with the u0 that makes it an equilibrium (f(x0) + g(x0) u0 = 0), if one does;
    - the steady state the simulation's command leads to: Newton on f + g u = 0, h = y_ref from the
      simulation's initial state, y_ref the reference model's steady output for the command (a step
      of value r: y_ref = b_m r / -a_m1). Commands without a final value have no steady state.
    What cannot be linearized is said in `notes`.
    """
    n = len(plant.states)
    xdot, output = plant_function(plant), output_function(plant)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u")
    model = ca.Function("design_model", [x, u], [xdot(x, 0), ca.jacobian(xdot(x, u), u),
                                                  ca.jacobian(xdot(x, u), x), ca.jacobian(output(x), x)])
    evaluate = lambda x_point, u_point: [np.array(m, dtype=float) for m in model(x_point, u_point)]
    points, notes = [], []

    def add(label: str, x_point: np.ndarray, u_point: float) -> None:
        _, g, a, c = evaluate(x_point, u_point)
        if not all(np.all(np.isfinite(m)) for m in (a, g, c)):
            notes.append(f"the design model's Jacobians at the {label} are not finite (a derivative is undefined "
                         f"there): it is not checked")
            return
        ad, bd = discretize_zoh(a, g.ravel(), design.sample_time)
        state = {str(s): float(v) for s, v in zip(plant.states, x_point)}
        points.append(PlantPoint(label, state, float(u_point), SampledPlant(ad, bd, c.ravel())))

    x0 = np.array(plant.x0, dtype=float)
    f0, g0, _, _ = evaluate(x0, 0.0)                   # f + g u is affine in u: g = d(f + g u)/du
    f0, g0 = f0.ravel(), g0.ravel()
    u0 = equilibrium_input(f0, g0)
    if u0 is not None:
        add("operating point", x0, u0)
    else:
        notes.append(f"the operating point is not an equilibrium of the design model (no constant u makes "
                     f"f + g u vanish there, |f(x0)| = {np.linalg.norm(f0):.4g}): it is not checked")
        u0 = 0.0

    target, why = _steady_output(plant, design)
    if target is None:
        notes.append(why)
        return PlantLinearization(tuple(points), tuple(notes))
    start = np.array([plant.simulation.initial_state.get(str(s), plant.operating_point[s]) for s in plant.states])
    try:
        xs, us = steady_state(plant, target, start, u0, simulated=False)
    except RuntimeError:
        notes.append(f"no steady state of the command (y = {target:.6g}) was found: Newton from the simulation's "
                     f"initial state did not converge to one; it is not checked")
        return PlantLinearization(tuple(points), tuple(notes))
    if any(same_point(point, xs, us) for point in points):
        notes.append("the steady state of the command is the operating point")
    else:
        add("steady state of the command", xs, us)
    return PlantLinearization(tuple(points), tuple(notes))


def _steady_output(plant: PlantSpec, design: Design) -> tuple[float | None, str]:
    """(y_ref, "") for a command that settles to a constant, else (None, why not)."""
    simulation = plant.simulation
    if simulation is None:
        return None, "no simulation block: no command, so no steady state of one is checked"
    final_values = {"step": lambda: simulation.reference_value}       # ramp, sine, ... have none
    if simulation.reference_kind not in final_values:
        return None, f"a {simulation.reference_kind} command has no steady state: none is checked"
    return design.reference_gain / -design.reference_coefficients[0] * final_values[simulation.reference_kind](), ""


def same_point(point: PlantPoint, x: np.ndarray, u: float | np.ndarray) -> bool:
    """Whether (x, u) is `point` (u: a vector for a MIMO point), to SAME_POINT_TOLERANCE."""
    here = np.concatenate((list(point.state.values()), np.atleast_1d(point.input)))
    there = np.concatenate((x, np.atleast_1d(u)))
    return bool(np.linalg.norm(here - there) <= SAME_POINT_TOLERANCE * (1.0 + np.linalg.norm(here)))


def loop_linearization(plant: PlantSpec, design: Design, x: np.ndarray, u: float) -> np.ndarray:
    """Transition matrix of the sampled closed loop (simulated plant over one sample, ZOH, and the
    reference law), linearized at the steady state (x, u); state [plant x, law state]."""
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
