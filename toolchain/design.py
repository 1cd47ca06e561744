"""TDC/TDO design numbers from the `design` block, and the stability checks of that design (stage 3).

`make_design` turns the plant file's `design` block into the numbers of the discrete algorithm of
ERRATA.md (reference model, TDC, TDO, delays in samples) and checks the design before any code is
generated: the range of b(x)/b_hat over a region of states, the exact discrete-time closed loop of
TDC + TDO on the nominal plant y^(r) = b u, and the zero dynamics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from .dag import DOUBLE_MAX, DOUBLE_MIN
from .spec import PlantSpec

MAX_DELAY_SAMPLES = 250           # the loop check costs about (2 d)^3 per scan point: 250 takes ~30 s
DELAY_TOLERANCE = 1e-9            # relative tolerance for "a whole multiple of sample_time"
POLE_TOLERANCE = 1e-9             # relative: a pole this close to real is real; conjugates match
DEFAULT_REGION_HALF_WIDTH = 1.0   # default check region: operating point +/- this in every state
GRID_POINTS = 4096                # at most this many grid points in the check region ...
RANDOM_POINTS = 1000              # ... plus this many uniform random points
RANDOM_SEED = 0
RATIO_SCAN = (1e-3, 4.0)          # b/b_hat range searched for stable intervals ...
RATIO_SCAN_POINTS = 1000          # ... on this many log-spaced points (about 0.8 % apart)
RATIO_EDGE_TOLERANCE = 1e-9       # relative: bisection stops when an edge is known to this
REGION_RATIO_SAMPLES = 101        # ratios sampled over [b_ratio_min, b_ratio_max]
ZERO_DYNAMICS = ("minimum_phase", "non_minimum_phase", "inconclusive", "none")
PRECISIONS = ("double", "float")
NORMAL_RANGE = {"double": (DOUBLE_MIN, DOUBLE_MAX),                              # nonzero magnitudes the
                "float": (float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max))}   # code can hold

BFunction = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class DesignChecks:
    """What the tool checked about a design before generating code for it."""
    region: Mapping[str, tuple[float, float]]      # state box over which b(x)/b_hat was sampled
    b_ratio_min: float                             # min of b(x)/b_hat over the region
    b_ratio_max: float                             # max of b(x)/b_hat over the region
    stable_ratio_interval: tuple[float, float] | None   # b/b_hat interval (containing 1) where the
                                                        # exact discrete loop is stable; None if 1 is not
    spectral_radius_max: float                     # worst spectral radius for b over [b_min, b_max]
    zero_dynamics: str                             # classification from the analysis
    failures: tuple[str, ...]                      # one sentence per failed check; empty = passed
    stable_ratio_intervals: tuple[tuple[float, float], ...] = ()   # every b/b_hat interval in
                                                        # [0.001, 4] where the loop is stable (added: a
                                                        # working design may be unstable at 1, the paper's is)

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass(frozen=True)
class Design:
    """A complete, validated TDC + TDO design in the discrete form of ERRATA.md."""
    name: str                                      # plant name (C symbol prefix)
    plant_file: str
    relative_degree: int                           # r
    sample_time: float                             # Ts [s]
    reference_coefficients: tuple[float, ...]      # a_m1 ... a_mr
    reference_gain: float                          # b_m
    b_hat: float
    tdc_delay_samples: int                         # d = L / Ts
    tdo_gains: tuple[float, ...]                   # K_1 ... K_r (multiplying zhat_1 - y)
    alpha: float
    tdo_delay_samples: int                         # ds = L* / Ts
    input_limits: tuple[float, float] | None
    precision: str                                 # "double" | "float"
    checks: DesignChecks


# ---------------------------------------------------------------- the design

def make_design(plant: PlantSpec, relative_degree: int, b_function: BFunction, zero_dynamics: str,
                force: bool = False) -> Design:
    """The validated, checked design of `plant`.

    `b_function(points)` evaluates b(x) = L_g L_f^(r-1) h (parameters at nominal values) at the
    rows of `points` (shape (m, n_states), states in `plant.states` order) and returns shape (m,).
    `zero_dynamics` is the analysis' classification.

    A design that cannot be built (wrong lengths, unstable reference model or observer, alpha
    outside (0, 1], b_hat = 0, delays that are not whole multiples of the sample time, unknown
    precision) always raises a PlantError at the offending key. A design whose checks fail (see
    `check_design`) raises a PlantError at `design` listing the failures, unless `force` is set:
    then it is returned with the failures recorded in `design.checks`.
    """
    spec = plant.design
    if spec is None:
        raise plant.error("design", "the plant file has no design block; it is needed to generate a controller")
    if zero_dynamics not in ZERO_DYNAMICS:
        raise ValueError(f"zero_dynamics must be one of {ZERO_DYNAMICS}, got {zero_dynamics!r}")
    if not isinstance(relative_degree, int) or relative_degree < 1:
        raise plant.error("design", f"a controller needs a relative degree r >= 1; "
                                    f"the analysis found {relative_degree!r}")
    r = relative_degree
    model = spec.reference_model

    if model.coefficients is not None:
        coefficients = _check_length(plant, "design.reference_model.coefficients", model.coefficients, r,
                                     "coefficients (a_m1 ... a_mr)")
    else:
        poles = _check_length(plant, "design.reference_model.poles", model.poles, r, "poles")
        coefficients = _coefficients_from_poles(plant, "design.reference_model.poles", poles)
    _check_hurwitz(plant, "design.reference_model", "reference model",
                   _roots_of_monic(tuple(-a for a in reversed(coefficients))))
    gain = model.gain if model.gain is not None else -coefficients[0]

    if spec.tdo.gains is not None:
        gains = _check_length(plant, "design.tdo.gains", spec.tdo.gains, r, "gains (K_1 ... K_r)")
    else:
        poles = _check_length(plant, "design.tdo.poles", spec.tdo.poles, r, "poles")
        gains = tuple(-c for c in _monic_from_poles(plant, "design.tdo.poles", poles))
    _check_hurwitz(plant, "design.tdo", "observer", _roots_of_monic(tuple(-k for k in gains)))

    if not 0 < spec.tdo.alpha <= 1:
        raise plant.error("design.tdo.alpha", f"must satisfy 0 < alpha <= 1, got {spec.tdo.alpha:g}")
    if spec.tdc.b_hat == 0:
        raise plant.error("design.tdc.b_hat", "must not be 0: the controller divides by b_hat")
    if spec.precision not in PRECISIONS:
        raise plant.error("design.precision", f"must be double or float, got {spec.precision!r}")

    unchecked = Design(
        name=plant.name, plant_file=plant.file, relative_degree=r, sample_time=spec.sample_time,
        reference_coefficients=tuple(float(a) for a in coefficients), reference_gain=float(gain),
        b_hat=spec.tdc.b_hat,
        tdc_delay_samples=_delay_samples(plant, "design.tdc.delay", spec.tdc.delay, spec.sample_time),
        tdo_gains=tuple(float(k) for k in gains), alpha=spec.tdo.alpha,
        tdo_delay_samples=_delay_samples(plant, "design.tdo.delay", spec.tdo.delay, spec.sample_time),
        input_limits=spec.input_limits, precision=spec.precision,
        checks=DesignChecks(region={}, b_ratio_min=math.nan, b_ratio_max=math.nan, stable_ratio_interval=None,
                            spectral_radius_max=math.nan, zero_dynamics=zero_dynamics,
                            failures=("not checked yet",)),
    )
    _check_representable(plant, unchecked)
    design = replace(unchecked, checks=check_design(plant, unchecked, b_function, zero_dynamics))
    if design.checks.failures and not force:
        raise plant.error("design", "the design fails its checks:\n  - "
                          + "\n  - ".join(design.checks.failures))
    return design


def _check_length(plant: PlantSpec, key: str, values: Sequence, r: int, what: str) -> tuple:
    if len(values) != r:
        raise plant.error(key, f"has {len(values)} entries; the relative degree is r = {r}, so give {r} {what}")
    return tuple(values)


def _monic_from_poles(plant: PlantSpec, key: str, poles: Sequence[complex]) -> tuple[float, ...]:
    """c_1 ... c_r of prod(s - p_i) = s^r + c_1 s^(r-1) + ... + c_r; complex poles in conjugate pairs."""
    unmatched = list(poles)
    while unmatched:
        p = unmatched.pop(0)
        if abs(p.imag) <= POLE_TOLERANCE * max(1.0, abs(p)):
            continue
        mates = [q for q in unmatched if abs(q - p.conjugate()) <= POLE_TOLERANCE * max(1.0, abs(p))]
        if not mates:
            raise plant.error(key, f"the complex pole {_complex_text(p)} has no conjugate "
                                   f"{_complex_text(p.conjugate())}: complex poles must come in conjugate pairs")
        unmatched.remove(mates[0])
    polynomial = np.poly(np.array(poles, dtype=complex))
    return tuple(float(c.real) for c in polynomial[1:])


def _coefficients_from_poles(plant: PlantSpec, key: str, poles: Sequence[complex]) -> tuple[float, ...]:
    """a_m1 ... a_mr from prod(s - p_i) = s^r - a_mr s^(r-1) - ... - a_m1."""
    return tuple(-c for c in reversed(_monic_from_poles(plant, key, poles)))


def _roots_of_monic(tail: Sequence[float]) -> np.ndarray:
    """Roots of s^r + tail[0] s^(r-1) + ... + tail[r-1]."""
    return np.roots(np.concatenate(([1.0], np.asarray(tail, dtype=float))))


def _check_hurwitz(plant: PlantSpec, key: str, what: str, roots: np.ndarray) -> None:
    bad = [p for p in roots if p.real >= 0]
    if bad:
        raise plant.error(key, f"the {what} is not stable: its poles {', '.join(_complex_text(p) for p in bad)} "
                               f"have real part >= 0 (all poles: {', '.join(_complex_text(p) for p in roots)})")


def code_constants(design: Design) -> tuple[tuple[str, str, float, str], ...]:
    """The numbers the generated code holds: (name, meaning, value, the plant-file key they come from)."""
    tdo_key = "design.tdo.gains" if design.tdo_gains else "design.tdo"
    constants = [("SAMPLE_TIME", "Ts [s]", design.sample_time, "design.sample_time"),
                 ("INV_B_HAT", "1 / b_hat", 1.0 / design.b_hat, "design.tdc.b_hat")]
    constants += [(f"A_M{i}", f"a_m{i}", a, "design.reference_model")
                  for i, a in enumerate(design.reference_coefficients, 1)]
    constants += [("B_M", "b_m", design.reference_gain, "design.reference_model"),
                  ("ALPHA", "alpha", design.alpha, "design.tdo.alpha"),
                  ("ALPHA_B_HAT", "alpha * b_hat", design.alpha * design.b_hat, "design.tdc.b_hat")]
    constants += [(f"K_{i}", f"K_{i}", k, tdo_key) for i, k in enumerate(design.tdo_gains, 1)]
    if design.input_limits is not None:
        constants += [("U_MIN", "lower input limit", design.input_limits[0], "design.input_limits"),
                      ("U_MAX", "upper input limit", design.input_limits[1], "design.input_limits")]
    return tuple(constants)


def _check_representable(plant: PlantSpec, design: Design) -> None:
    """Every constant of the generated code is finite and, unless 0, a normal number of its precision."""
    low, high = NORMAL_RANGE[design.precision]
    for _, meaning, value, key in code_constants(design):
        if not (value == 0 or low <= abs(value) <= high):
            raise plant.error(key, f"gives {meaning} = {value:.6g}, which a {design.precision} cannot hold "
                                   f"(nonzero magnitudes {low:.4g} to {high:.4g}); rescale the design")


def _delay_samples(plant: PlantSpec, key: str, delay: float, sample_time: float) -> int:
    """The delay in whole samples; an error unless it is a whole multiple (>= 1) of the sample time."""
    samples = delay / sample_time
    if samples < 1 - DELAY_TOLERANCE:
        raise plant.error(key, f"{delay:g} s is shorter than one sample time ({sample_time:g} s); "
                               f"the delay must be at least one sample")
    nearest = round(samples)
    if abs(samples - nearest) > DELAY_TOLERANCE * samples:
        near = " or ".join(f"{n * sample_time:.12g} s ({n} samples)"
                           for n in (math.floor(samples), math.ceil(samples)))
        raise plant.error(key, f"{delay:g} s is {samples:.6g} sample times (sample_time = {sample_time:g} s); "
                               f"it must be a whole multiple: the nearest are {near}")
    if nearest > MAX_DELAY_SAMPLES:
        raise plant.error(key, f"{delay:g} s is {nearest} samples, more than the {MAX_DELAY_SAMPLES} the design "
                               f"checks and the ring buffers are bounded to; use a longer sample_time or a "
                               f"shorter delay")
    return int(nearest)


def _complex_text(value: complex) -> str:
    if value.imag == 0:
        return f"{value.real:.4g}"
    return f"{value.real:.4g}{value.imag:+.4g}j"


# ---------------------------------------------------------------- the checks

def check_design(plant: PlantSpec, design: Design, b_function: BFunction, zero_dynamics: str) -> DesignChecks:
    """The three checks of a design; each failure is one sentence in `failures`.

    1. b(x)/b_hat over the check region: `design.check_region` of the plant file (state: [lo, hi];
       states not named stay at the operating point), or by default the operating point +/- 1 in
       every state. Sampled on a grid (at most 4096 points, odd per axis so a symmetric box's
       centre is on it) plus 1000 uniform random points (seed 0). b(x) must be finite there.
    2. The exact discrete closed loop (`closed_loop_matrix`): the intervals of b/b_hat where its
       spectral radius is < 1 (`stable_ratio_intervals`), and the worst spectral radius over the
       sampled b/b_hat range, which must lie inside one stable interval. Linear: input_limits are
       ignored.
    3. The zero dynamics must not be non-minimum-phase.
    """
    region = _check_region(plant)
    points = _sample_region([region[str(x)] for x in plant.states])
    b_values = np.broadcast_to(np.asarray(b_function(points), dtype=float), (len(points),))
    finite = np.isfinite(b_values)
    ratios = b_values[finite] / design.b_hat
    b_ratio_min = float(ratios.min()) if ratios.size else math.nan
    b_ratio_max = float(ratios.max()) if ratios.size else math.nan
    region_text = _region_text(region)
    failures = []

    if not finite.all():
        example = ", ".join(f"{x} = {v:.4g}" for x, v in zip(plant.states, points[np.argmin(finite)]))
        failures.append(f"b(x) is not finite at {np.count_nonzero(~finite)} of {len(points)} sampled points of "
                        f"the check region {region_text} (for example at {example}).")

    radius = _spectral_radius_function(design)
    intervals = stable_ratio_intervals(design)
    spectral_radius_max = math.nan
    if ratios.size:
        scan = _scan_ratios()
        samples = np.concatenate((np.linspace(b_ratio_min, b_ratio_max, REGION_RATIO_SAMPLES),
                                  scan[(scan > b_ratio_min) & (scan < b_ratio_max)]))
        spectral_radius_max = max(radius(q) for q in samples)
        inside = any(lo < b_ratio_min and b_ratio_max < hi for lo, hi in intervals)
        if spectral_radius_max >= 1 or not inside:
            failures.append(f"b(x)/b_hat ranges over [{b_ratio_min:.4g}, {b_ratio_max:.4g}] in the check region "
                            f"{region_text}, but the exact discrete loop is {_stability_text(intervals)} "
                            f"(spectral radius up to {spectral_radius_max:.6g})"
                            f"{_b_hat_hint(design.b_hat, b_ratio_min, b_ratio_max, intervals)}.")

    if zero_dynamics == "non_minimum_phase":
        failures.append("The zero dynamics are non-minimum-phase (an eigenvalue of the linearized zero dynamics "
                        "has positive real part): input/output linearization would make the internal states diverge.")

    return DesignChecks(region=region, b_ratio_min=b_ratio_min, b_ratio_max=b_ratio_max,
                        stable_ratio_interval=next(((lo, hi) for lo, hi in intervals if lo <= 1 <= hi), None),
                        spectral_radius_max=float(spectral_radius_max), zero_dynamics=zero_dynamics,
                        failures=tuple(failures), stable_ratio_intervals=intervals)


def _check_region(plant: PlantSpec) -> dict[str, tuple[float, float]]:
    """state name -> (lo, hi): the plant file's check_region, or the operating point +/- 1."""
    given = plant.design.check_region if plant.design else None
    region = {}
    for x in plant.states:
        x0 = plant.operating_point[x]
        if given is None:
            region[str(x)] = (x0 - DEFAULT_REGION_HALF_WIDTH, x0 + DEFAULT_REGION_HALF_WIDTH)
        else:
            low, high = given.get(str(x), (x0, x0))
            region[str(x)] = (float(low), float(high))
    return region


def _sample_region(box: Sequence[tuple[float, float]]) -> np.ndarray:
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


def _region_text(region: Mapping[str, tuple[float, float]]) -> str:
    free = [f"{x} in [{lo:g}, {hi:g}]" for x, (lo, hi) in region.items() if hi > lo]
    fixed = [f"{x} = {lo:g}" for x, (lo, hi) in region.items() if hi == lo]
    return "(" + ", ".join(free + fixed) + ")"


def _stability_text(intervals: Sequence[tuple[float, float]]) -> str:
    if not intervals:
        return f"stable for no b/b_hat in [{RATIO_SCAN[0]:g}, {RATIO_SCAN[1]:g}]"
    return "stable only for b/b_hat in " + " and ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in intervals)


def _b_hat_hint(b_hat: float, ratio_min: float, ratio_max: float, intervals: Sequence[tuple[float, float]]) -> str:
    """What b_hat would fit, if any (the loop depends on b and b_hat only through b/b_hat)."""
    if ratio_min <= 0:
        return "; b(x) vanishes or has the sign opposite to b_hat there, so no b_hat fits this region"
    if not intervals:
        return ""
    lo, hi = max(intervals, key=lambda interval: interval[1] / interval[0])
    if ratio_max / ratio_min >= hi / lo:
        return (f"; no b_hat fits: b(x) varies by a factor {ratio_max / ratio_min:.4g} over the region, "
                f"the loop tolerates at most {hi / lo:.4g}")
    low, high = sorted((b_hat * ratio_max / hi, b_hat * ratio_min / lo))
    return f"; a b_hat between {low:.4g} and {high:.4g} would fit, or narrow design.check_region"


# ---------------------------------------------------------------- the exact discrete loop

def zoh_integrator_chain(relative_degree: int, sample_time: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of y^(r) = u with state [y, y', ..., y^(r-1)] under a zero-order hold over Ts.

    exp([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, 1]]; the augmented matrix is nilpotent, so its
    exponential is the finite sum of its first r + 1 powers: exact, no truncation.
    """
    r = relative_degree
    augmented = np.eye(r + 1, k=1) * sample_time
    exponential = sum(np.linalg.matrix_power(augmented, k) / math.factorial(k) for k in range(r + 1))
    return exponential[:r, :r], exponential[:r, r]


def closed_loop_matrix(design: Design, b: float) -> np.ndarray:
    """State-transition matrix of TDC + TDO (ERRATA.md) on the nominal plant y^(r) = b u, ZOH, command 0.

    The loop state at sample k, before y_k is measured, is
        [y, y', ..., y^(r-1)]            plant (r)
        [zhat_1, ..., zhat_r]            observer (r)
        [u_{k-1}, ..., u_{k-D}]          applied inputs (D = max(d, ds))
        [w_{k-1}, ..., w_{k-D}]          the observer's estimates of y^(r) (D)
    and x_{k+1} = closed_loop_matrix(design, b) @ x_k. Linear: input_limits are ignored.
    """
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    ts, alpha, b_hat = design.sample_time, design.alpha, design.b_hat
    history = max(d, ds)
    size = 2 * r + 2 * history
    plant, observer = np.arange(r), np.arange(r, 2 * r)
    u_past = 2 * r + np.arange(history)                  # u_past[j] holds u_{k-1-j}
    w_past = 2 * r + history + np.arange(history)        # w_past[j] holds w_{k-1-j}
    unit = np.eye(size)

    # Each signal of sample k as a row vector: signal = row @ x_k.
    e = unit[observer[0]] - unit[plant[0]]
    model = sum(a * unit[observer[i]] for i, a in enumerate(design.reference_coefficients))
    u = unit[u_past[d - 1]] + (-unit[w_past[d - 1]] + model) / b_hat
    w = alpha * (unit[w_past[ds - 1]] - b_hat * unit[u_past[ds - 1]] + b_hat * u) + design.tdo_gains[-1] * e

    ad, bd = zoh_integrator_chain(r, ts)
    matrix = np.zeros((size, size))
    matrix[np.ix_(plant, plant)] = ad
    matrix[plant] += b * np.outer(bd, u)
    for i in range(r - 1):
        matrix[observer[i]] = unit[observer[i]] + ts * (unit[observer[i + 1]] + design.tdo_gains[i] * e)
    matrix[observer[r - 1]] = unit[observer[r - 1]] + ts * w
    matrix[u_past[0]], matrix[w_past[0]] = u, w
    for j in range(1, history):
        matrix[u_past[j]], matrix[w_past[j]] = unit[u_past[j - 1]], unit[w_past[j - 1]]
    return matrix


def _minimal_loop_matrices(design: Design) -> tuple[np.ndarray, np.ndarray]:
    """(N0, N1), N0 + b N1: the loop of closed_loop_matrix on [plant, zhat, v_{k-1} ... v_{k-D}], v = u - w / b_hat.

    The TDC reads u_{k-d} - w_{k-d} / b_hat and the TDO reads -b_hat (u_{k-ds} - w_{k-ds} / b_hat),
    so one delay line of v carries all the loop needs:
        u_k = v_{k-d} + (sum_i a_mi zhat_i,k) / b_hat,   v_k = (1 - alpha) u_k + alpha v_{k-ds} - K_r e_k / b_hat.
    Its eigenvalues are those of closed_loop_matrix less D zeros (what of the u and w histories
    v does not carry is only shifted out of the delay lines): the same spectral radius, on about
    half the states, so the scans below cost an eighth.
    """
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    ts, alpha, b_hat = design.sample_time, design.alpha, design.b_hat
    history = max(d, ds)
    size = 2 * r + history
    plant, observer = np.arange(r), np.arange(r, 2 * r)
    v_past = 2 * r + np.arange(history)                  # v_past[j] holds v_{k-1-j}
    unit = np.eye(size)

    e = unit[observer[0]] - unit[plant[0]]
    with np.errstate(over="ignore", invalid="ignore"):    # extreme numbers: non-finite entries, radius inf
        u = unit[v_past[d - 1]] + sum(a * unit[observer[i]]
                                      for i, a in enumerate(design.reference_coefficients)) / b_hat
        w = alpha * b_hat * (u - unit[v_past[ds - 1]]) + design.tdo_gains[-1] * e
        v = (1 - alpha) * u + alpha * unit[v_past[ds - 1]] - design.tdo_gains[-1] * e / b_hat

    ad, bd = zoh_integrator_chain(r, ts)
    n0 = np.zeros((size, size))
    n1 = np.zeros((size, size))
    n0[np.ix_(plant, plant)] = ad
    n1[plant] = np.outer(bd, u)
    for i in range(r - 1):
        n0[observer[i]] = unit[observer[i]] + ts * (unit[observer[i + 1]] + design.tdo_gains[i] * e)
    n0[observer[r - 1]] = unit[observer[r - 1]] + ts * w
    n0[v_past[0]] = v
    for j in range(1, history):
        n0[v_past[j]] = unit[v_past[j - 1]]
    return n0, n1


def spectral_radius(design: Design, ratio: float) -> float:
    """Spectral radius of the exact discrete loop for b = ratio * b_hat."""
    return _spectral_radius_function(design)(ratio)


def _spectral_radius_function(design: Design) -> Callable[[float], float]:
    """b/b_hat -> spectral radius of the exact discrete loop (computed on the minimal state)."""
    n0, n1 = _minimal_loop_matrices(design)

    def radius(ratio: float) -> float:
        with np.errstate(all="ignore"):
            matrix = n0 + ratio * design.b_hat * n1
        if not np.all(np.isfinite(matrix)):       # numbers so extreme that the loop overflows
            return math.inf
        return float(np.max(np.abs(np.linalg.eigvals(matrix))))
    return radius


def _scan_ratios() -> np.ndarray:
    """Log-spaced b/b_hat over RATIO_SCAN (about 0.8 % apart), 1 included."""
    scan = np.geomspace(RATIO_SCAN[0], RATIO_SCAN[1], RATIO_SCAN_POINTS)
    return np.unique(np.concatenate((scan, [1.0])))


def stable_ratio_intervals(design: Design) -> tuple[tuple[float, float], ...]:
    """The intervals of b/b_hat in [0.001, 4] where the exact discrete loop is stable.

    A log-spaced scan (about 0.8 % apart), each edge then bisected to 1e-9 relative; an edge at
    0.001 or 4 is the scan limit, not a stability limit. The loop depends on b and b_hat only
    through b/b_hat (scale u by b_hat), so the intervals hold for any b_hat.
    """
    radius = _spectral_radius_function(design)

    def stable(ratio: float) -> bool:
        return radius(ratio) < 1

    def edge(good: float, bad: float) -> float:
        while abs(good - bad) > RATIO_EDGE_TOLERANCE * good:
            middle = (good + bad) / 2
            good, bad = (middle, bad) if stable(middle) else (good, middle)
        return good

    scan = _scan_ratios()
    flags = [stable(q) for q in scan]
    intervals = []
    for i, flag in enumerate(flags):
        if flag and (i == 0 or not flags[i - 1]):
            start = float(scan[0]) if i == 0 else edge(float(scan[i]), float(scan[i - 1]))
        if flag and (i == len(flags) - 1 or not flags[i + 1]):
            end = float(scan[-1]) if i == len(flags) - 1 else edge(float(scan[i]), float(scan[i + 1]))
            intervals.append((start, end))
    return tuple(intervals)


# ---------------------------------------------------------------- reports

def checks_json(design: Design) -> dict:
    """The checks as a JSON-ready mapping (part of the generation summary); NaN becomes null."""
    checks = design.checks

    def number(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    return {
        "passed": checks.passed,
        "region": {x: [lo, hi] for x, (lo, hi) in checks.region.items()},
        "b_ratio_min": number(checks.b_ratio_min),
        "b_ratio_max": number(checks.b_ratio_max),
        "stable_ratio_interval": list(checks.stable_ratio_interval) if checks.stable_ratio_interval else None,
        "stable_ratio_intervals": [list(interval) for interval in checks.stable_ratio_intervals],
        "ratio_scan": list(RATIO_SCAN),
        "spectral_radius_max": number(checks.spectral_radius_max),
        "zero_dynamics": checks.zero_dynamics,
        "failures": list(checks.failures),
    }


def format_checks(design: Design) -> str:
    """The checks as a few lines of text for people."""
    checks = design.checks
    lines = [
        f"design checks for {design.name} ({design.plant_file}):",
        f"  discrete loop: r = {design.relative_degree}, Ts = {design.sample_time:g} s, "
        f"d = {design.tdc_delay_samples}, ds = {design.tdo_delay_samples}, b_hat = {design.b_hat:g}",
        f"  b(x)/b_hat over {_region_text(checks.region)}: [{checks.b_ratio_min:.4g}, {checks.b_ratio_max:.4g}]",
        f"  exact discrete loop: {_stability_text(checks.stable_ratio_intervals)}"
        + ("" if checks.stable_ratio_interval else " (unstable at b = b_hat)"),
        f"  worst spectral radius over that range: {checks.spectral_radius_max:.6g}",
        f"  zero dynamics: {checks.zero_dynamics}",
    ]
    if design.input_limits is not None:
        lines.append("  (the loop check is linear: it ignores input_limits)")
    lines += [f"  FAILED: {failure}" for failure in checks.failures] or ["  passed"]
    return "\n".join(lines)
