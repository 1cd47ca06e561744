"""The check region of check 1 (docs/design-checks.md): the states over which b(x)/b_hat is sampled.

The plant file's `design.check_region` where it gives one: a box. Otherwise a default in the plant's own
units: the states the design model visits in the **ideal run**, the loop the law approximates, in which the
output follows the reference model exactly (u = (v - a(x)) / b(x), v = sum_i a_mi y^(i-1) + b_m r), under
the simulation block's command from its initial state; each of its states, and the operating point, moved
by up to REGION_MARGIN of each state's range over the run (a tube around the run, not the box around it,
which would hold combinations of states the run never comes near: the interacting tanks' equal levels,
where b(x) is singular). Without a command (no simulation block), or where the ideal run cannot be
computed, the box of the operating point and the initial state, widened alike (a state that does not move
by REGION_MARGIN of its value). The run is a fixed-step RK4 in one CasADi call: deterministic, a few
hundredths of a second for the plants in plants/; it is remembered per plant and reference model, so that
`tune`'s candidates share it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from itertools import product
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from .commands import command, initial_state
from .errors import PlantError
from .plant_model import output_function, plant_function
from .spec import PlantSpec

REGION_MARGIN = 0.25          # the default: the ideal run's states moved by up to this fraction of each state's range
RUN_STEPS = 20_000            # the ideal run takes at most this many RK4 steps (of the sample time, or longer) ...
RUN_RESOLUTION = 0.5          # ... each at most this over the reference model's fastest pole (|p| h)
RUN_NODES = 100_000           # the output's derivatives in CasADi: no run beyond this many expression nodes
RUN_POINTS = 500              # states of the run the tube is sampled around (evenly spaced, both ends) ...
CORNER_STATES = 6             # ... each with its 2n neighbours along the axes and its 2^n corners (n <= this) ...
TUBE_RANDOM = 64              # ... or this many seeded random points in its box (n > CORNER_STATES)
REMEMBERED_RUNS = 64
GRID_POINTS = 4096            # a box is sampled on at most this many grid points ...
RANDOM_POINTS = 1000          # ... plus this many uniform random points
RANDOM_SEED = 0
AXIS_POINTS = 257             # points on each axis through a box's centre, to name the state where b(x) is bad
PROBES = np.concatenate((10.0 ** np.arange(-6, 7), -10.0 ** np.arange(-6, 7)))   # values of a held state tried
GIVEN = "design.check_region"  # Region.source of a box the plant file gives


class ReferenceDesign(Protocol):
    """What the ideal run reads of a design (toolchain.design.Design has it; the region needs no more)."""
    relative_degree: int
    sample_time: float
    reference_coefficients: tuple[float, ...]
    reference_gain: float


BFunction = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class Region:
    """Where check 1 samples b(x): a box, or a tube around the ideal run inside the box it reports."""
    box: Mapping[str, tuple[float, float]]     # state name -> (low, high), in the order of plant.states
    source: str                                # GIVEN, or how the default was made (a phrase)
    points: np.ndarray | None = None           # the tube's points (m, n); None: the box is sampled
    moved: np.ndarray | None = None            # (m, n): the states in which each point is moved off the run

    @property
    def given(self) -> bool:
        return self.source == GIVEN

    def sample(self) -> np.ndarray:
        """The points where b(x) is evaluated."""
        return self.points if self.points is not None else sample_region(list(self.box.values()))

    def offending(self, b_function: BFunction, bad: Callable[[np.ndarray], bool], points: np.ndarray,
                  good: np.ndarray, index: int) -> list[str]:
        """The states whose range holds the bad sampled point points[index]: along the tube, those in which it
        is moved off the run (every state where the run itself passes there); in a box, those along whose
        axis b(x) turns bad from the good point (mask `good`) nearest the box's centre."""
        names = list(self.box)
        if self.points is not None:
            return [names[i] for i in np.flatnonzero(self.moved[index])] or names
        if not good.any():
            return [x for x, (lo, hi) in self.box.items() if hi > lo]
        low, high = (np.array(bound) for bound in zip(*self.box.values()))
        span = np.where(high > low, high - low, 1.0)
        candidates = points[good]
        anchor = candidates[np.argmin(np.abs((candidates - (low + high) / 2) / span).max(axis=1))]
        return bad_axes(self.box, b_function, bad, anchor)


def check_region(plant: PlantSpec, design: Any, run: Callable[..., np.ndarray | str] | None = None) -> Region:
    """The plant file's design.check_region (states not named held at the operating point), or the default
    around `run(plant, design)` (default ideal_run; a MIMO design passes its own), the states of the ideal run
    (one row per step) or why there is none."""
    given = plant.design.check_region if plant.design else None
    if given is not None:
        box = {}
        for x in plant.states:
            x0 = plant.operating_point[x]
            low, high = given.get(str(x), (x0, x0))
            box[str(x)] = (float(low), float(high))
        return Region(box, GIVEN)
    run = (run or ideal_run)(plant, design)
    if isinstance(run, np.ndarray):
        tube = _tube(run, plant.x0)
        if tube is not None:
            points, moved = tube
            source = (f"the states of the ideal run (y following the reference model exactly) under the command "
                      f"for {plant.simulation.duration:g} s, and the operating point, each moved by up to "
                      f"{REGION_MARGIN:.0%} of each state's range over the run: a tube around the run, inside this box")
            return Region(_named(plant, (points.min(axis=0), points.max(axis=0))), source, points, moved)
        run = "its states' range overflows a double"
    points = [plant.x0]
    if plant.simulation is not None:
        points.append([plant.simulation.initial_state.get(str(x), plant.operating_point[x]) for x in plant.states])
    points = np.array(points, dtype=float)
    width = _widths(points)
    start = " and the initial state" if plant.simulation is not None else ""
    source = (f"the box of the operating point{start}, widened by {REGION_MARGIN:.0%} of each state's range or "
              f"value (no ideal run: {run})")
    with np.errstate(over="ignore", invalid="ignore"):
        low, high = points.min(axis=0) - width, points.max(axis=0) + width
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high - low))):
        low = high = np.array(plant.x0, dtype=float)
    return Region(_named(plant, (low, high)), source)


def _named(plant: PlantSpec, bounds: tuple[np.ndarray, np.ndarray]) -> dict[str, tuple[float, float]]:
    return {str(x): (float(lo), float(hi)) for x, lo, hi in zip(plant.states, *bounds)}


def _widths(points: np.ndarray) -> np.ndarray:
    """REGION_MARGIN of each state's range over `points` (of |value| where the state does not move)."""
    low, high = points.min(axis=0), points.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        return REGION_MARGIN * np.where(high > low, high - low, np.abs(low))


def _tube(run: np.ndarray, x0: Sequence[float]) -> tuple[np.ndarray, np.ndarray] | None:
    """The points around RUN_POINTS states of the run and the operating point x0, and which states each is
    moved in; None on overflow."""
    width = _widths(np.vstack((run, [x0])))
    n = width.size
    rows = run[np.unique(np.linspace(0, len(run) - 1, min(len(run), RUN_POINTS)).round().astype(int))]
    rows = np.vstack((rows, [x0]))
    axes = np.concatenate((np.diag(width), -np.diag(width)))
    if n <= CORNER_STATES:
        spread = np.array(list(product((-1.0, 1.0), repeat=n))) * width
    else:
        spread = np.random.default_rng(RANDOM_SEED).uniform(-width, width, (TUBE_RANDOM, n))
    offsets = np.vstack((np.zeros((1, n)), axes, spread))
    with np.errstate(over="ignore", invalid="ignore"):
        points = (rows[:, np.newaxis, :] + offsets[np.newaxis, :, :]).reshape(-1, n)
    if not np.all(np.isfinite(points)):
        return None
    moved = np.broadcast_to(offsets != 0, (len(rows), *offsets.shape)).reshape(-1, n)
    return points, moved


# ---------------------------------------------------------------- the ideal run

_RUNS: dict[tuple, np.ndarray | str] = {}


def ideal_run(plant: PlantSpec, design: ReferenceDesign) -> np.ndarray | str:
    """The states of the ideal run (one row per step, the initial state first), or why there is none.

    The design model (nominal parameters) under u = (v - a(x)) / b(x), v = sum_i a_mi y^(i-1) + b_m r_k: the
    output obeys the reference model, y^(r) = v, from the initial state's own derivatives of y. The command r_k
    is the simulation block's, held over each step; RK4 with the sample time as its step, or duration /
    RUN_STEPS where that is longer. No input limits (the checks are linear)."""
    simulation = plant.simulation
    if simulation is None:
        return "no simulation block, so no command to run"
    key = (plant.f, plant.g, plant.h, tuple(plant.states), plant.x0,
           tuple(sorted((p.name, v) for p, v in plant.parameters.items())),
           tuple(sorted(simulation.initial_state.items())),
           tuple((f.name, getattr(simulation, f.name)) for f in fields(simulation)
                 if f.name not in ("plant", "initial_state", "noise_kind", "noise_amplitude", "noise_seed")),
           design.relative_degree, design.sample_time, design.reference_coefficients, design.reference_gain)
    if key not in _RUNS:
        if len(_RUNS) >= REMEMBERED_RUNS:
            _RUNS.clear()
        _RUNS[key] = _run(plant, design)
    return _RUNS[key]


def _run(plant: PlantSpec, design: ReferenceDesign) -> np.ndarray | str:
    import casadi as ca

    simulation = plant.simulation
    steps = run_steps(simulation, design.sample_time, [design.reference_coefficients])
    if isinstance(steps, str):
        return steps
    steps, step = steps
    x, u, r = ca.SX.sym("x", len(plant.states)), ca.SX.sym("u"), ca.SX.sym("r")
    try:
        xdot = plant_function(plant)(x, u)
        derivatives = [output_function(plant)(x)]
    except PlantError as exc:
        return f"the design model cannot be evaluated: {exc.message}"
    f, g = ca.substitute(xdot, u, 0), ca.jacobian(xdot, u)
    for _ in range(design.relative_degree):
        derivatives.append(ca.jtimes(derivatives[-1], x, f))
        if ca.Function("size", [x], [derivatives[-1]]).n_nodes() > RUN_NODES:
            return f"the output's derivatives have more than {RUN_NODES} nodes"
    a, b = derivatives.pop(), ca.jtimes(derivatives[-1], x, g)
    v = sum(a_m * y for a_m, y in zip(design.reference_coefficients, derivatives)) + design.reference_gain * r
    rk4 = rk4_function(ca.Function("ideal", [x, r], [f + g * (v - a) / b]), x, r, step)
    start = initial_state(plant)
    y0 = float(output_function(plant)(start))
    commands = command(simulation, step, steps, y0).reshape(1, -1)
    states = np.vstack(([start], np.array(rk4.mapaccum("ideal_run", steps)(start, commands), dtype=float).T))
    if not np.all(np.isfinite(states)):
        return "it leaves the range of doubles (b(x) reaches 0 on the way, or the states diverge)"
    return states


def run_steps(simulation, sample_time: float, coefficients: Sequence[Sequence[float]]) -> tuple[int, float] | str:
    """(steps, step) of the ideal run: the sample time, or duration / RUN_STEPS where that is longer; or why
    not, where a step is too long for the fastest pole of the reference models (`coefficients`: a_m1 ... a_mr
    of each)."""
    steps = min(max(1, round(min(simulation.duration / sample_time, RUN_STEPS))), RUN_STEPS)   # inf: no round
    step = sample_time if steps < RUN_STEPS else simulation.duration / RUN_STEPS
    fastest = max(np.max(np.abs(np.roots(np.concatenate(([1.0], [-a for a in reversed(model)])))))
                  for model in coefficients)
    if not fastest * step <= RUN_RESOLUTION:
        return f"its steps of {step:.4g} s are too long for the reference model's pole at {fastest:.4g} rad/s"
    return steps, step


def rk4_function(closed, x, r, step: float):
    """casadi Function 'ideal_step'(x, r): one classical RK4 step of x' = closed(x, r) with r held."""
    import casadi as ca
    k1 = closed(x, r)
    k2 = closed(x + step / 2 * k1, r)
    k3 = closed(x + step / 2 * k2, r)
    k4 = closed(x + step * k3, r)
    return ca.Function("ideal_step", [x, r], [x + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


# ---------------------------------------------------------------- sampling b(x) over the box

def sample_region(box: Sequence[tuple[float, float]]) -> np.ndarray:
    """Points of the box, shape (m, n): its centre, a grid, and seeded uniform random points."""
    low = np.array([lo for lo, _ in box], dtype=float)
    high = np.array([hi for _, hi in box], dtype=float)
    free = np.flatnonzero(high > low)
    centre = (low + high) / 2
    blocks = [centre[np.newaxis, :]]
    if free.size == 0:
        return blocks[0]
    per_axis = int(math.floor(GRID_POINTS ** (1 / free.size) + 1e-9))
    if per_axis >= 3 and per_axis % 2 == 0:
        per_axis -= 1
    if per_axis >= 2:
        axes = np.meshgrid(*(np.linspace(low[i], high[i], per_axis) for i in free), indexing="ij")
        grid = np.tile(centre, (per_axis ** free.size, 1))
        grid[:, free] = np.stack([axis.ravel() for axis in axes], axis=1)
        blocks.append(grid)
    random = np.tile(centre, (RANDOM_POINTS, 1))
    random[:, free] = np.random.default_rng(RANDOM_SEED).uniform(low[free], high[free], (RANDOM_POINTS, free.size))
    blocks.append(random)
    return np.concatenate(blocks)


def bad_axes(box: Mapping[str, tuple[float, float]], b_function: BFunction, bad: Callable[[np.ndarray], bool],
             anchor: np.ndarray) -> list[str]:
    """The free states of the box along whose axis through `anchor` (the others held there) `bad(b values)`
    holds: where b(x) turns infinite or changes sign. Every free state where no single axis shows it."""
    names = list(box)
    free = [i for i, (lo, hi) in enumerate(box.values()) if hi > lo]
    found = []
    for i in free:
        line = np.tile(anchor, (AXIS_POINTS, 1))
        line[:, i] = np.linspace(*box[names[i]], AXIS_POINTS)
        if bad(_b(b_function, line)):
            found.append(names[i])
    return found or [names[i] for i in free]


def held_dependence(box: Mapping[str, tuple[float, float]], b_function: BFunction) -> list[str]:
    """The states the box holds at 0 on which b(x) depends: b at the centre changes when that state alone
    takes any of the values +-1e-6 ... +-1e6 (PROBES)."""
    centre = np.array([(lo + hi) / 2 for lo, hi in box.values()])
    at_centre = _b(b_function, centre[np.newaxis, :])[0]
    found = []
    for i, (name, (lo, hi)) in enumerate(box.items()):
        if lo == hi == 0:
            probes = np.tile(centre, (len(PROBES), 1))
            probes[:, i] = PROBES
            values = _b(b_function, probes)
            if not np.all((values == at_centre) | (np.isnan(values) & np.isnan(at_centre))):
                found.append(name)
    return found


def _b(b_function: BFunction, points: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        return np.broadcast_to(np.asarray(b_function(points), dtype=float), (len(points),))


def region_text(box: Mapping[str, tuple[float, float]]) -> str:
    free = [f"{x} in [{lo:g}, {hi:g}]" for x, (lo, hi) in box.items() if hi > lo]
    fixed = [f"{x} = {lo:g}" for x, (lo, hi) in box.items() if hi == lo]
    return "(" + ", ".join(free + fixed) + ")"
