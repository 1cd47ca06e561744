"""Tuning: the design numbers a user should not have to guess (`iol-gen tune`).

The plant file gives what the loop must do (design.sample_time, design.reference_model) and where
it must hold (design.check_region, input_limits, simulation.noise, the simulated plant). Every
design key it gives is held; the others are searched:

1. a grid over the TDC delay d, the TDO delay ds, the observer's poles (one real pole, repeated
   r times, on a geometric ladder from POLE_MULTIPLE times the reference model's fastest pole up to
   |p| Ts = POLE_LIMIT) and alpha (TuneOptions holds the grid);
2. for each grid point the stable b/b_hat intervals of the exact sampled loop on y^(r) = b u
   (toolchain.design.stable_ratio_intervals, found from their edges) fix b_hat: the geometric centre
   of the widest interval for the b(x) range over the check region, to B_HAT_DIGITS digits. The
   margin this leaves (the factor b may move, down or up, before the loop is unstable) bounds the
   design's margin from above;
3. in order of that bound, the full checks of `generate` (toolchain.design.make_design: the nominal
   loop and the loop around the plant's linearization at the operating point and the command's
   steady state); a design is kept when it passes, its margin is at least min_margin, and the
   predicted std of u (measurement noise and quantization through the linear loop) is within
   noise_budget of the input range. Best-first: the designs come out by their full margin, largest
   first, and only as many are checked as that order needs (all of them with `exhaustive`);
4. the best of them by margin are simulated (toolchain.simulate, simulation.duration, on the
   simulated plant) until `shortlist` runs settled; those rank by the rms of y - y_m.

The same file gives the same result: the grid, the checks and the runs are deterministic.
`tune_pid` tunes the comparison PID by the ITAE of the simulated step. `write_tuned` writes the plant
file with the chosen values through a round-trip YAML reader (ruamel.yaml): comments and every
other key stay as they were.
"""
from __future__ import annotations

import dataclasses
import heapq
import io
import itertools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np
from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq

from .analysis import Analysis, AnalysisLimits, analyze
from .design import (MARGIN_WARNING, RATIO_SCAN, Design, DesignChecks, make_design, measurement_noise_std,
                     stable_ratio_intervals)
from .errors import PlantError, quoted
from .expr import Limits
from .loop import plant_linearization
from .metrics import itae
from .output import write_file
from .simulation import SimulationResult, simulate
from .spec import (MAX_FILE_BYTES, PidSpec, PlantSpec, design_block, line_of, read_bounded, simulation_block,
                   with_blocks)
from .spec import compose_plant, decode_plant, plain_plant, validate_plant    # the reader's stages: tune completes a design block in between

TDC_DELAYS = (1, 2, 3, 5)                  # d [samples]
TDO_DELAYS = (1, 2, 4, 8)                  # ds [samples]
ALPHAS = (0.1, 0.2, 0.4, 0.6, 0.8, 0.95)
POLE_COUNT = 5                             # observer poles on the ladder ...
POLE_MULTIPLE = 3.0                        # ... from this times the reference model's fastest pole ...
POLE_LIMIT = 0.5                           # ... up to |p| Ts = this (well below the Nyquist rate)
B_HAT_DIGITS = 3                           # b_hat and the poles are written to this many digits
MIN_MARGIN = 1.0 + MARGIN_WARNING          # a tuned design is never within the checks' warning band
MARGIN_GOAL = 2.0                          # b may halve or double: margins beyond count as equal
GOAL_SPARE = 1.1                           # b_hat aims at the goal with 10 % to spare
NOISE_BUDGET = 0.05                        # predicted std of u at most this fraction of the input range
SHORTLIST = 5                              # simulated designs that must settle ...
MAX_SIMULATIONS = 10                       # ... out of at most this many runs
SHOWN = 5                                  # designs in the printed table

PID_KP_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)    # times kp0 = 1 / |G| at the reference model's bandwidth
PID_KI_FACTORS = (0.0, 0.25)                   # times kp0 * bandwidth
PID_KD_FACTORS = (0.0, 0.5, 2.0)               # times kp0 / bandwidth

LINE_END = re.compile(r"\r\n?|\n")          # the line ends of YAML (CRLF, CR, LF)

SEARCHABLE = ("tdc.b_hat", "tdc.delay", "tdo.observer", "tdo.alpha", "tdo.delay")
PID_KEYS = ("pid.kp", "pid.ki", "pid.kd", "pid.cutoff")
FREE_NAMES = ("tdc", "tdo", "pid", "tdc.b_hat", "tdc.delay", "tdo.gains", "tdo.poles", "tdo.alpha", "tdo.delay",
              *PID_KEYS)


# ---------------------------------------------------------------- what tune reads

@dataclass(frozen=True)
class TuneSource:
    """A plant to tune: the plant (keys tune searches hold placeholders), what the file fixes, its text."""
    plant: PlantSpec
    fixed: frozenset[str]           # design keys held: "tdc.b_hat", "tdo.observer", "pid.kp", ...
    text: str | None                # the file's text (for write_tuned); None for a mapping or a PlantSpec


def read_source(source: str | Path | Mapping | PlantSpec, free: Iterable[str] = (),
                limits: Limits = Limits()) -> TuneSource:
    """The plant of a path, a mapping (plant_from_dict's) or a PlantSpec, with what it fixes.

    A file or mapping may leave out design.tdc and design.tdo, or any of their keys: those are
    searched. It must give design.sample_time and design.reference_model. A PlantSpec always has
    tdc and tdo (the reader requires them): all its keys are held unless `free` names them. `free`
    releases held keys: tdc, tdo, pid, or one key such as tdc.b_hat or tdo.poles.
    """
    free = tuple(free)
    for name in free:
        if name not in FREE_NAMES:
            raise PlantError(f"unknown key {quoted(name)}; the keys tune can search: {', '.join(FREE_NAMES)}",
                             _file_of(source), "--free")
    if isinstance(source, PlantSpec):
        if source.is_mimo:
            raise _multi_input(source.file, line_of(source.lines, "inputs"), len(source.inputs))
        if source.design is None:
            raise _missing(source.file, None, "design", ("sample_time", "reference_model"))
        given = _given_keys(design_block(source.design))
        return TuneSource(source, _released(given, free), None)
    if isinstance(source, Mapping):                     # checked as plant_from_dict checks a mapping
        return _completed(plain_plant(source), {}, "<plant>", free, limits, None)
    file = str(source)
    return read_text(decode_plant(read_bounded(source, MAX_FILE_BYTES, file), file), file, free, limits)


def read_text(text: str, file: str, free: Iterable[str] = (), limits: Limits = Limits()) -> TuneSource:
    """read_source of a plant file's text."""
    data, lines = compose_plant(text, file)
    return _completed(data, lines, file, tuple(free), limits, text)


def _completed(data: Any, lines: Mapping[str, int], file: str, free: Sequence[str], limits: Limits,
               text: str | None) -> TuneSource:
    inputs = data.get("inputs") if isinstance(data, dict) else None
    if isinstance(inputs, list) and len(inputs) > 1:
        raise _multi_input(file, lines.get("inputs"), len(inputs))
    design = data.get("design") if isinstance(data, dict) else None
    if not isinstance(design, dict):
        raise _missing(file, lines.get("design"), "design", ("sample_time", "reference_model"))
    missing = [key for key in ("sample_time", "reference_model") if key not in design]
    if missing:
        raise _missing(file, lines.get("design"), "design", missing)
    given = _given_keys(design)
    _complete(design)
    return TuneSource(validate_plant(data, lines, file, limits), _released(given, free), text)


def _file_of(source: Any) -> str:
    return source.file if isinstance(source, PlantSpec) else "<plant>" if isinstance(source, Mapping) else str(source)


def _missing(file: str, line: int | None, key: str, missing: Sequence[str]) -> PlantError:
    names = " and ".join(f"design.{name}" for name in missing)
    return PlantError(f"tune needs {names}: the sample time and the behaviour wanted (the reference model) are "
                      f"the engineer's to choose, the rest is searched; for example\n"
                      f"  design:\n    sample_time: 0.001\n    reference_model: {{poles: [-4, -5]}}   "
                      f"# one pole per order of the relative degree", file, key, line)


def _multi_input(file: str, line: int | None, count: int) -> PlantError:
    return PlantError(f"tune searches single-input designs; this plant has {count} inputs: give its MIMO design by "
                      f"hand (docs/mimo.md) and check it with `iol-gen generate`", file, "inputs", line)


def _given_keys(design: Mapping) -> set[str]:
    """The searchable design keys a design block gives ("tdo.observer" for tdo.gains or tdo.poles)."""
    given = set()
    for block, keys in (("tdc", ("b_hat", "delay")), ("tdo", ("alpha", "delay")), ("pid", ("kp", "ki", "kd", "cutoff"))):
        values = design.get(block)
        if isinstance(values, Mapping):
            given |= {f"{block}.{key}" for key in keys if key in values}
            if block == "tdo" and ("gains" in values or "poles" in values):
                given.add("tdo.observer")
    return given


def _released(given: set[str], free: Sequence[str]) -> frozenset[str]:
    def freed(key: str) -> bool:
        block = key.split(".")[0]
        names = {key, block} | ({"tdo.gains", "tdo.poles"} if key == "tdo.observer" else set())
        return any(name in names for name in free)
    return frozenset(key for key in given if not freed(key))


def _complete(design: dict) -> None:
    """Placeholders for the tdc and tdo keys a design block leaves out (the reader requires them);
    tune replaces every one of them before a design is checked."""
    step = design["sample_time"]
    tdc = design.setdefault("tdc", {})
    tdo = design.setdefault("tdo", {})
    if isinstance(tdc, dict):
        tdc.setdefault("b_hat", 1.0)
        tdc.setdefault("delay", step)
    if isinstance(tdo, dict):
        if "gains" not in tdo and "poles" not in tdo:
            tdo["poles"] = [-1.0]
        tdo.setdefault("alpha", 1.0)
        tdo.setdefault("delay", step)


# ---------------------------------------------------------------- options and results

@dataclass(frozen=True)
class TuneOptions:
    """The grid and the criteria of `tune` (the defaults: the module's constants)."""
    tdc_delays: tuple[int, ...] = TDC_DELAYS
    tdo_delays: tuple[int, ...] = TDO_DELAYS
    observer_poles: tuple[float, ...] | None = None   # repeated real poles [rad/s, < 0]; None: the ladder
    alphas: tuple[float, ...] = ALPHAS
    min_margin: float = MIN_MARGIN
    margin_goal: float = MARGIN_GOAL
    noise_budget: float = NOISE_BUDGET                 # fraction of input_limits' range
    shortlist: int = SHORTLIST
    max_simulations: int = MAX_SIMULATIONS
    exhaustive: bool = False                           # check every grid point in full, not only the best
    parameter_sets: tuple[Mapping[str, float], ...] = ({},)   # every design must pass at each (parameters of
                                                       # the design model and of the simulated plant)


@dataclass(frozen=True)
class Candidate:
    """One grid point, with the b_hat its stable intervals give (_choose_b_hat) and the margin that leaves."""
    tdc_delay_samples: int
    tdo_delay_samples: int
    observer_pole: float | None        # the repeated real pole [rad/s]; None: the file's observer
    alpha: float
    b_hat: float
    stable_interval: tuple[float, float] | None   # b/b_hat interval of the nominal loop holding the b range
    bound: float                       # the margin of the nominal loop over the b range: >= the full margin
    span: float = 0.0                  # hi / lo of its widest stable interval (0: none)


@dataclass(frozen=True, eq=False)
class TunedDesign:
    """A checked candidate: its plant (design block filled in), checks per parameter set, runs."""
    candidate: Candidate
    plant: PlantSpec
    design: Design                     # at the first parameter set
    checks: tuple[DesignChecks, ...]   # one per parameter set
    margin: float                      # min of the bound and every check's margin
    noise_to_input: float              # the largest over the parameter sets
    input_noise_std: float             # likewise; NaN without noise or quantization
    rejected: str | None = None        # why it is not ranked; None: accepted
    runs: tuple[SimulationResult, ...] = ()       # one per parameter set, when simulated

    @property
    def tracking_rms(self) -> float:
        """The largest rms of y - y_m over the runs (NaN when not simulated, inf when one diverged)."""
        if not self.runs:
            return math.nan
        return max(math.inf if run.diverged else run.tracking_rms for run in self.runs)

    @property
    def settled(self) -> bool | None:
        return all(run.settled for run in self.runs) if self.runs else None

    def to_json(self) -> dict:
        """One entry of `tune --json`'s designs."""
        c = self.candidate
        return {"design": design_block(self.plant.design), "stable_interval": _listed(c.stable_interval),
                "margin": self.margin, "noise_to_input": self.noise_to_input,
                "input_noise_std": self.input_noise_std, "tracking_rms": self.tracking_rms if self.runs else None,
                "settled": self.settled, "diverged": any(run.diverged for run in self.runs) if self.runs else None,
                "tdc_delay_samples": c.tdc_delay_samples, "tdo_delay_samples": c.tdo_delay_samples,
                "observer_pole": c.observer_pole, "warnings": sorted({w for checks in self.checks for w in checks.warnings}),
                "rejected": self.rejected}


@dataclass(frozen=True, eq=False)
class Tuning:
    """What `tune` found: the designs, best first (designs[0] is chosen), and how the search went."""
    source: TuneSource
    designs: tuple[TunedDesign, ...]   # the simulated (or, without a simulation block, the best) designs
    fixed: tuple[str, ...]             # design keys held, as plant-file paths
    searched: tuple[str, ...]
    b_range: tuple[float, float]       # b(x) over the check region and every parameter set
    candidates: tuple[Candidate, ...]  # the grid, in its order, each with its b_hat and bound
    checked: tuple[TunedDesign, ...]   # every design checked in full, in the order they were
    simulated: int                     # designs simulated
    why: str                           # one line on why designs[0] won
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.designs)

    def __getitem__(self, index: int) -> TunedDesign:
        return self.designs[index]

    @property
    def grid(self) -> int:
        return len(self.candidates)

    @property
    def nominal(self) -> int:
        """Grid points with a stable nominal loop over the b range."""
        return sum(c.bound > 1 for c in self.candidates)

    def __iter__(self) -> Iterator[TunedDesign]:
        return iter(self.designs)

    @property
    def plant(self) -> PlantSpec:
        """The plant with the chosen design."""
        return self.designs[0].plant

    def to_json(self) -> dict:
        """What `iol-gen tune --json` prints."""
        return {"controller": "tdo", "designs": [d.to_json() for d in self.designs], "chosen": 0,
                "fixed": list(self.fixed), "searched": list(self.searched), "b_range": list(self.b_range),
                "grid": self.grid, "nominal_stable": self.nominal, "checked": len(self.checked),
                "simulated": self.simulated, "why": self.why, "notes": list(self.notes)}


# ---------------------------------------------------------------- the plant's side

@dataclass(frozen=True, eq=False)
class _Scenario:
    """The plant at one parameter set: b(x), the linearization and the b range over the check region."""
    values: Mapping[str, float]
    plant: PlantSpec
    b_function: Callable[[np.ndarray], np.ndarray]
    linearization: Any
    b_range: tuple[float, float]


def b_function_at(plant: PlantSpec, analysis: Analysis) -> Callable[[np.ndarray], np.ndarray]:
    """b(x) of the analysis with `plant`'s parameter values (a parameter set of its own)."""
    evaluate = analysis.graph.numeric_function([analysis.b], plant.states, plant.parameters)
    return lambda points: evaluate(points)[:, 0]


def with_parameters(plant: PlantSpec, values: Mapping[str, float]) -> PlantSpec:
    """The plant with the nominal values of some parameters changed (the design model's)."""
    symbols = {symbol.name: symbol for symbol in plant.parameters}
    unknown = [name for name in values if name not in symbols]
    if unknown:
        raise plant.error("parameters", f"no parameter {unknown[0]!r} to change; the parameters are "
                                        f"{', '.join(symbols) or 'none'}")
    return dataclasses.replace(plant, parameters={**plant.parameters,
                                                  **{symbols[name]: float(v) for name, v in values.items()}})


def _designable(plant: PlantSpec, analysis: Analysis) -> str:
    """The zero-dynamics classification, or a PlantError where no design of this law can pass."""
    if analysis.relative_degree is None:
        raise plant.error("h", "the input never reaches the output (no relative degree): no controller can be tuned")
    if not analysis.well_defined:
        raise plant.error("operating_point", "the relative degree is not well defined at the operating point "
                          "(b(x0) = 0): the law divides by b_hat ~ b, so no TDC design can pass its checks there; "
                          "choose another operating point or output")
    classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
    if classification == "non_minimum_phase":
        raise plant.error("h", "the zero dynamics are non-minimum-phase: input/output linearization would make the "
                               "internal states diverge, so no design of this law can pass its checks; choose "
                               "another output")
    return classification


# ---------------------------------------------------------------- the search

def tune(source: str | Path | Mapping | PlantSpec | TuneSource, free: Iterable[str] = (), options: TuneOptions = TuneOptions(),
         analysis: Analysis | None = None, limits: Limits = Limits(),
         analysis_limits: AnalysisLimits = AnalysisLimits(), progress: Callable[[float], None] | None = None) -> Tuning:
    """The TDC + TDO designs of the plant, best first; PlantError (exit 2) when none passes, saying
    what to relax. See the module's help for the search."""
    report = progress or (lambda fraction: None)
    read = source if isinstance(source, TuneSource) else read_source(source, free, limits)
    plant = read.plant
    analysis = analysis if analysis is not None else analyze(plant, analysis_limits)
    classification = _designable(plant, analysis)
    r = analysis.relative_degree
    searched = tuple(f"design.{key}".replace("observer", "poles") for key in SEARCHABLE if key not in read.fixed)
    fixed = tuple(_held_path(key, plant) for key in SEARCHABLE if key in read.fixed)

    first = _plant_with(plant, _block(plant, read.fixed, r, TDC_DELAYS[0], TDO_DELAYS[0],
                                      _ladder(plant, r, options)[0], ALPHAS[0], 1.0))
    base = make_design(first, r, analysis.b_function(), classification, force=True)
    scenarios = [_scenario(first, analysis, values, classification, r) for values in options.parameter_sets]
    b_range = (min(s.b_range[0] for s in scenarios), max(s.b_range[1] for s in scenarios))
    if not (math.isfinite(b_range[0]) and math.isfinite(b_range[1]) and b_range[0] * b_range[1] > 0):
        raise plant.error("design.check_region", f"b(x) ranges over [{b_range[0]:.4g}, {b_range[1]:.4g}] in the "
                          f"check region: it vanishes or changes sign there, so no b_hat fits; narrow "
                          f"design.check_region to where b(x) keeps its sign")

    candidates = _candidates(plant, read.fixed, base, r, b_range, options, lambda f: report(0.3 * f))
    nominal = [c for c in candidates if c.bound > 1]
    if not nominal:
        raise plant.error("design", _nothing_passes(plant, read, b_range, candidates, [], [], options))
    # margins beyond the checks' scan of the gain (a factor 4 up, 1000 down) are not told apart
    cap = min(RATIO_SCAN[1], 1 / RATIO_SCAN[0]) if any(s.linearization.points for s in scenarios) else math.inf
    ceiling = min(options.margin_goal, cap)
    order = sorted(nominal, key=lambda c: (-min(c.bound, ceiling), -c.span))
    if options.exhaustive:
        order = [c for c in order if c.bound >= options.min_margin]

    checked: list[TunedDesign] = []

    def evaluate(candidate: Candidate) -> TunedDesign:
        tuned = _evaluate(plant, read.fixed, r, candidate, scenarios, classification, options)
        checked.append(tuned)
        if options.exhaustive and len(checked) % max(1, len(order) // 10) == 0:
            report(0.3 + 0.3 * len(checked) / len(order))
        return tuned

    if options.exhaustive:
        ranked = [t for t in map(evaluate, order) if t.rejected is None]
        stream = iter(sorted(ranked, key=lambda t: (-min(t.margin, ceiling), -t.candidate.span)))
    else:
        stream = _best_first(order, evaluate, options, ceiling)
    designs, notes = _simulated(plant, stream, scenarios, options, lambda f: report(0.6 + 0.4 * f))
    report(1.0)
    accepted = [d for d in designs if d.rejected is None]
    if not accepted:
        raise plant.error("design", _nothing_passes(plant, read, b_range, candidates, checked, designs, options))
    return Tuning(read, tuple(designs), fixed, searched, b_range,
                  tuple(candidates), tuple(checked), sum(bool(d.runs) for d in designs),
                  _why(designs), tuple(notes))


def _held_path(key: str, plant: PlantSpec) -> str:
    """The plant-file path of a held key: the observer is tdo.gains or tdo.poles, as the file gives it."""
    if key == "tdo.observer":
        key = "tdo.gains" if plant.design.tdo.gains is not None else "tdo.poles"
    return f"design.{key}"


def _scenario(plant: PlantSpec, analysis: Analysis, values: Mapping[str, float], classification: str,
              r: int) -> _Scenario:
    at = with_parameters(plant, values)
    b_function = b_function_at(at, analysis)
    design = make_design(at, r, b_function, classification, force=True)
    linearization = plant_linearization(at, design)
    checks = design.checks
    low, high = sorted((checks.b_ratio_min * design.b_hat, checks.b_ratio_max * design.b_hat))
    return _Scenario(dict(values), at, b_function, linearization, (low, high))


def _ladder(plant: PlantSpec, r: int, options: TuneOptions) -> tuple[float | None, ...]:
    """The observer poles searched: the options', the file's (None), or the geometric ladder."""
    if options.observer_poles is not None:
        return tuple(float(p) for p in options.observer_poles)
    spec = plant.design
    model = spec.reference_model
    if model.poles is not None:
        fastest = max(abs(p) for p in model.poles)
    else:
        fastest = float(np.max(np.abs(np.roots([1.0, *(-a for a in reversed(model.coefficients))]))))
    top = POLE_LIMIT / spec.sample_time
    low = min(POLE_MULTIPLE * fastest, top)
    return tuple(-_digits(p) for p in np.geomspace(low, top, POLE_COUNT)) if low < top else (-_digits(top),)


def _digits(value: float) -> float:
    """`value` to B_HAT_DIGITS significant digits, a whole number where it is one."""
    rounded = float(f"{value:.{B_HAT_DIGITS}g}")
    return float(int(rounded)) if rounded.is_integer() and abs(rounded) < 1e15 else rounded


def _candidates(plant: PlantSpec, fixed: frozenset[str], base: Design, r: int, b_range: tuple[float, float],
                options: TuneOptions, progress: Callable[[float], None]) -> list[Candidate]:
    """Every grid point with its b_hat and the margin of its nominal loop over the b range."""
    spec = plant.design
    d_values = (base.tdc_delay_samples,) if "tdc.delay" in fixed else options.tdc_delays
    ds_values = (base.tdo_delay_samples,) if "tdo.delay" in fixed else options.tdo_delays
    poles = (None,) if "tdo.observer" in fixed else _ladder(plant, r, options)
    alphas = (spec.tdo.alpha,) if "tdo.alpha" in fixed else options.alphas
    grid = list(itertools.product(d_values, ds_values, poles, alphas))
    candidates = []
    for i, (d, ds, pole, alpha) in enumerate(grid):
        gains = base.tdo_gains if pole is None else _gains(pole, r)
        unit = dataclasses.replace(base, b_hat=1.0, tdc_delay_samples=d, tdo_delay_samples=ds, tdo_gains=gains,
                                   alpha=alpha)
        intervals = stable_ratio_intervals(unit)
        b_hat, interval, bound = _choose_b_hat(intervals, b_range, spec.tdc.b_hat if "tdc.b_hat" in fixed else None,
                                               options.margin_goal)
        span = max((hi / lo for lo, hi in intervals), default=0.0)
        candidates.append(Candidate(d, ds, pole, alpha, b_hat, interval, bound, span))
        if i % max(1, len(grid) // 10) == 0:
            progress(i / len(grid))
    return candidates


def _gains(pole: float, r: int) -> tuple[float, ...]:
    """K_1 ... K_r of the observer with r poles at `pole`: s^r - K_1 s^(r-1) - ... - K_r = (s - pole)^r."""
    return tuple(-float(c) for c in np.poly(np.full(r, pole))[1:])


def _choose_b_hat(intervals: Sequence[tuple[float, float]], b_range: tuple[float, float], b_hat: float | None,
                  goal: float) -> tuple[float, tuple[float, float] | None, float]:
    """(b_hat, the stable interval holding b / b_hat, the margin there; 0 where none holds it).

    b_hat given: that one. Else, in each interval wide enough: the margin may reach `goal` both ways
    (b may move by that factor down and up): the b_hat nearest to b (the geometric mean of b / b_hat
    over the range nearest 1) that keeps it; where it cannot, the geometric centre, the largest margin.
    To B_HAT_DIGITS digits. The goal is aimed at with GOAL_SPARE to spare: the loops around the plant
    may have a little less margin than the nominal one, and rounding takes a little."""
    sign = 1.0 if b_range[0] > 0 else -1.0
    low, high = sorted(abs(b) for b in b_range)
    middle, half = math.sqrt(low * high), math.sqrt(high / low)      # b's geometric mean; range = middle /* half
    aim = goal * GOAL_SPARE
    choices = [b_hat] if b_hat is not None else []
    for lo, hi in intervals if b_hat is None else ():
        if hi / lo <= high / low:
            continue
        centre = math.sqrt(lo * hi)                                   # b / b_hat at the middle of b's range
        near = min(max(1.0, lo * aim * half), hi / (aim * half)) if hi / lo > (aim * half) ** 2 else centre
        choices.append(sign * _digits(middle / near))
    best = (b_hat if b_hat is not None else math.nan, None, 0.0)
    for choice in choices:
        q_low, q_high = sorted((b_range[0] / choice, b_range[1] / choice))
        for lo, hi in intervals:
            margin = min(q_low / lo, hi / q_high)
            if lo < q_low and q_high < hi and min(margin, goal) > min(best[2], goal):
                best = (choice, (float(lo), float(hi)), float(margin))
    return best


def _block(plant: PlantSpec, fixed: frozenset[str], r: int, d: int, ds: int, pole: float | None, alpha: float,
           b_hat: float) -> dict:
    """The plant's design block with a candidate's values in the keys tune searches."""
    block = design_block(plant.design)
    step = plant.design.sample_time
    tdc, tdo = block["tdc"], block["tdo"]
    if "tdc.b_hat" not in fixed:
        tdc["b_hat"] = b_hat
    if "tdc.delay" not in fixed:
        tdc["delay"] = _seconds(d, step)
    if "tdo.observer" not in fixed:
        tdo.pop("gains", None)
        tdo["poles"] = [pole] * r
    if "tdo.alpha" not in fixed:
        tdo["alpha"] = alpha
    if "tdo.delay" not in fixed:
        tdo["delay"] = _seconds(ds, step)
    return block


def _seconds(samples: int, sample_time: float) -> float:
    return float(f"{samples * sample_time:.12g}")


def _plant_with(plant: PlantSpec, block: Mapping) -> PlantSpec:
    """`plant` with this design block, validated as a file's is."""
    simulation = simulation_block(plant.simulation) if plant.simulation is not None else None
    return with_blocks(plant, block, simulation, ("design.tdc", "design.tdo", "design.pid"))


def _evaluate(plant: PlantSpec, fixed: frozenset[str], r: int, candidate: Candidate, scenarios: Sequence[_Scenario],
              classification: str, options: TuneOptions) -> TunedDesign:
    """The full checks of one candidate at every parameter set, and whether it is kept."""
    c = candidate
    tuned = _plant_with(plant, _block(plant, fixed, r, c.tdc_delay_samples, c.tdo_delay_samples, c.observer_pole,
                                      c.alpha, c.b_hat))
    designs = [make_design(with_parameters(tuned, s.values), r, s.b_function, classification, force=True,
                           linearize=lambda unchecked, s=s: s.linearization) for s in scenarios]
    checks = tuple(d.checks for d in designs)
    margins = [c.bound, *(ch.margin for ch in checks)]
    margin = min(margins) if all(math.isfinite(m) for m in margins) else math.nan
    noise = max(ch.noise_to_input for ch in checks)
    stds = [ch.input_noise_std for ch in checks]        # NaN: the plant file names no measurement noise
    noise_std = max(stds) if all(math.isfinite(v) for v in stds) else math.nan
    design = designs[0]
    rejected = None
    failures = [failure for ch in checks for failure in ch.failures]
    limits = design.input_limits
    budget = options.noise_budget * (limits[1] - limits[0]) if limits else math.inf
    if failures:
        rejected = "fails its checks: " + failures[0]
    elif not margin >= options.min_margin:
        rejected = f"margin {margin:.4g} below {options.min_margin:g}"
    elif budget < math.inf and measurement_noise_std(tuned) is not None and not noise_std <= budget:
        rejected = f"predicted std of u {noise_std:.4g} above the noise budget {budget:.4g}"
    return TunedDesign(c, tuned, design, checks, margin, noise, noise_std, rejected)


def _best_first(order: Sequence[Candidate], evaluate: Callable[[Candidate], TunedDesign],
                options: TuneOptions, ceiling: float) -> Iterator[TunedDesign]:
    """The accepted designs by rank, best first, checking only as many as that needs. The rank is the
    margin up to `ceiling` (the goal, or the most the checks tell apart), then the span of the stable
    b/b_hat interval (wider first). A design's margin is at most its candidate's bound, and `order`
    is by min(bound, ceiling), then span: a checked design ranks above every unchecked one once its
    rank is at least their best possible."""
    heap: list[tuple[float, float, int, TunedDesign]] = []
    for index, candidate in enumerate(order):
        possible = (-min(candidate.bound, ceiling), -candidate.span)
        while heap and heap[0][:2] <= possible:
            yield heapq.heappop(heap)[3]
        if candidate.bound < options.min_margin:
            break
        tuned = evaluate(candidate)
        if tuned.rejected is None:
            heapq.heappush(heap, (-min(tuned.margin, ceiling), -candidate.span, index, tuned))
    while heap:
        yield heapq.heappop(heap)[3]


def _simulated(plant: PlantSpec, stream: Iterator[TunedDesign], scenarios: Sequence[_Scenario],
               options: TuneOptions, progress: Callable[[float], None]) -> tuple[list[TunedDesign], list[str]]:
    """The shortlist: the best by margin simulated until `shortlist` settled (or max_simulations ran),
    ranked by tracking; without a simulation block, the best by margin, not simulated."""
    if plant.simulation is None:
        designs = list(itertools.islice(stream, options.shortlist))
        return designs, ["no simulation block: the designs are ranked by margin, not simulated"]
    runs, good, bad = 0, [], []
    for tuned in stream:                # (the stream checks designs as they are asked for: stop first)
        results = tuple(simulate(tuned.plant, tuned.design, "tdo", parameter_overrides=s.values or None)
                        for s in scenarios)
        runs += 1
        progress(min(1.0, runs / options.shortlist))
        simulated = dataclasses.replace(tuned, runs=results)
        if simulated.settled:
            good.append(simulated)
        else:
            what = "diverged" if any(run.diverged for run in results) else "did not settle"
            bad.append(dataclasses.replace(simulated, rejected=f"{what} on the simulated plant"))
        if runs >= options.max_simulations or len(good) >= options.shortlist:
            break
    good.sort(key=lambda t: (t.tracking_rms, -t.margin))
    return good + bad, []


def _why(designs: Sequence[TunedDesign]) -> str:
    best = designs[0]
    kept = [d for d in designs if d.rejected is None]
    noise = (f", predicted std of u {best.input_noise_std:.3g}" if math.isfinite(best.input_noise_std) else "")
    if not best.runs:
        return (f"the largest margin ({best.margin:.3g}: b may move by that factor before a loop is unstable) "
                f"of the designs that pass the checks{noise}")
    runner = f"; the next best tracks at {kept[1].tracking_rms:.3g}" if len(kept) > 1 else ""
    return (f"the smallest tracking error (rms {best.tracking_rms:.3g}) of the {len(kept)} simulated designs that "
            f"settled, chosen from those with the largest margins (its margin {best.margin:.3g}{noise}){runner}")


def _nothing_passes(plant: PlantSpec, read: TuneSource, b_range: tuple[float, float], candidates: Sequence[Candidate],
                    checked: Sequence[TunedDesign], simulated: Sequence[TunedDesign], options: TuneOptions) -> str:
    """No design passes: what stopped them, and what to relax."""
    factor = b_range[1] / b_range[0]
    lines = [f"no design passes (of {len(candidates)} searched): "]
    widest = max((c for c in candidates if c.stable_interval), key=lambda c: c.bound, default=None)
    span = max(c.span for c in candidates)
    if not any(c.bound > 1 for c in candidates) and span <= factor:
        lines[0] += (f"b(x) varies by a factor {factor:.4g} over the check region ({b_range[0]:.4g} to "
                     f"{b_range[1]:.4g}), and the widest stable b/b_hat interval of the nominal loop spans a "
                     f"factor {span:.4g}" if span else "the nominal loop is stable for no b/b_hat")
        lines.append("relax: narrow design.check_region, or widen the stable interval with a faster sample time "
                     "(smaller design.sample_time) or a slower reference model")
    elif not any(c.bound > 1 for c in candidates):
        b_hat = plant.design.tdc.b_hat
        lines[0] += (f"with the held b_hat = {b_hat:g}, b(x)/b_hat ranges over [{b_range[0] / b_hat:.4g}, "
                     f"{b_range[1] / b_hat:.4g}] in the check region, which no stable interval of the nominal "
                     f"loop holds (the widest spans a factor {span:.4g}, enough for b's {factor:.4g})")
        lines.append("relax: search b_hat (--free tdc.b_hat)")
    elif not simulated:
        reasons = [t.rejected for t in checked if t.rejected]
        lines[0] += (f"{sum(c.bound > 1 for c in candidates)} have a stable nominal loop over the b range, "
                     f"{len(checked)} were checked in full, none is kept")
        if reasons:
            lines.append(f"the best of them: {reasons[0]}")
        if any("noise budget" in reason for reason in reasons):
            lines.append("relax: less measurement noise or quantization, a slower reference model (slower "
                         "observers qualify), or wider design.input_limits")
        else:
            lines.append("relax: a slower reference model, a faster sample time (smaller design.sample_time), or a "
                         "narrower design.check_region")
        if widest is not None and widest.bound < options.min_margin:
            lines.append(f"the largest margin of the nominal loop is {widest.bound:.4g}, below {options.min_margin:g}")
    else:
        lines[0] += (f"the {len(simulated)} designs simulated diverged or did not settle on the simulated plant "
                     f"(best margin {simulated[0].margin:.4g})")
        lines.append("relax: a slower reference model, a narrower design.check_region, or wider design.input_limits")
    if read.fixed:
        held = ", ".join(_held_path(key, plant) for key in SEARCHABLE if key in read.fixed)
        lines.append(f"held as the file gives them: {held} (--free KEY searches one)")
    return "\n  ".join(lines)


# ---------------------------------------------------------------- the comparison PID

@dataclass(frozen=True)
class PidOptions:
    """The PID grid (None: the default factors around kp0, see tune_pid) and the parameter sets."""
    kp: tuple[float, ...] | None = None
    ki: tuple[float, ...] | None = None
    kd: tuple[float, ...] | None = None
    parameter_sets: tuple[Mapping[str, float], ...] = ({},)


@dataclass(frozen=True, eq=False)
class PidTrial:
    pid: PidSpec
    plant: PlantSpec                   # with this design.pid
    itae: float                        # the largest over the parameter sets; inf when a run diverged
    runs: tuple[SimulationResult, ...]

    @property
    def tracking_rms(self) -> float:
        return max(math.inf if run.diverged else run.tracking_rms for run in self.runs)

    @property
    def settled(self) -> bool:
        return all(run.settled for run in self.runs)

    def to_json(self) -> dict:
        return {"pid": _pid_block(self.pid), "itae": self.itae, "tracking_rms": self.tracking_rms,
                "settled": self.settled, "diverged": any(run.diverged for run in self.runs)}


@dataclass(frozen=True, eq=False)
class PidTuning:
    """The PID trials, best (smallest ITAE) first; trials[0] is chosen."""
    source: TuneSource
    trials: tuple[PidTrial, ...]
    fixed: tuple[str, ...]
    searched: tuple[str, ...]
    why: str

    def __len__(self) -> int:
        return len(self.trials)

    def __getitem__(self, index: int) -> PidTrial:
        return self.trials[index]

    def __iter__(self) -> Iterator[PidTrial]:
        return iter(self.trials)

    @property
    def plant(self) -> PlantSpec:
        return self.trials[0].plant

    def to_json(self) -> dict:
        return {"controller": "pid", "designs": [t.to_json() for t in self.trials], "chosen": 0,
                "fixed": list(self.fixed), "searched": list(self.searched), "why": self.why}


def tune_pid(source: str | Path | Mapping | PlantSpec | TuneSource, free: Iterable[str] = (), options: PidOptions = PidOptions(),
             analysis: Analysis | None = None, limits: Limits = Limits(),
             analysis_limits: AnalysisLimits = AnalysisLimits(),
             progress: Callable[[float], None] | None = None) -> PidTuning:
    """The comparison PID u = kp e + ki int e + kd de/dt (e = r - y; the derivative filtered at
    design.pid.cutoff, by default design.numdiff.cutoff) with the smallest ITAE, the integral of
    t |r - y| dt of the simulated step (the largest over the parameter sets).

    The default grid scales with the plant: the bandwidth wc is the reference model's slowest pole, kp0
    = 1 / |G(e^(i wc Ts))| of the sampled linearization at the first point the design checks use (the
    chain b(x0) / s^r where there is none), with the sign of b(x0); kp = kp0 x PID_KP_FACTORS, ki = kp0 wc
    x PID_KI_FACTORS, kd = kp0 / wc x PID_KD_FACTORS (30 runs). Keys the file gives are held.
    """
    report = progress or (lambda fraction: None)
    read = source if isinstance(source, TuneSource) else read_source(source, free, limits)
    plant = read.plant
    if plant.simulation is None:
        raise plant.error("simulation", "tuning the PID simulates the step: the file needs a simulation block")
    analysis = analysis if analysis is not None else analyze(plant, analysis_limits)
    if analysis.relative_degree is None:
        raise plant.error("h", "the input never reaches the output (no relative degree): no controller can be tuned")
    r = analysis.relative_degree
    classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
    base_plant = _plant_with(plant, _block(plant, read.fixed, r, 1, 1, -1.0, 1.0, plant.design.tdc.b_hat))
    design = make_design(base_plant, r, analysis.b_function(), classification, force=True)
    grid = _pid_grid(plant, read.fixed, design, analysis, options)
    trials = []
    for i, pid in enumerate(grid):
        block = {**design_block(base_plant.design), "pid": _pid_block(pid)}
        with_pid = _plant_with(base_plant, block)
        runs = tuple(simulate(with_pid, design, "pid", parameter_overrides=values or None)
                     for values in options.parameter_sets)
        value = max(math.inf if run.diverged else itae(run.t, run.r - run.y, design.sample_time) for run in runs)
        trials.append(PidTrial(pid, with_pid, value, runs))
        report((i + 1) / len(grid))
    trials.sort(key=lambda trial: trial.itae)
    if not math.isfinite(trials[0].itae):
        raise plant.error("design.pid", f"every one of the {len(trials)} PIDs tried diverged on the simulated plant; "
                                        f"give design.pid.kp (and ki, kd) near a working PID to start from")
    searched = tuple(key for key in PID_KEYS if key not in read.fixed)       # pid.cutoff: the numdiff filter
    fixed = tuple(f"design.{key}" for key in PID_KEYS if key in read.fixed)
    why = (f"the smallest ITAE ({trials[0].itae:.4g}) of the {len(trials)} PIDs simulated"
           + (f"; the next is {trials[1].itae:.4g}" if len(trials) > 1 else ""))
    return PidTuning(read, tuple(trials), fixed, tuple(f"design.{key}" for key in searched), why)


def _pid_grid(plant: PlantSpec, fixed: frozenset[str], design: Design, analysis: Analysis,
              options: PidOptions) -> list[PidSpec]:
    given = plant.design.pid
    model = design.reference_coefficients
    bandwidth = float(np.min(np.abs(np.roots([1.0, *(-a for a in reversed(model))]))))
    b0 = float(analysis.b_function()(np.array([plant.x0], dtype=float))[0])
    sign = 1.0 if b0 >= 0 else -1.0
    linearization = plant_linearization(plant, design)
    if linearization.points:
        sampled = linearization.points[0].sampled
        z = np.exp(1j * bandwidth * design.sample_time)
        gain = abs(complex(sampled.c @ np.linalg.solve(z * np.eye(len(sampled.ad)) - sampled.ad, sampled.bd)))
    else:
        gain = abs(b0) / bandwidth ** design.relative_degree
    kp0 = 1.0 / gain if gain > 0 and math.isfinite(gain) else 1.0

    def axis(key: str, chosen: tuple[float, ...] | None, scale: float, factors: tuple[float, ...]) -> tuple[float, ...]:
        if key in fixed:
            return (getattr(given, key.split(".")[1]),)
        if chosen is not None:
            return tuple(chosen)
        return tuple(sign * _digits(scale * f) if f else 0.0 for f in factors)

    cutoff = given.cutoff if "pid.cutoff" in fixed else plant.design.numdiff_cutoff
    return [PidSpec(kp=kp, ki=ki, kd=kd, cutoff=cutoff)
            for kp, ki, kd in itertools.product(axis("pid.kp", options.kp, kp0, PID_KP_FACTORS),
                                                axis("pid.ki", options.ki, kp0 * bandwidth, PID_KI_FACTORS),
                                                axis("pid.kd", options.kd, kp0 / bandwidth, PID_KD_FACTORS))]


def _pid_block(pid: PidSpec) -> dict:
    return {"kp": pid.kp, "ki": pid.ki, "kd": pid.kd, "cutoff": pid.cutoff}


# ---------------------------------------------------------------- reports

def tuning_text(tuning: Tuning | PidTuning) -> str:
    """The table of the best designs and why the first won."""
    if isinstance(tuning, PidTuning):
        return _pid_text(tuning)
    plant = tuning.source.plant
    low, high = tuning.b_range
    lines = [f"tune {plant.name} ({plant.file}): TDC + TDO",
             f"  searched: {', '.join(tuning.searched) or 'nothing'}",
             f"  held: design.sample_time, design.reference_model{''.join(', ' + key for key in tuning.fixed)}",
             f"  b(x) over the check region: [{low:.4g}, {high:.4g}] (a factor {high / low:.4g})",
             f"  {tuning.grid} grid points, {tuning.nominal} with a stable nominal loop over that range, "
             f"{len(tuning.checked)} checked in full, {tuning.simulated} simulated",
             "",
             "   # |    b_hat |  d | ds | observer poles | alpha | stable b/b_hat    | margin | noise->u | std u    "
             "| rms y-y_m",
             "  ---+----------+----+----+----------------+-------+-------------------+--------+----------+----------"
             "+----------"]
    for rank, tuned in enumerate(tuning.designs[:SHOWN], 1):
        c, design = tuned.candidate, tuned.design
        poles = f"{c.observer_pole:g} x{design.relative_degree}" if c.observer_pole is not None else "the file's"
        interval = f"({c.stable_interval[0]:.4g}, {c.stable_interval[1]:.4g})"
        rms = f"{tuned.tracking_rms:.4g}" if tuned.runs else "-"
        std = f"{tuned.input_noise_std:>8.3g}" if math.isfinite(tuned.input_noise_std) else f"{'-':>8}"
        row = (f"  {rank:>2} | {design.b_hat:>8.4g} | {design.tdc_delay_samples:>2} | {design.tdo_delay_samples:>2} | "
               f"{poles:>14} | {design.alpha:>5g} | {interval:<17} | {tuned.margin:>6.3g} | "
               f"{tuned.noise_to_input:>8.3g} | {std} | {rms}")
        lines.append(row + (f"  ({tuned.rejected})" if tuned.rejected else ""))
    lines += ["", f"chosen: #1, {tuning.why}"]
    lines += [f"note: {note}" for note in tuning.notes]
    return "\n".join(lines) + "\n"


def _pid_text(tuning: PidTuning) -> str:
    plant = tuning.source.plant
    lines = [f"tune {plant.name} ({plant.file}): PID, by the ITAE of the simulated step",
             f"  searched: {', '.join(tuning.searched) or 'nothing'}; held: {', '.join(tuning.fixed) or 'nothing'}",
             "", "   # |         kp |         ki |         kd | cutoff |       ITAE | rms y-y_m | settled",
             "  ---+------------+------------+------------+--------+------------+-----------+--------"]
    for rank, trial in enumerate(tuning.trials[:SHOWN], 1):
        pid = trial.pid
        lines.append(f"  {rank:>2} | {pid.kp:>10.4g} | {pid.ki:>10.4g} | {pid.kd:>10.4g} | {pid.cutoff:>6g} | "
                     f"{trial.itae:>10.4g} | {trial.tracking_rms:>9.4g} | {'yes' if trial.settled else 'no'}")
    lines += ["", f"chosen: #1, {tuning.why}"]
    return "\n".join(lines) + "\n"


def _listed(pair: tuple[float, float] | None) -> list[float] | None:
    return None if pair is None else [float(pair[0]), float(pair[1])]


# ---------------------------------------------------------------- the plant file, rewritten

def changed_values(tuning: Tuning | PidTuning) -> dict[tuple[str, ...], Any]:
    """design key path -> the chosen value, for every key tune searched."""
    return _searched_values(design_block(tuning.plant.design), tuning.searched)


def _searched_values(design: Mapping, searched: Sequence[str]) -> dict[tuple[str, ...], Any]:
    changes = {}
    for key in searched:
        block, leaf = key.split(".")[1:]
        if leaf == "poles":
            changes[(block, leaf)] = [_plain_number(p) for p in design[block][leaf]]
        else:
            changes[(block, leaf)] = _plain_number(design[block][leaf])
    return changes


def _plain_number(value: float) -> int | float:
    """A whole number as an int (81500, not 81500.0), other values as they are."""
    return int(value) if isinstance(value, float) and value.is_integer() and abs(value) < 1e15 else value


def tuned_text(text: str, changes: Mapping[tuple[str, ...], Any], name: str | None = None) -> str:
    """The plant file's text with the design keys of `changes` set (and its name, when given).

    Read and written by ruamel.yaml's round trip, so comments in and around the design block stay;
    every top-level key but design (and name) is copied from `text` byte for byte. The indentation of
    the design block is that of the file (the first of a few common settings that writes the file's
    own design block back unchanged). The rewritten lines end as the file's lines there do (CRLF stays
    CRLF), and a `key: *alias` keeps its own comment."""
    plain = LINE_END.sub("\n", text)           # ruamel.yaml writes \n, and keeps a CRLF's \r in each comment
    yaml = _round_trip(plain)
    document = yaml.load(plain)
    _set_design(document, changes)
    if name is not None:
        document["name"] = name
    out = io.StringIO()
    yaml.dump(document, out)
    changed = {"design"} | ({"name"} if name is not None else set())
    old, new = _top_level_chunks(text), _top_level_chunks(out.getvalue())
    return "".join(new[key].replace("\n", _line_end(old[key])) if key in changed else old[key] for key in old)


def _line_end(chunk: str) -> str:
    """The line end of the first line of `chunk` (\n when it has none)."""
    found = LINE_END.search(chunk)
    return found.group() if found else "\n"


def _round_trip(text: str) -> YAML:
    """A round-trip YAML whose indentation writes the file's own design block back as it is."""
    chunks = _top_level_chunks(text)
    fallback = None
    for mapping in (2, 4):
        for sequence in (mapping, mapping + 2):
            for offset in sorted({0, sequence - 2}):
                yaml = YAML(typ="rt")
                yaml.preserve_quotes = True
                yaml.width = 4096                      # no line of the file is folded
                yaml.indent(mapping=mapping, sequence=sequence, offset=offset)
                fallback = fallback or yaml
                out = io.StringIO()
                yaml.dump(yaml.load(text), out)
                if _top_level_chunks(out.getvalue()).get("design") == chunks.get("design"):
                    return yaml
    return fallback


def _top_level_chunks(text: str) -> dict[str, str]:
    """Top-level key -> its lines (from its key to the next key, comments and blank lines between
    included); "" -> the lines before the first key. In the file's order."""
    document = YAML(typ="rt").load(text)
    lines = text.splitlines(keepends=True)
    starts = [(document.lc.key(key)[0], key) for key in document]
    chunks = {"": "".join(lines[:starts[0][0]])}
    for (start, key), (end, _) in zip(starts, [*starts[1:], (len(lines), None)]):
        chunks[key] = "".join(lines[start:end])
    return chunks


def _set_design(document: CommentedMap, changes: Mapping[tuple[str, ...], Any]) -> None:
    """Set design[block][key] = value in place; a missing block is added after the one before it in the
    plant-file order; poles replace gains where the observer was given by its gains; a value that was
    an alias keeps the comment of its own line."""
    design = document["design"]
    order = ("sample_time", "reference_model", "tdc", "tdo", "input_limits", "precision", "check_region",
             "numdiff", "pid")
    for (block, key), value in changes.items():
        if not isinstance(design.get(block), dict):
            design.pop(block, None)
            before = [i for i, existing in enumerate(design) if existing in order[:order.index(block)]]
            design.insert(before[-1] + 1 if before else len(design), block, CommentedMap())
        node = design[block]
        item = _yaml_value(value)
        replaced = "gains" if key == "poles" and "gains" in node else key
        if _is_alias(node, replaced):
            _own_comment(document, node, replaced)
        if replaced == "gains":
            position = list(node).index("gains")
            node.insert(position, "poles", item)
            if "gains" in node.ca.items:
                node.ca.items["poles"] = node.ca.items.pop("gains")
            del node["gains"]
        else:
            node[key] = item


def _is_alias(mapping: CommentedMap, key: str) -> bool:
    """`key: *alias` in the file: the value's position (the anchor's) comes before its key (a mapping
    tune added has no positions)."""
    where = (mapping.lc.data or {}).get(key)
    return where is not None and (where[2], where[3]) < (where[0], where[1])


def _own_comment(document: CommentedMap, mapping: CommentedMap, key: str) -> None:
    """Give `key: *alias` the end-of-line comment of its own line back. ruamel.yaml gives such an entry
    the comment of the anchor's line, and puts the alias line's own comment in front of whatever comes
    next (in a flow mapping the line's comment is the mapping's)."""
    line = mapping.lc.key(key)[0]
    lists = [found for container in _containers(document) for found in _comment_lists(container)]
    own = None if mapping.fa.flow_style() else _take_comment(lists, line)
    mapping.ca.items.setdefault(key, [None, None, None, None])[2] = own


def _containers(node: Any) -> Iterator[CommentedMap | CommentedSeq]:
    """Every mapping and sequence in `node`, itself included."""
    if isinstance(node, (CommentedMap, CommentedSeq)):
        yield node
        for child in (node.values() if isinstance(node, CommentedMap) else node):
            yield from _containers(child)


def _comment_lists(node: CommentedMap | CommentedSeq) -> Iterator[list]:
    """The lists of whole-line comments ruamel.yaml keeps in `node` (before an entry, at its end)."""
    for slots in node.ca.items.values():
        yield from (slot for slot in slots if isinstance(slot, list))
    if node.ca.comment is not None:
        yield from (slot for slot in node.ca.comment if isinstance(slot, list))
    yield node.ca.end


def _take_comment(lists: Sequence[list], line: int) -> Any:
    """Remove from `lists` the comment that stands on `line` (0-based) and return it; None if there is none."""
    for comments in lists:
        for index, token in enumerate(comments):
            if token is not None and token.start_mark.line == line:
                return comments.pop(index)
    return None


def _yaml_value(value: Any) -> Any:
    if isinstance(value, list):
        seq = CommentedSeq(value)
        seq.fa.set_flow_style()
        return seq
    return value


def write_tuned(tuning: Tuning | PidTuning, target: str | Path, name: str | None = None) -> str:
    """Write the plant file with the chosen design to `target` (atomically) and return its text.
    The text is read back and must give the chosen design (else a RuntimeError: a bug)."""
    text = tuning.source.text
    if text is None:
        raise PlantError("--write needs the plant file's text: tune a file, not a mapping or a PlantSpec",
                         tuning.source.plant.file, "--write")
    changes = changed_values(tuning)
    written = tuned_text(text, changes, name)
    reread = _searched_values(design_block(read_text(written, str(target)).plant.design), tuning.searched)
    if reread != changes:
        raise RuntimeError(f"the written design keys read back as {reread}, not {changes}")
    write_file(written, target)
    return written
