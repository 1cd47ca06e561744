"""The MIMO loop around the plant itself: the ideal run, steady states and linearizations (m inputs, m outputs).

As toolchain.loop does for one input: the design model (f, the columns g_j, h, parameters at nominal values)
linearized with exact Jacobians at the operating point and at the steady state of the command, sampled (ZOH),
for the check of toolchain.mimo.design; and the ideal run whose states make the default check region.
"""
from __future__ import annotations

from typing import Protocol, Sequence

import casadi as ca
import numpy as np

from ..commands import command, initial_state
from ..design import PlantLinearization, PlantPoint, SampledPlant
from ..errors import PlantError
from ..figures import snapped
from ..loop import EQUILIBRIUM_TOLERANCE, newton_root, same_point
from ..plant_model import discretize_zoh, output_function, plant_function
from ..region import RUN_NODES, ReferenceDesign, rk4_function, run_steps
from ..spec import PlantSpec, channel_simulation


class ChannelDesigns(Protocol):
    """What the MIMO ideal run and linearization read of a design (toolchain.mimo.design.MimoDesign has it): the
    sample time, and per output the reference model of a single-input design."""

    @property
    def sample_time(self) -> float: ...

    @property
    def channels(self) -> Sequence[ReferenceDesign]: ...


def equilibrium_inputs(f: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    """The u (m) with f + G u = 0 (least squares, G (n, m)), where it vanishes to EQUILIBRIUM_TOLERANCE of the size
    of its terms (|f| + |G| |u|, at least 1); None elsewhere. An entry that is rounding noise next to the others
    (toolchain.figures.snapped: 3e-16 beside 6, its digits the BLAS kernel's) is 0, so every machine starts alike."""
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(g))):
        return None
    u = np.array(snapped(np.linalg.lstsq(g, -f, rcond=None)[0] + 0.0))    # + 0.0: no -0
    scale = max(1.0, float(np.linalg.norm(f) + np.linalg.norm(g, 2) * np.linalg.norm(u)))
    return u if np.linalg.norm(f + g @ u) <= EQUILIBRIUM_TOLERANCE * scale else None


def mimo_steady_state(plant: PlantSpec, commands: np.ndarray, x_guess: np.ndarray,
                      u_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(x*, u*) of the design model with f(x*) + G(x*) u* = 0 and h(x*) = commands (m): Newton from the guess
    (toolchain.loop.newton_root); None where it does not converge."""
    n, m = len(plant.states), len(plant.inputs)
    unknown = ca.SX.sym("unknown", n + m)
    equations = ca.vertcat(plant_function(plant)(unknown[:n], unknown[n:]),
                           output_function(plant)(unknown[:n]) - ca.DM(commands))
    point = newton_root(equations, unknown, np.concatenate((x_guess, u_guess)).astype(float))
    return None if point is None else (point[:n], point[n:])


def mimo_plant_linearization(plant: PlantSpec, design: ChannelDesigns) -> PlantLinearization:
    """The points where the MIMO law is checked around the plant itself, each linearized (x' = A x + B u,
    y = C x: A = d(f + G u)/dx at (x*, u*), B = G(x*) with one column per input, C = dh/dx) and sampled at the
    design's sample time (ZOH, column by column):

    - the operating point, with the u0 (least squares) that makes it an equilibrium, if one does;
    - the steady state the simulation's step command leads to: Newton on f + G u = 0, h = y_ref from the
      simulation's initial state, y_ref_i = b_mi r_i / -a_mi,1 (each reference model's steady output).
    What cannot be linearized is said in `notes`.
    """
    n, m = len(plant.states), len(plant.inputs)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    xdot, y = plant_function(plant)(x, u), output_function(plant)(x)
    model = ca.Function("design_model", [x, u], [ca.substitute(xdot, u, ca.DM.zeros(m)), ca.jacobian(xdot, u),
                                                  ca.jacobian(xdot, x), ca.jacobian(y, x)])
    evaluate = lambda x_point, u_point: [np.array(value, dtype=float) for value in model(x_point, u_point)]
    points, notes = [], []

    def add(label: str, x_point: np.ndarray, u_point: np.ndarray) -> None:
        _, g, a, c = evaluate(x_point, u_point)
        if not all(np.all(np.isfinite(matrix)) for matrix in (a, g, c)):
            notes.append(f"the design model's Jacobians at the {label} are not finite (a derivative is undefined "
                         f"there): it is not checked")
            return
        columns = [discretize_zoh(a, g[:, j], design.sample_time) for j in range(m)]
        ad, bd = columns[0][0], np.column_stack([column for _, column in columns])
        state = {str(s): float(v) for s, v in zip(plant.states, x_point)}
        points.append(PlantPoint(label, state, tuple(float(v) for v in u_point), SampledPlant(ad, bd, c)))

    x0 = np.array(plant.x0, dtype=float)
    f0, g0, _, _ = evaluate(x0, np.zeros(m))
    u0 = equilibrium_inputs(f0.ravel(), g0)
    if u0 is not None:
        add("operating point", x0, u0)
    else:
        notes.append(f"the operating point is not an equilibrium of the design model (no constant u makes "
                     f"f + G u vanish there, |f(x0)| = {np.linalg.norm(f0):.4g}): it is not checked")
        u0 = np.zeros(m)

    simulation = plant.simulation
    if simulation is None:
        notes.append("no simulation block: no command, so no steady state of one is checked")
        return PlantLinearization(tuple(points), tuple(notes))
    if simulation.reference_kind != "step":
        notes.append(f"a {simulation.reference_kind} command has no steady state: none is checked")
        return PlantLinearization(tuple(points), tuple(notes))
    steps = [channel_simulation(simulation, i).reference_value for i in range(m)]
    targets = np.array([c.reference_gain / -c.reference_coefficients[0] * step
                        for c, step in zip(design.channels, steps)])
    found = mimo_steady_state(plant, targets, initial_state(plant), u0)
    if found is None:
        notes.append(f"no steady state of the command (y = ({', '.join(f'{t:.6g}' for t in targets)})) was found: "
                     f"Newton from the simulation's initial state did not converge to one; it is not checked")
    elif any(same_point(point, *found) for point in points):
        notes.append("the steady state of the command is the operating point")
    else:
        add("steady state of the command", *found)
    return PlantLinearization(tuple(points), tuple(notes))


def mimo_ideal_run(plant: PlantSpec, design: ChannelDesigns) -> np.ndarray | str:
    """The states of the ideal run (one row per step, the initial state first), or why there is none: the design
    model under u = b(x)^-1 (v - a(x)), v_i = sum_j a_mi,j y_i^(j-1) + b_mi r_i, so that every output obeys its
    reference model; the simulation block's command per output, RK4 as toolchain.region.ideal_run."""
    simulation = plant.simulation
    if simulation is None:
        return "no simulation block, so no command to run"
    steps = run_steps(simulation, design.sample_time, [c.reference_coefficients for c in design.channels])
    if isinstance(steps, str):
        return steps
    steps, step = steps
    n, m = len(plant.states), len(design.channels)
    x, u, r = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("r", m)
    try:
        xdot, outputs = plant_function(plant)(x, u), output_function(plant)(x)
    except PlantError as exc:
        return f"the design model cannot be evaluated: {exc.message}"
    f, g = ca.substitute(xdot, u, ca.DM.zeros(m)), ca.jacobian(xdot, u)
    a, b, v = [], [], []
    for i, channel in enumerate(design.channels):
        derivatives = [outputs[i]]
        for _ in range(channel.relative_degree):
            derivatives.append(ca.jtimes(derivatives[-1], x, f))
            if ca.Function("size", [x], [derivatives[-1]]).n_nodes() > RUN_NODES:
                return f"the output's derivatives have more than {RUN_NODES} nodes"
        a.append(derivatives.pop())
        b.append(ca.jacobian(derivatives[-1], x) @ g)
        v.append(sum(a_m * y for a_m, y in zip(channel.reference_coefficients, derivatives))
                 + channel.reference_gain * r[i])
    law = ca.solve(ca.vertcat(*b), ca.vertcat(*v) - ca.vertcat(*a))
    rk4 = rk4_function(ca.Function("ideal", [x, r], [f + g @ law]), x, r, step)
    start = initial_state(plant)
    y0 = np.array(output_function(plant)(start), dtype=float).ravel()
    commands = np.array([command(channel_simulation(simulation, i), step, steps, y0[i]) for i in range(m)])
    states = np.vstack(([start], np.array(rk4.mapaccum("ideal_run", steps)(start, commands), dtype=float).T))
    if not np.all(np.isfinite(states)):
        return "it leaves the range of doubles (b(x) turns singular on the way, or the states diverge)"
    return states
