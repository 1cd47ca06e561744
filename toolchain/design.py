"""TDC/TDO design numbers from the `design` block, and the stability checks of that design (stage 3).

`make_design` turns the plant file's `design` block into the numbers of the discrete algorithm of
docs/algorithm.md (reference model, TDC, TDO, delays in samples) and checks the design before any code
is generated: the range of b(x)/b_hat over a region of states, the exact sampled closed loop of
TDC + TDO on the nominal plant y^(r) = b u and on the plant's own linearization at its operating
point and at the command's steady state, and the zero dynamics (docs/design-checks.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Mapping, Sequence

import numpy as np

from .dag import DOUBLE_MAX, DOUBLE_MIN
from .figures import EDGE_DISTANCE, at_edge, first_largest, snapped
from .region import GIVEN, Region, check_region, held_dependence, region_text
from .spec import PlantSpec, ReferenceModelSpec, TdoSpec

MAX_DELAY_SAMPLES = 250           # each eigenvalue solve of the loop check costs about (n + r + d)^3
DELAY_TOLERANCE = 1e-9            # relative tolerance for "a whole multiple of sample_time"
POLE_TOLERANCE = 1e-9             # relative: a pole this close to real is real; conjugates match
RATIO_SCAN = (1e-3, 4.0)          # b/b_hat range searched for stable intervals ...
RATIO_SCAN_POINTS = 1000          # ... on this many log-spaced points (about 0.8 % apart)
RATIO_EDGE_TOLERANCE = 1e-9       # relative: bisection stops when an edge is known to this
REGION_RATIO_SAMPLES = 5          # ratios sampled over [b_ratio_min, b_ratio_max] (ends included)
NOT_COVERED = ("input_limits (saturation)", "large signals (the linearizations hold near their points)",
               "the simulated plant of simulation.plant")
MARGIN_WARNING = 0.1              # warn when b may move by less than this (relative) before a loop is unstable
STABILITY_TOLERANCE = 1e-9        # an eigenvalue this close to the unit circle is on it (fixed modes)
ON_CIRCLE = 1.0 - STABILITY_TOLERANCE   # a modulus from here up is on or outside the unit circle: not stable
EDGE_GRID_PER_STATE = 16          # edge search: points on the half circle per loop state, ...
EDGE_NEAR_CIRCLE = 0.5            # ... more near eigenvalues of the open loop this close to the circle ...
EDGE_PHASE_STEP = math.pi / 8     # ... and where the phase of G turns more than this between neighbours
EDGE_REFINEMENTS = 40             # at most this many rounds of that refinement, ...
EDGE_POINTS_PER_STATE = 4096      # ... and at most this many points per loop state (else: the scan below)
EDGE_BISECTIONS = 60              # halvings of each bracket of an edge in theta (to the last bit)
EDGE_REAL_TOLERANCE = 1e-6        # |Im G| / |G| at an edge: G real there (else a pole of G)
NOISE_DOUBLINGS = 64              # noise gains: at most 2^64 samples summed ...
NOISE_TOLERANCE = 1e-12           # ... stopping when the sum grows by less than this, relative
ZERO_DYNAMICS = ("minimum_phase", "non_minimum_phase", "inconclusive", "none")
NO_PLANT_POINT = ("The loop was not checked around the plant itself at any point (see the notes): only "
                  "around y^(r) = b u, which leaves out every other dynamic of the plant.")
NON_MINIMUM_PHASE = ("The zero dynamics are non-minimum-phase (an eigenvalue of the linearized zero dynamics "
                     "has positive real part): input/output linearization would make the internal states diverge.")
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
    b_margin: Margin | None = None                 # of the nominal loop over [b_ratio_min, b_ratio_max]
    plant_loops: tuple[PlantLoopCheck, ...] = ()   # the loop around the plant's linearization, per point
    plant_notes: tuple[str, ...] = ()              # points that could not be checked on the plant, and why
    margin: float = math.nan                       # the smallest factor of b_margin and the plant loops'
    noise_to_input: float = math.nan               # std of u per unit std of white measurement noise
    input_noise_std: float = math.nan              # predicted std of u for simulation.noise and quantization
    warnings: tuple[str, ...] = ()                 # passed, but close to an edge or not decided
    region_source: str = GIVEN                     # where `region` comes from (toolchain.region.Region.source)
    spectral_radius_at_b_hat: float = math.nan     # of the nominal loop at b = b_hat

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass(frozen=True)
class Margin:
    """The factors by which a loop's gain (b) may fall and rise from its checked range before the loop is
    unstable; a factor that reaches the scan's end (RATIO_SCAN) is at least that."""
    down: float
    up: float
    down_to_scan_limit: bool
    up_to_scan_limit: bool

    @property
    def smallest(self) -> float:
        return min(self.down, self.up)


@dataclass(frozen=True, eq=False)
class PlantPoint:
    """The design model linearized at one point (x*, u*) with exact Jacobians, and sampled (ZOH)."""
    label: str                          # "operating point", "steady state of the command"
    state: Mapping[str, float]          # x*
    input: float                        # u* (a MIMO point: a tuple of m)
    sampled: SampledPlant


@dataclass(frozen=True)
class PlantLinearization:
    """The points where the loop is checked around the plant itself (toolchain.loop.plant_linearization)."""
    points: tuple[PlantPoint, ...]
    notes: tuple[str, ...]              # points that could not be checked, and why


@dataclass(frozen=True)
class PlantLoopCheck:
    """The exact sampled loop of the law around the plant's linearization at one point."""
    label: str
    state: Mapping[str, float]
    input: float                        # (a MIMO loop: a tuple of m)
    spectral_radius: float
    moved_radius: float                 # of the eigenvalues other than fixed_modes
    frequency: float                    # |arg lambda| / Ts of the dominant eigenvalue [rad/s]
    verdict: str                        # stable | marginal | unstable (LoopSpectrum.verdict)
    fixed_modes: tuple[complex, ...]    # the plant's modes on the unit circle that no controller moves
    stable_gain_intervals: tuple[tuple[float, float], ...]   # factors on the plant's B in RATIO_SCAN where
                                                             # stable (the loop depends on B / b_hat only)
    margin: Margin | None               # of the factor 1 in its stable interval; None if unstable
    noise_to_input: float               # std of u per unit std of white measurement noise; nan if unstable
                                        # (a MIMO loop: the largest over its inputs)


@dataclass(frozen=True)
class Design:
    """A complete, validated TDC + TDO design in the discrete form of docs/algorithm.md."""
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
                force: bool = False, linearize: Callable[[Design], PlantLinearization] | None = None) -> Design:
    """The validated, checked design of `plant`.

    `b_function(points)` evaluates b(x) = L_g L_f^(r-1) h (parameters at nominal values) at the
    rows of `points` (shape (m, n_states), states in `plant.states` order) and returns shape (m,).
    `zero_dynamics` is the analysis' classification. `linearize(design)` gives the plant's linearizations
    for the check on the plant (toolchain.loop.plant_linearization); without it that check is not done.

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
    coefficients, gain, gains = channel_numbers(plant, "design.reference_model", "design.tdo",
                                                spec.reference_model, spec.tdo, r)
    if spec.tdc.b_hat == 0:
        raise plant.error("design.tdc.b_hat", "must not be 0: the controller divides by b_hat")
    if spec.precision not in PRECISIONS:
        raise plant.error("design.precision", f"must be double or float, got {spec.precision!r}")

    unchecked = Design(
        name=plant.name, plant_file=plant.file, relative_degree=r, sample_time=spec.sample_time,
        reference_coefficients=tuple(float(a) for a in coefficients), reference_gain=float(gain),
        b_hat=spec.tdc.b_hat,
        tdc_delay_samples=delay_samples(plant, "design.tdc.delay", spec.tdc.delay, spec.sample_time),
        tdo_gains=tuple(float(k) for k in gains), alpha=spec.tdo.alpha,
        tdo_delay_samples=delay_samples(plant, "design.tdo.delay", spec.tdo.delay, spec.sample_time),
        input_limits=spec.input_limits, precision=spec.precision,
        checks=DesignChecks(region={}, b_ratio_min=math.nan, b_ratio_max=math.nan, stable_ratio_interval=None,
                            spectral_radius_max=math.nan, zero_dynamics=zero_dynamics,
                            failures=("not checked yet",)),
    )
    check_representable(plant, code_constants(unchecked), unchecked.precision)
    linearization = linearize(unchecked) if linearize is not None else None
    design = replace(unchecked, checks=check_design(plant, unchecked, b_function, zero_dynamics, linearization))
    if design.checks.failures and not force:
        raise plant.error("design", "the design fails its checks:\n  - "
                          + "\n  - ".join(design.checks.failures))
    return design


def channel_numbers(plant: PlantSpec, model_key: str, tdo_key: str, model: ReferenceModelSpec, tdo: TdoSpec,
                    r: int, degree: str | None = None, of: str = "") -> tuple[tuple, float, tuple]:
    """(a_m1 ... a_mr, b_m, K_1 ... K_r) of one output's reference model and observer, checked: the lengths
    against r (`degree` says whose r, for a MIMO output), both stable, 0 < alpha <= 1. Errors at `model_key`
    and `tdo_key` (design.reference_model and design.tdo, or a MIMO output's block); `of` names the output."""
    if model.coefficients is not None:
        coefficients = _check_length(plant, f"{model_key}.coefficients", model.coefficients, r,
                                     "coefficients (a_m1 ... a_mr)", degree)
    else:
        poles = _check_length(plant, f"{model_key}.poles", model.poles, r, "poles", degree)
        coefficients = _coefficients_from_poles(plant, f"{model_key}.poles", poles)
    _check_hurwitz(plant, model_key, f"reference model{of}",
                   _roots_of_monic(tuple(-a for a in reversed(coefficients))))
    gain = model.gain if model.gain is not None else -coefficients[0]

    if tdo.gains is not None:
        gains = _check_length(plant, f"{tdo_key}.gains", tdo.gains, r, "gains (K_1 ... K_r)", degree)
    else:
        poles = _check_length(plant, f"{tdo_key}.poles", tdo.poles, r, "poles", degree)
        gains = tuple(-c for c in _monic_from_poles(plant, f"{tdo_key}.poles", poles))
    _check_hurwitz(plant, tdo_key, f"observer{of}", _roots_of_monic(tuple(-k for k in gains)))

    if not 0 < tdo.alpha <= 1:
        raise plant.error(f"{tdo_key}.alpha", f"must satisfy 0 < alpha <= 1, got {tdo.alpha:g}")
    return coefficients, gain, gains


def _check_length(plant: PlantSpec, key: str, values: Sequence, r: int, what: str,
                  degree: str | None = None) -> tuple:
    if len(values) != r:
        degree = degree or f"the relative degree is r = {r}"
        raise plant.error(key, f"has {len(values)} entries; {degree}, so give {r} {what}")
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
            raise plant.error(key, f"the complex pole {complex_text(p)} has no conjugate "
                                   f"{complex_text(p.conjugate())}: complex poles must come in conjugate pairs")
        unmatched.remove(mates[0])
    with np.errstate(over="ignore", invalid="ignore"):
        polynomial = np.poly(np.array(poles, dtype=complex))
    if not np.all(np.isfinite(polynomial)):          # poles of 1e200: their product overflows
        raise plant.error(key, "the polynomial of these poles has a coefficient beyond the range of a double "
                               "(about 1.8e308); use smaller poles")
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
        raise plant.error(key, f"the {what} is not stable: its poles {', '.join(complex_text(p) for p in bad)} "
                               f"have real part >= 0 (all poles: {', '.join(complex_text(p) for p in roots)})")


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


def check_representable(plant: PlantSpec, constants: Sequence[tuple[str, str, float, str]],
                        precision: str) -> None:
    """Every constant of the generated code (code_constants) is finite and, unless 0, a normal number of its
    precision."""
    low, high = NORMAL_RANGE[precision]
    for _, meaning, value, key in constants:
        if not (value == 0 or low <= abs(value) <= high):
            raise plant.error(key, f"gives {meaning} = {value:.6g}, which a {precision} cannot hold "
                                   f"(nonzero magnitudes {low:.4g} to {high:.4g}); rescale the design")


def delay_samples(plant: PlantSpec, key: str, delay: float, sample_time: float) -> int:
    """The delay in whole samples; an error unless it is a whole multiple (>= 1) of the sample time."""
    samples = delay / sample_time
    if samples < 1 - DELAY_TOLERANCE:
        raise plant.error(key, f"{delay:g} s is shorter than one sample time ({sample_time:g} s); "
                               f"the delay must be at least one sample")
    if not samples < MAX_DELAY_SAMPLES + 0.5:            # also where delay / sample_time overflows to inf
        raise plant.error(key, f"{delay:g} s is {samples:.6g} samples, more than the {MAX_DELAY_SAMPLES} the "
                               f"design checks and the ring buffers are bounded to; use a longer sample_time or "
                               f"a shorter delay")
    nearest = round(samples)
    if abs(samples - nearest) > DELAY_TOLERANCE * samples:
        near = " or ".join(f"{n * sample_time:.12g} s ({n} samples)"
                           for n in (math.floor(samples), math.ceil(samples)))
        raise plant.error(key, f"{delay:g} s is {samples:.6g} sample times (sample_time = {sample_time:g} s); "
                               f"it must be a whole multiple: the nearest are {near}")
    return int(nearest)


def complex_text(value: complex) -> str:
    if value.imag == 0:
        return f"{value.real:.4g}"
    return f"{value.real:.4g}{value.imag:+.4g}j"


# ---------------------------------------------------------------- the checks

def check_design(plant: PlantSpec, design: Design, b_function: BFunction, zero_dynamics: str,
                 linearization: PlantLinearization | None = None) -> DesignChecks:
    """The checks of a design; each failure is one sentence in `failures`.

    1. b(x)/b_hat over the check region (toolchain.region): the box `design.check_region` of the plant
       file (state: [lo, hi]; states not named stay at the operating point), sampled on a grid (at most
       4096 points, odd per axis so a symmetric box's centre is on it) plus 1000 uniform random points
       (seed 0); or by default a tube around the ideal run of the command (each state within a quarter of
       its range over the run). b(x) must be finite there and keep one sign.
    2. The nominal loop: the exact sampled loop of TDC + TDO around y^(r) = b u (`sampled_loop`,
       ZOH). The intervals of b/b_hat where it is stable (`stable_ratio_intervals`); the sampled
       b/b_hat range must lie inside one. The spectral radius at REGION_RATIO_SAMPLES ratios over the
       range. Covers how b(x) varies over the region; leaves out a(x), all the plant's other dynamics.
    3. The plant loop: the same law around the plant's own linearization at each point of
       `linearization` (the operating point and the steady state of the command, toolchain.loop):
       no eigenvalue on or outside the unit circle but the plant's hidden modes on it (then the
       verdict is marginal, a warning). Exact for a linear plant. Without `linearization`: not done.
    4. The zero dynamics must not be non-minimum-phase.
    All are linear: input_limits, large signals and the simulated plant (simulation.plant) are not
    covered. Also reported: the margins (how far b may move before a loop is unstable; a warning
    within MARGIN_WARNING of an edge) and the noise gain of the loop (std of u per unit of white
    measurement noise) with the std of u it predicts for simulation.noise and quantization.
    """
    region = check_region(plant, design)
    points = region.sample()
    b_values = np.broadcast_to(np.asarray(b_function(points), dtype=float), (len(points),))
    finite = np.isfinite(b_values)
    ratios = b_values[finite] / design.b_hat
    b_ratio_min = float(ratios.min()) if ratios.size else math.nan
    b_ratio_max = float(ratios.max()) if ratios.size else math.nan
    box_text = region_text(region.box)
    failures, warnings = region_failures(plant, region, b_function, points, b_values), []
    if not region.given:
        warnings += [f"b(x) depends on {x}, which the default check region holds at 0 (neither the ideal run nor "
                     f"the operating point moves it): b(x) was checked at {x} = 0 only; give design.check_region.{x} "
                     f"a range" for x in held_dependence(region.box, b_function)]
    changes_sign = bool(ratios.size) and b_ratio_min <= 0 <= b_ratio_max

    nominal = sampled_loop(design, integrator_chain(design))
    law = law_modes(nominal)
    samples = list(np.linspace(b_ratio_min, b_ratio_max, REGION_RATIO_SAMPLES)) if ratios.size else []
    stability = gain_stability(nominal, samples, law=law)
    intervals = tuple((float(lo), float(hi)) for lo, hi in stability.intervals)
    spectral_radius_max, b_margin = math.nan, None
    if ratios.size:
        spectral_radius_max = max(spectrum.spectral_radius for spectrum in stability.spectra.values())
        around = [(lo, hi) for lo, hi in intervals if lo < b_ratio_min and b_ratio_max < hi]
        warnings += edge_warning("the nominal loop over the check region", "the largest spectral radius",
                                 spectral_radius_max)
        if around and all(spectrum.stable for spectrum in stability.spectra.values()):
            b_margin = interval_margin(around[0], b_ratio_min, b_ratio_max)
            warnings += margin_warning("the nominal loop y^(r) = b u over the check region", b_margin)
        elif not changes_sign:                 # (that is a failure of the region, above)
            failures.append(f"b(x)/b_hat ranges over [{b_ratio_min:.4g}, {b_ratio_max:.4g}] in the check region "
                            f"{box_text}, but the exact discrete loop is {stability_text(intervals)} "
                            f"(spectral radius up to {spectral_radius_max:.6g})"
                            f"{_b_hat_hint(design.b_hat, b_ratio_min, b_ratio_max, intervals)}.")

    plant_loops = tuple(_plant_loop_check(design, point, law) for point in
                        (linearization.points if linearization else ()))
    failed, warned = plant_findings(plant_loops, linearization, zero_dynamics,
                                    lambda loop: _plant_hint(design.b_hat, loop.stable_gain_intervals))
    failures += failed
    warnings += warned

    margins = [b_margin, *(loop.margin for loop in plant_loops)]
    noise = _noise_to_input(plant, design, nominal, b_function, plant_loops)
    sigma = measurement_noise_std(plant)
    return DesignChecks(region=region.box, region_source=region.source, b_ratio_min=b_ratio_min, b_ratio_max=b_ratio_max,
                        spectral_radius_at_b_hat=loop_spectrum(nominal, 1.0).spectral_radius,
                        stable_ratio_interval=next(((lo, hi) for lo, hi in intervals if lo <= 1 <= hi), None),
                        spectral_radius_max=float(spectral_radius_max), zero_dynamics=zero_dynamics,
                        failures=tuple(failures), stable_ratio_intervals=intervals, b_margin=b_margin,
                        plant_loops=plant_loops, plant_notes=linearization.notes if linearization else
                        ("not checked: no linearization of the plant was given",),
                        margin=math.nan if None in margins else min(m.smallest for m in margins),
                        noise_to_input=noise,
                        input_noise_std=noise * sigma if sigma is not None else math.nan,
                        warnings=tuple(warnings))


def plant_findings(plant_loops: Sequence[PlantLoopCheck], linearization: PlantLinearization | None,
                   zero_dynamics: str, hint: Callable[[PlantLoopCheck], str] = lambda loop: "",
                   ) -> tuple[list[str], list[str]]:
    """Checks 3 and 4: the failures and warnings of the loops around the plant (plant_loop_findings, each failure
    ended by hint(loop)), of no point checked, and of non-minimum-phase zero dynamics."""
    failures, warnings = [], []
    for loop in plant_loops:
        failed, warned = plant_loop_findings(loop, hint(loop))
        failures += failed
        warnings += warned
    if linearization is not None and not linearization.points:
        warnings.append(NO_PLANT_POINT)
    if zero_dynamics == "non_minimum_phase":
        failures.append(NON_MINIMUM_PHASE)
    return failures, warnings


def plant_loop_findings(loop: PlantLoopCheck, hint: str = "") -> tuple[list[str], list[str]]:
    """The failure (unstable) and the warnings (marginal; close to an edge) of the loop around the plant at one
    point; `hint` ends the failure (which b_hat would do)."""
    failures, warnings = [], []
    where = f"the {loop.label} ({point_text(loop.state, loop.input)})"
    if loop.verdict == "unstable":
        failures.append(f"The sampled loop around the plant's linearization at {where} is unstable: spectral "
                        f"radius {loop.spectral_radius:.6g} (a mode at {loop.frequency:.4g} rad/s){hint}.")
    if loop.verdict == "marginal":
        modes = ", ".join(f"z = {complex_text(mode)}" for mode in loop.fixed_modes)
        warnings.append(f"At {where} the plant has modes on the unit circle that no controller moves ({modes}): "
                        f"the loop is stable only in the linear sense; the check cannot decide those modes.")
    if loop.margin is not None:
        warnings += margin_warning(f"the loop around the plant at {where}", loop.margin)
    warnings += edge_warning(f"the loop around the plant at {where}", "the spectral radius", loop.moved_radius)
    return failures, warnings


def edge_warning(what: str, figure: str, value: float, edge: float = 1.0) -> list[str]:
    """A warning where a figure that decides a verdict (a spectral radius against 1) lies within EDGE_DISTANCE of
    its edge: there the last digits, which differ from one BLAS kernel to another, decide."""
    if not at_edge(value, edge):
        return []
    return [f"{what[0].upper()}{what[1:]} is at the edge of its verdict: {figure} {value:.10g} lies within "
            f"{EDGE_DISTANCE:g} of {edge:g}, so another machine (another BLAS kernel) may give the other verdict."]


def _plant_loop_check(design: Design, point: PlantPoint, law: np.ndarray) -> PlantLoopCheck:
    """Check 3 at one point: the loop around point.sampled, its stable factors on B, margin and noise gain."""
    loop = sampled_loop(design, point.sampled)
    stability = gain_stability(loop, [1.0], law=law)
    spectrum = stability.spectra[1.0]
    interval = next(((lo, hi) for lo, hi in stability.intervals if lo < 1 < hi), None)
    noise = (stationary_gain(loop.matrix(1.0), loop.noise_column, loop.input_row) if spectrum.stable
             else math.nan)
    finite = math.isfinite(spectrum.spectral_radius)
    return PlantLoopCheck(
        label=point.label, state=dict(point.state), input=float(point.input) + 0.0,      # + 0.0: no -0
        spectral_radius=spectrum.spectral_radius, moved_radius=spectrum.moved_radius,
        frequency=abs(float(np.angle(spectrum.dominant))) / design.sample_time if finite else math.nan,
        verdict=spectrum.verdict, fixed_modes=spectrum.fixed_modes,
        stable_gain_intervals=tuple((float(lo), float(hi)) for lo, hi in stability.intervals),
        margin=interval_margin(interval, 1.0, 1.0) if interval and spectrum.stable else None, noise_to_input=noise)


def point_text(state: Mapping[str, float], u: float | Sequence[float]) -> str:
    """x = ...; u = ... (u = (u1, u2) for a MIMO input), with Newton's residues (1e-39 where the point has a
    zero) printed as 0."""
    several = isinstance(u, Sequence)
    inputs = tuple(u) if several else (u,)
    values = [f"{v:.4g}" for v in snapped([*state.values(), *inputs])]
    u_text = "(" + ", ".join(values[len(state):]) + ")" if several else values[-1]
    return ", ".join(f"{x} = {v}" for x, v in zip(state, values)) + f"; u = {u_text}"


def _plant_hint(b_hat: float, intervals: Sequence[tuple[float, float]]) -> str:
    """Which b_hat would make a plant loop stable: scaling the plant's B by q is dividing b_hat by q."""
    if not intervals:
        low, high = sorted((b_hat / RATIO_SCAN[1], b_hat / RATIO_SCAN[0]))
        return f"; it is unstable for every b_hat from {low:.4g} to {high:.4g}"
    def between(lo: float, hi: float) -> str:          # an end at the scan's limit is not an edge
        (low, low_open), (high, high_open) = sorted(((b_hat / hi, hi >= RATIO_SCAN[1]), (b_hat / lo, lo <= RATIO_SCAN[0])))
        if low_open and high_open:
            return f"anywhere from {low:.4g} to {high:.4g} (as far as checked)"
        if low_open:
            return f"up to {high:.4g} (checked down to {low:.4g})"
        if high_open:
            return f"from {low:.4g} (checked up to {high:.4g})"
        return f"between {low:.4g} and {high:.4g}"
    ranges = " or ".join(between(lo, hi) for lo, hi in intervals)
    return f"; it would be stable with b_hat {ranges} (other checks aside)"


def interval_margin(interval: tuple[float, float], low: float, high: float) -> Margin:
    """How far [low, high] may move inside the stable `interval`."""
    lo, hi = interval
    return Margin(float(low / lo), float(hi / high), bool(lo <= RATIO_SCAN[0]), bool(hi >= RATIO_SCAN[1]))


def margin_warning(what: str, margin: Margin) -> list[str]:
    """A warning where a loop is within MARGIN_WARNING of a stability edge."""
    close = [f"fall by a factor {margin.down:.4g}"
             if margin.down * (1 - MARGIN_WARNING) < 1 and not margin.down_to_scan_limit else "",
             f"rise by a factor {margin.up:.4g}" if margin.up < 1 + MARGIN_WARNING and not margin.up_to_scan_limit else ""]
    close = [text for text in close if text]
    if not close:
        return []
    return [f"{what[0].upper()}{what[1:]} is within {MARGIN_WARNING:.0%} of a stability edge: b may only "
            f"{' and '.join(close)} before it is unstable."]


def _noise_to_input(plant: PlantSpec, design: Design, nominal: SampledLoop, b_function: BFunction,
                    plant_loops: Sequence[PlantLoopCheck]) -> float:
    """The largest noise gain of the plant loops; without them, the nominal loop's at b(x0)."""
    gains = [loop.noise_to_input for loop in plant_loops if loop.verdict != "unstable"]
    if plant_loops:
        return max(gains) if len(gains) == len(plant_loops) else math.nan
    with np.errstate(all="ignore"):
        ratio = float(np.ravel(b_function(np.array([plant.x0], dtype=float)))[0]) / design.b_hat
    if not (math.isfinite(ratio) and loop_spectrum(nominal, ratio).stable):
        return math.nan
    return stationary_gain(nominal.matrix(ratio), nominal.noise_column, nominal.input_row)


def measurement_noise_std(plant: PlantSpec) -> float | None:
    """The std of the measurement error of `simulate`: simulation.noise (uniform of amplitude A: A / sqrt(3);
    gaussian: A) and simulation.plant.quantization q (q / sqrt(12)), independent; None where there is none."""
    simulation = plant.simulation
    if simulation is None:
        return None
    parts = []
    if simulation.noise_amplitude > 0:
        parts.append(simulation.noise_amplitude / (math.sqrt(3.0) if simulation.noise_kind == "uniform" else 1.0))
    if simulation.plant is not None and simulation.plant.quantization:
        parts.append(simulation.plant.quantization / math.sqrt(12.0))
    return math.hypot(*parts) if parts else None          # hypot: no overflow of the squares


def region_failures(plant: PlantSpec, region: Region, b_function: BFunction, points: np.ndarray,
                    b_values: np.ndarray, what: str = "b(x)",
                    why: str = "so no b_hat fits and the law would divide by about 0") -> list[str]:
    """Check 1's own failures: b(x) not finite somewhere in the check region, or not of one sign there (then
    no b_hat fits and the law divides by about 0). Each names the states whose range holds the bad point.
    `what` names the function sampled (a MIMO design samples det b(x)) and `why` says why its sign matters."""
    finite = np.isfinite(b_values)
    failures = []
    if not finite.all():
        example = ", ".join(f"{x} = {v:.4g}" for x, v in zip(plant.states, points[np.argmin(finite)]))
        states = region.offending(b_function, lambda b: not np.all(np.isfinite(b)), points, finite,
                                  int(np.argmin(finite)))
        failures.append(f"{what} is not finite at {np.count_nonzero(~finite)} of {len(points)} sampled points of the "
                        f"check region (for example at {example}): {_region_key(plant, region, states)} holds a "
                        f"point where {what} is singular; {_region_advice(region, states, 'finite', what)}.")
    values = b_values[finite]
    if values.size and values.min() <= 0 <= values.max():
        def mixed(b: np.ndarray) -> bool:
            b = b[np.isfinite(b)]
            return bool(b.size) and b.min() <= 0 <= b.max()
        sign = np.sign(values[0]) or 1.0             # the points of b's first sign, and one of the other (or 0)
        first = finite & (b_values * sign > 0)
        states = region.offending(b_function, mixed, points, first, int(np.argmax(finite & ~first)))
        failures.append(f"{what} vanishes or changes sign in the check region (it ranges over [{values.min():.4g}, "
                        f"{values.max():.4g}]): {_region_key(plant, region, states)} holds a point where {what} = 0, "
                        f"{why}; {_region_advice(region, states, 'of one sign', what)}.")
    return failures


def _region_key(plant: PlantSpec, region: Region, states: Sequence[str]) -> str:
    """design.check_region.x = [lo, hi] (line N), one per state, or the default region's ranges."""
    ranges = [f"{x} = [{region.box[x][0]:.4g}, {region.box[x][1]:.4g}]" for x in states]
    if region.given:
        return " and ".join(f"design.check_region.{text}" + (f" (line {plant.lines[key]})" if plant.lines.get(key)
                            else "") for text, key in zip(ranges, (f"design.check_region.{x}" for x in states)))
    return f"{' and '.join(ranges)} of the default check region ({region.source})"


def _region_advice(region: Region, states: Sequence[str], kind: str, what: str = "b(x)") -> str:
    keys = " and ".join(f"design.check_region.{x}" for x in states)
    return (f"narrow {keys} to a range where {what} is {kind}" if region.given else
            f"give {keys} a range where {what} is {kind} (the states the loop must hold)")


def stability_text(intervals: Sequence[tuple[float, float]]) -> str:
    if not intervals:
        return f"stable for no b/b_hat in [{RATIO_SCAN[0]:g}, {RATIO_SCAN[1]:g}]"
    return "stable only for b/b_hat in " + " and ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in intervals)


def _b_hat_hint(b_hat: float, ratio_min: float, ratio_max: float, intervals: Sequence[tuple[float, float]]) -> str:
    """What b_hat would fit, if any (the loop depends on b and b_hat only through b/b_hat)."""
    if ratio_min <= 0:                     # (b(x) of both signs is a failure of the region)
        return "; b(x) has the sign opposite to b_hat throughout the region: b_hat must have the sign of b(x)"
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
    """State-transition matrix of TDC + TDO (docs/algorithm.md) on the nominal plant y^(r) = b u, ZOH, command 0.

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


@dataclass(frozen=True, eq=False)
class SampledPlant:
    """x_{k+1} = ad x_k + bd u_k, y_k = c x_k: a linear plant under a zero-order hold."""
    ad: np.ndarray      # (n, n)
    bd: np.ndarray      # (n,); (n, m) for a MIMO plant
    c: np.ndarray       # (n,); (m, n) for a MIMO plant


def integrator_chain(design: Design) -> SampledPlant:
    """y^(r) = b_hat u under a zero-order hold: the nominal plant of the checks at b = b_hat."""
    ad, bd = zoh_integrator_chain(design.relative_degree, design.sample_time)
    c = np.zeros(design.relative_degree)
    c[0] = 1.0
    return SampledPlant(ad, design.b_hat * bd, c)


@dataclass(frozen=True, eq=False)
class SampledLoop:
    """The exact sampled loop of TDC + TDO (docs/algorithm.md, command 0, no input limits) around a SampledPlant
    whose input is multiplied by `gain`: X_{k+1} = matrix(gain) X_k, X = [x, zhat, v_{k-1} ... v_{k-D}].

    Around y^(r) = b_hat u the gain is b/b_hat; around a plant's linearization it scales its B.
    """
    base: np.ndarray            # the loop at gain 0 (the plant's input cut)
    input_column: np.ndarray    # bd in the plant rows: where gain * u_k enters X_{k+1}
    input_row: np.ndarray       # u_k = input_row @ X_k
    noise_column: np.ndarray    # where a measurement error n_k (y_k + n_k is measured) enters X_{k+1}
    core: int                   # n + r: the states before the delay line of v
    plant_order: int            # n
    hidden_modes: tuple[complex, ...] = ()   # the plant's modes on the unit circle no controller moves

    def matrix(self, gain: float) -> np.ndarray:
        with np.errstate(all="ignore"):          # extreme numbers give non-finite entries: unstable
            return self.base + gain * np.outer(self.input_column, self.input_row)

    def transfer(self, theta: np.ndarray) -> np.ndarray:
        """G(z) = input_row (z I - base)^-1 input_column at z = e^(i theta), so that
        det(z I - matrix(q)) = det(z I - base) (1 - q G(z)) (the matrix determinant lemma).

        The delay line is eliminated: entry j of (z I - base)^-1 input_column is z^-j times entry 0
        (its rows only shift), so each z costs one solve of n + r + 1 equations, not of the whole loop.
        """
        m = self.core
        line = self.base[:m + 1, m:]                     # what the core and v_k read of the delay line
        read = np.flatnonzero(np.any(line != 0, axis=0) | (self.input_row[m:] != 0))   # (entries d-1, ds-1)
        theta = np.asarray(theta, dtype=float)
        z = np.exp(1j * theta)
        powers = np.exp(-1j * np.outer(theta, read))     # z^-j for the entries j read
        systems = np.zeros((len(theta), m + 1, m + 1), dtype=complex)
        systems[:, :m, :m] = z[:, np.newaxis, np.newaxis] * np.eye(m) - self.base[:m, :m]
        systems[:, :m, m] = -powers @ line[:m, read].T
        systems[:, m, :m] = -self.base[m, :m]
        systems[:, m, m] = z - powers @ line[m, read]
        right = np.zeros((len(theta), m + 1, 1), dtype=complex)
        right[:, :m, 0] = self.input_column[:m]
        with np.errstate(all="ignore"):
            solution = _solve_each(systems, right)
            return solution[:, :m] @ self.input_row[:m] + (powers @ self.input_row[m:][read]) * solution[:, m]


def _solve_each(systems: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Solutions of a stack of linear systems; NaN for one that is singular (z an eigenvalue of the loop)."""
    try:
        return np.linalg.solve(systems, right)[:, :, 0]
    except np.linalg.LinAlgError:
        solution = np.full(right.shape[:2], np.nan, dtype=complex)
        for i, (system, column) in enumerate(zip(systems, right)):
            try:
                solution[i] = np.linalg.solve(system, column)[:, 0]
            except np.linalg.LinAlgError:
                pass
        return solution


def sampled_loop(design: Design, plant: SampledPlant) -> SampledLoop:
    """The loop of closed_loop_matrix around `plant`, on [x, zhat, v_{k-1} ... v_{k-D}], v = u - w / b_hat.

    The TDC reads u_{k-d} - w_{k-d} / b_hat and the TDO reads -b_hat (u_{k-ds} - w_{k-ds} / b_hat),
    so one delay line of v carries all the law needs:
        u_k = v_{k-d} + (sum_i a_mi zhat_i,k) / b_hat,   v_k = (1 - alpha) u_k + alpha v_{k-ds} - K_r e_k / b_hat.
    The plant sees only u_k and the law only y_k = c x_k, so this holds for any plant. Its eigenvalues
    are those of the full loop (u and w histories) less D zeros (what of those histories v does not
    carry is only shifted out): the same spectral radius on about half the states.
    """
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    ts, alpha, b_hat, gains = design.sample_time, design.alpha, design.b_hat, design.tdo_gains
    n, history = len(plant.c), max(d, ds)
    size = n + r + history
    states, observer, v_past = np.arange(n), n + np.arange(r), n + r + np.arange(history)
    unit = np.eye(size + 1)                             # entry `size` is the measurement error n_k
    e = unit[observer[0]] - plant.c @ unit[states] - unit[size]
    with np.errstate(over="ignore", invalid="ignore"):  # extreme numbers: non-finite entries, unstable
        u = unit[v_past[d - 1]] + sum(a * unit[observer[i]]
                                      for i, a in enumerate(design.reference_coefficients)) / b_hat
        w = alpha * b_hat * (u - unit[v_past[ds - 1]]) + gains[-1] * e
        v = (1 - alpha) * u + alpha * unit[v_past[ds - 1]] - gains[-1] * e / b_hat
    rows = np.zeros((size, size + 1))
    rows[np.ix_(states, states)] = plant.ad
    for i in range(r - 1):
        rows[observer[i]] = unit[observer[i]] + ts * (unit[observer[i + 1]] + gains[i] * e)
    rows[observer[r - 1]] = unit[observer[r - 1]] + ts * w
    rows[v_past[0]] = v
    for j in range(1, history):
        rows[v_past[j]] = unit[v_past[j - 1]]
    column = np.zeros(size)
    column[states] = plant.bd
    return SampledLoop(base=rows[:, :size], input_column=column, input_row=u[:size], noise_column=rows[:, size],
                       core=n + r, plant_order=n, hidden_modes=hidden_modes_on_circle(plant))


def _eigenvalues(matrix: np.ndarray) -> np.ndarray:
    """Every eigenvalue solve of the checks goes through here (the tests count them)."""
    return np.linalg.eigvals(matrix)


@dataclass(frozen=True)
class LoopSpectrum:
    """The eigenvalues of a sampled loop at one gain that decide its stability."""
    spectral_radius: float             # the largest modulus of all eigenvalues
    dominant: complex                  # an eigenvalue of that modulus
    fixed_modes: tuple[complex, ...]   # on the unit circle and moved by no gain (see loop_spectrum)
    moved_radius: float                # the largest modulus of the others

    @property
    def verdict(self) -> str:
        """stable (every eigenvalue inside the unit circle), marginal (only fixed modes on it), unstable. On the
        circle means within STABILITY_TOLERANCE of it (ON_CIRCLE): a mode the loop has on the circle whatever the
        gain comes out at 1 +- 1e-12, by the BLAS kernel's last digits, and must get one verdict everywhere."""
        if self.moved_radius >= ON_CIRCLE:
            return "unstable"
        return "marginal" if self.fixed_modes else "stable"

    @property
    def stable(self) -> bool:
        """Not unstable: a marginal loop is stable in the linear sense, but not asymptotically."""
        return self.verdict != "unstable"


def loop_spectrum(loop: SampledLoop, gain: float) -> LoopSpectrum:
    """The spectral radius of loop.matrix(gain), and its fixed modes on the unit circle.

    A fixed mode is an eigenvalue within STABILITY_TOLERANCE of the unit circle that is a hidden mode
    of the plant (loop.hidden_modes): the same for every gain and b_hat, like the pressure mode of the
    pneumatic cylinder that u = 0 leaves where it is. Any other eigenvalue on or outside the circle is unstable.
    """
    matrix = loop.matrix(gain)
    if not np.all(np.isfinite(matrix)):
        return LoopSpectrum(math.inf, complex(math.inf), (), math.inf)
    eigenvalues = _eigenvalues(matrix)
    moduli = np.abs(eigenvalues)
    fixed = np.zeros(len(eigenvalues), dtype=bool)
    for mode in loop.hidden_modes:                      # each hidden mode accounts for one eigenvalue
        distance = np.where(fixed, math.inf, np.abs(eigenvalues - mode))
        if distance.min() <= STABILITY_TOLERANCE:
            fixed[np.argmin(distance)] = True
    moved = moduli[~fixed]
    top = first_largest(moduli, key=lambda i: -abs(float(np.angle(eigenvalues[i]))))
    return LoopSpectrum(float(moduli.max()), complex(eigenvalues[top]), tuple(complex(mode) for mode in eigenvalues[fixed]),
                        float(moved.max()) if moved.size else 0.0)


def hidden_modes_on_circle(plant: SampledPlant) -> tuple[complex, ...]:
    """The eigenvalues of plant.ad within STABILITY_TOLERANCE of the unit circle that its input cannot move
    or its output does not see (the PBH test: [mu I - ad, bd] or [mu I - ad; c] loses rank, relative to
    |ad| with bd and c scaled to it). No controller moves them: a loop around this plant has them too."""
    n = len(plant.ad)
    eigenvalues = np.linalg.eigvals(plant.ad)
    scale = max(1.0, float(np.linalg.norm(plant.ad, 2)))
    unit = lambda v: v / np.linalg.norm(v) * scale if np.linalg.norm(v) > 0 else v
    smallest = lambda m: float(np.linalg.svd(m, compute_uv=False)[-1])
    columns, rows = unit(plant.bd.reshape(n, -1)), unit(plant.c.reshape(-1, n))   # (n, m) and (m, n) for MIMO
    hidden = []
    for mode in eigenvalues[np.abs(np.abs(eigenvalues) - 1) <= STABILITY_TOLERANCE]:
        shifted = mode * np.eye(n) - plant.ad
        if min(smallest(np.hstack((shifted, columns))),
               smallest(np.vstack((shifted, rows)))) <= STABILITY_TOLERANCE * scale:
            hidden.append(complex(mode))
    return tuple(hidden)


@dataclass(frozen=True)
class GainStability:
    """Where a sampled loop is stable as its gain moves over a scan, and its spectrum at requested gains."""
    intervals: tuple[tuple[float, float], ...]   # open intervals of the gain where the loop is stable
    spectra: Mapping[float, LoopSpectrum]        # at the gains asked for
    eigenvalue_solves: int


def gain_stability(loop: SampledLoop, at: Sequence[float] = (), scan: tuple[float, float] = RATIO_SCAN,
                   law: np.ndarray | None = None) -> GainStability:
    """The intervals of the gain q in `scan` where loop.matrix(q) is stable, found from its edges.

    The loop matrix is base + q b c^T with b c^T of rank one, so det(z I - matrix(q)) =
    det(z I - base) (1 - q G(z)): an eigenvalue is on the unit circle at z = e^(i theta) exactly where
    q = 1 / G(e^(i theta)), a real number. The edges are found on the half circle (the loop is real):
    G on a grid (EDGE_GRID_PER_STATE points per loop state, more near the eigenvalues of `base` close to
    the circle, and more wherever the phase of G turns by more than EDGE_PHASE_STEP between neighbours,
    up to EDGE_POINTS_PER_STATE per state; past that, where extreme numbers make G too wild to follow,
    the scan of scan_gain_intervals decides instead),
    each sign change of Im G bisected to the last bit of theta, and q = 1 / G kept where it is real,
    positive and inside the scan; z = 1 and z = -1 give an edge where G is finite there. One eigenvalue
    solve per sub-interval between edges (at a gain of `at` inside it where there is one) says whether
    the loop is stable there; neighbours of the same verdict merge. An edge at a scan limit is the
    limit, not a stability edge. `law`: the law's own eigenvalues (law_modes), the same around every
    plant of one design, computed here where not given.
    """
    low, high = scan
    wanted = sorted(set(float(q) for q in at))
    if not np.all(np.isfinite(loop.base)):           # numbers so extreme that the loop overflows
        return GainStability((), {q: loop_spectrum(loop, q) for q in wanted}, 0)
    solves = int(law is None)
    law = law_modes(loop) if law is None else law
    open_loop = np.concatenate((np.linalg.eigvals(loop.base[:loop.plant_order, :loop.plant_order]), law))
    gains = _edge_gains(loop, open_loop)
    if gains is None:                                 # the brute-force scan: bounded, about 1,300 solves
        scanned = [0]
        intervals = scan_gain_intervals(loop, scan, scanned)
        return GainStability(intervals, {q: loop_spectrum(loop, q) for q in wanted},
                             solves + scanned[0] + len(wanted))
    edges = sorted(set(q for q in gains if low < q < high))
    bounds = [low, *edges, high]
    spectra: dict[float, LoopSpectrum] = {}
    stable_parts = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        inside = [q for q in wanted if lo < q < hi]
        sample = inside[0] if inside else math.sqrt(lo * hi)
        spectra[sample] = loop_spectrum(loop, sample)
        stable_parts.append(spectra[sample].stable)
    for q in wanted:
        if q not in spectra:
            spectra[q] = loop_spectrum(loop, q)
    intervals = []
    for (lo, hi), stable in zip(zip(bounds[:-1], bounds[1:]), stable_parts):
        if not stable:
            continue
        if intervals and intervals[-1][1] == lo:
            intervals[-1] = (intervals[-1][0], hi)
        else:
            intervals.append((lo, hi))
    solves += sum(math.isfinite(spectrum.spectral_radius) for spectrum in spectra.values())
    return GainStability(tuple(intervals), {q: spectra[q] for q in wanted}, solves)


def law_modes(loop: SampledLoop) -> np.ndarray:
    """The eigenvalues of the law alone (observer and delay line, the plant's input cut): with those of
    the plant they are the open loop's (the loop at gain 0 is block triangular)."""
    block = loop.base[loop.plant_order:, loop.plant_order:]
    return _eigenvalues(block) if np.all(np.isfinite(block)) else np.full(len(block), complex(math.nan))


def _edge_gains(loop: SampledLoop, open_loop_modes: np.ndarray) -> list[float] | None:
    """Every positive real q = 1 / G(e^(i theta)), theta in [0, pi]: the gains where an eigenvalue of the
    loop is on the unit circle (see gain_stability); None where following the phase of G would take more
    than EDGE_POINTS_PER_STATE points per loop state."""
    size = len(loop.base)
    grid = np.linspace(0.0, math.pi, EDGE_GRID_PER_STATE * size + 1)[1:-1]
    spacing = grid[0]
    near = open_loop_modes[np.abs(np.abs(open_loop_modes) - 1) < EDGE_NEAR_CIRCLE]
    offsets = spacing * 2.0 ** -np.arange(1, 60)       # down to a sixteenth of each mode's distance to the circle
    closer = offsets[np.newaxis, :] > np.abs(np.abs(near) - 1)[:, np.newaxis] / 16
    centres = np.abs(np.angle(near))[:, np.newaxis]
    extra = np.concatenate(((centres - offsets)[closer], (centres + offsets)[closer]))
    ends = spacing * 2.0 ** -np.arange(1, 50)             # towards z = 1 and z = -1 (poles of G sit there)
    theta = np.unique(np.clip(np.concatenate((grid, extra, ends, math.pi - ends)), 1e-15, math.pi - 1e-15))
    values = loop.transfer(theta)
    for _ in range(EDGE_REFINEMENTS):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):    # poles of G: refined below
            turn = np.abs(np.angle(values[1:] / values[:-1]))
        coarse = ~np.isfinite(turn) | (turn > EDGE_PHASE_STEP)
        coarse &= np.diff(theta) > 1e-13
        if not coarse.any():
            break
        if len(theta) + np.count_nonzero(coarse) > EDGE_POINTS_PER_STATE * size:
            return None                                 # G too wild to follow (extreme numbers): scan instead
        middle = (theta[:-1][coarse] + theta[1:][coarse]) / 2
        order = np.argsort(np.concatenate((theta, middle)))
        theta = np.concatenate((theta, middle))[order]
        values = np.concatenate((values, loop.transfer(middle)))[order]
    finite = np.isfinite(values)
    change = finite[:-1] & finite[1:] & (np.sign(values.imag[:-1]) != np.sign(values.imag[1:]))
    lower, upper = theta[:-1][change], theta[1:][change]
    sign_lower = np.sign(values.imag[:-1][change])
    for _ in range(EDGE_BISECTIONS):
        middle = (lower + upper) / 2
        same = np.sign(loop.transfer(middle).imag) == sign_lower
        lower, upper = np.where(same, middle, lower), np.where(same, upper, middle)
    crossings = loop.transfer((lower + upper) / 2)
    real = np.isfinite(crossings) & (np.abs(crossings.imag) <= EDGE_REAL_TOLERANCE * np.abs(crossings))
    gains = [1.0 / g.real for g in crossings[real] if g.real > 0]
    for theta_end in (0.0, math.pi):                    # z = 1 and z = -1, where G is real
        end = complex(loop.transfer(np.array([theta_end]))[0])
        if np.isfinite(end) and end.real > 0:          # (NaN: a pole of G there, q = 0)
            gains.append(1.0 / end.real)
    return gains


def scan_gain_intervals(loop: SampledLoop, scan: tuple[float, float] = RATIO_SCAN,
                        solves: list[int] | None = None) -> tuple[tuple[float, float], ...]:
    """The stable intervals of the gain by brute force: a log-spaced scan (RATIO_SCAN_POINTS, about 0.8 %
    apart) with every edge bisected to 1e-9 relative: one eigenvalue solve per point, some 1,300 in all
    (counted into solves[0] where given). What gain_stability did before it found the edges; kept to test
    and benchmark it against, and for the loops whose G is too wild to follow."""
    def spectrum(gain: float) -> LoopSpectrum:
        if solves is not None:
            solves[0] += 1
        return loop_spectrum(loop, gain)

    stable = lambda gain: spectrum(gain).stable
    # the verdict at the scan's points (ON_CIRCLE); an edge between two of them is where a modulus reaches 1
    edge = lambda good, bad: bisect_edge(lambda gain: spectrum(gain).moved_radius < 1, good, bad)
    points = np.unique(np.concatenate((np.geomspace(scan[0], scan[1], RATIO_SCAN_POINTS), [1.0])))
    flags = [stable(q) for q in points]
    intervals = []
    for i, flag in enumerate(flags):
        if flag and (i == 0 or not flags[i - 1]):
            start = float(points[0]) if i == 0 else edge(float(points[i]), float(points[i - 1]))
        if flag and (i == len(flags) - 1 or not flags[i + 1]):
            end = float(points[-1]) if i == len(flags) - 1 else edge(float(points[i]), float(points[i + 1]))
            intervals.append((start, end))
    return tuple(intervals)


def bisect_edge(stable: Callable[[float], bool], good: float, bad: float) -> float:
    """The stable end of [good, bad] (or [bad, good]) once the edge between them is known to RATIO_EDGE_TOLERANCE."""
    while abs(good - bad) > RATIO_EDGE_TOLERANCE * good:
        middle = (good + bad) / 2
        good, bad = (middle, bad) if stable(middle) else (good, middle)
    return good


def spectral_radius(design: Design, ratio: float) -> float:
    """Spectral radius of the exact discrete loop on y^(r) = b u for b = ratio * b_hat."""
    return loop_spectrum(sampled_loop(design, integrator_chain(design)), ratio).spectral_radius


def stable_ratio_intervals(design: Design) -> tuple[tuple[float, float], ...]:
    """The intervals of b/b_hat in [0.001, 4] where the exact discrete loop on y^(r) = b u is stable.

    Found from their edges (gain_stability), each to about 1e-12 relative; an edge at 0.001 or 4 is
    the scan limit, not a stability limit. The loop depends on b and b_hat only through b/b_hat
    (scale u by b_hat), so the intervals hold for any b_hat.
    """
    return gain_stability(sampled_loop(design, integrator_chain(design))).intervals


def stationary_gain(matrix: np.ndarray, column: np.ndarray, row: np.ndarray) -> float:
    """sqrt(sum_{k >= 0} (row matrix^k column)^2): the standard deviation of row @ X_k in
    X_{k+1} = matrix X_k + column n_k for white n_k of unit variance, once settled.

    Summed by doubling, P_2m = P_m + A^m P_m (A^m)^T (P_m the sum of the first m terms), until the
    sum no longer grows: about log2 of the settling samples steps. inf where it does not settle.
    """
    return float(stationary_gains(matrix, column[:, np.newaxis], row[np.newaxis])[0])


def stationary_gains(matrix: np.ndarray, columns: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """stationary_gain for several independent white inputs of unit variance (the columns, (S, k)) and several
    outputs (the rows, (j, S)): the std of each row @ X_k once settled, from the covariance
    sum_k A^k N N^T (A^k)^T (the discrete Lyapunov equation's solution) summed by doubling; inf where it does
    not settle."""
    covariance, power = columns @ columns.T, matrix.copy()
    totals = np.array([float(row @ covariance @ row) for row in rows])
    for doubling in range(NOISE_DOUBLINGS):
        with np.errstate(all="ignore"):
            covariance = covariance + power @ covariance @ power.T
            power = power @ power
        if not (np.all(np.isfinite(covariance)) and np.all(np.isfinite(power))):
            return np.full(len(rows), math.inf)
        previous, totals = totals, np.array([float(row @ covariance @ row) for row in rows])
        if 2 ** doubling > len(matrix) and np.all(totals - previous <= NOISE_TOLERANCE * totals):
            return np.sqrt(totals)
    return np.full(len(rows), math.inf)


# ---------------------------------------------------------------- reports

def json_number(value: float) -> float | None:
    """A number for JSON: None where it is not finite (JSON has no NaN or infinity)."""
    return float(value) if math.isfinite(value) else None


def margin_json(m: Margin | None) -> dict | None:
    """A Margin for JSON (None: null)."""
    return None if m is None else {"down": m.down, "up": m.up, "down_to_scan_limit": m.down_to_scan_limit,
                                   "up_to_scan_limit": m.up_to_scan_limit}


def checks_json(design: Design) -> dict:
    """The checks as a JSON-ready mapping (part of the generation summary); NaN becomes null."""
    checks = design.checks
    return {
        "passed": checks.passed,
        "region": {x: [lo, hi] for x, (lo, hi) in checks.region.items()},
        "region_source": checks.region_source,
        "b_ratio_min": json_number(checks.b_ratio_min),
        "b_ratio_max": json_number(checks.b_ratio_max),
        "stable_ratio_interval": list(checks.stable_ratio_interval) if checks.stable_ratio_interval else None,
        "stable_ratio_intervals": [list(interval) for interval in checks.stable_ratio_intervals],
        "ratio_scan": list(RATIO_SCAN),
        "spectral_radius_max": json_number(checks.spectral_radius_max),
        "spectral_radius_at_b_hat": json_number(checks.spectral_radius_at_b_hat),
        "b_margin": margin_json(checks.b_margin),
        "plant_loops": [{
            **plant_loop_json(loop),
            "stable_gain_intervals": [list(interval) for interval in loop.stable_gain_intervals],
            "margin": margin_json(loop.margin), "noise_to_input": json_number(loop.noise_to_input),
        } for loop in checks.plant_loops],
        "plant_notes": list(checks.plant_notes),
        "margin": json_number(checks.margin),
        "noise_to_input": json_number(checks.noise_to_input),
        "input_noise_std": json_number(checks.input_noise_std),
        **verdicts_json(checks),
    }


def plant_loop_json(loop: PlantLoopCheck) -> dict:
    """What the single-input and the MIMO checks say alike of the loop around the plant at one point."""
    several = isinstance(loop.input, tuple)
    inputs = list(loop.input) if several else [loop.input]
    coordinates = snapped([*loop.state.values(), *inputs])      # Newton's residues are written as 0
    state, inputs = coordinates[:len(loop.state)], coordinates[len(loop.state):]
    return {"point": loop.label, "state": dict(zip(loop.state, state)),
            "input": inputs if several else inputs[0],
            "spectral_radius": json_number(loop.spectral_radius), "moved_radius": json_number(loop.moved_radius),
            "frequency": json_number(loop.frequency), "verdict": loop.verdict,
            "fixed_modes": [[mode.real, mode.imag] for mode in loop.fixed_modes]}


def verdicts_json(checks) -> dict:
    """The last keys of the checks' JSON, single-input and MIMO alike."""
    return {"not_covered": list(NOT_COVERED), "zero_dynamics": checks.zero_dynamics,
            "warnings": list(checks.warnings), "failures": list(checks.failures)}


def format_checks(design: Design) -> str:
    """The checks as a few lines of text for people."""
    checks = design.checks
    lines = [
        f"design checks for {design.name} ({design.plant_file}):",
        f"  discrete loop: r = {design.relative_degree}, Ts = {design.sample_time:g} s, "
        f"d = {design.tdc_delay_samples}, ds = {design.tdo_delay_samples}, b_hat = {design.b_hat:g}",
        f"  b(x)/b_hat over {region_text(checks.region)}: [{checks.b_ratio_min:.4g}, {checks.b_ratio_max:.4g}]",
        f"    ({'the check region: ' if checks.region_source == GIVEN else 'the default check region: '}"
        f"{checks.region_source})",
        f"  exact discrete loop on y^(r) = b u: {stability_text(checks.stable_ratio_intervals)}"
        + ("" if checks.stable_ratio_interval
           else f" (unstable at b = b_hat: spectral radius {checks.spectral_radius_at_b_hat:.6g})"),
        f"  worst spectral radius over that range: {checks.spectral_radius_max:.6g}",
    ]
    if checks.b_margin is not None:
        lines.append(f"  margin: b may {margin_text(checks.b_margin)} before that loop is unstable")
    lines.append("  exact discrete loop around the plant's linearization (design model, nominal parameters):")
    for loop in checks.plant_loops:
        radius = f"spectral radius {loop.spectral_radius:.6g}"
        if loop.verdict == "marginal":
            radius += f" (hidden modes of the plant; the others up to {loop.moved_radius:.6g})"
        elif loop.verdict == "unstable":
            radius += f" at {loop.frequency:.4g} rad/s"
        text = f"    {loop.label} ({point_text(loop.state, loop.input)}): {radius}, {loop.verdict}"
        lines.append(text + (f"; b may {margin_text(loop.margin)}" if loop.margin else ""))
    lines += [f"    ({note})" for note in checks.plant_notes]
    lines.append(f"  zero dynamics: {checks.zero_dynamics}")
    if math.isfinite(checks.noise_to_input):
        noise = f"  noise: std of u per unit of white measurement noise {checks.noise_to_input:.4g}"
        if math.isfinite(checks.input_noise_std):
            noise += f"; for simulation.noise and quantization a std of u of {checks.input_noise_std:.4g}"
        lines.append(noise)
    lines.append(f"  these checks are linear, around the points above; not covered: {', '.join(NOT_COVERED)}")
    lines += [f"  WARNING: {warning}" for warning in checks.warnings]
    lines += [f"  FAILED: {failure}" for failure in checks.failures] or ["  passed"]
    return "\n".join(lines)


def margin_text(margin: Margin) -> str:
    at_least = lambda limited: "at least " if limited else ""
    return (f"fall by a factor {at_least(margin.down_to_scan_limit)}{margin.down:.4g} or rise by a factor "
            f"{at_least(margin.up_to_scan_limit)}{margin.up:.4g}")
