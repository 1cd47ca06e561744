"""The Python API: what the `iol-gen` commands do, as functions on plant values.

The command line is a thin layer over these functions; each result's `to_json()` is what the
command prints with `--json`.

    >>> import toolchain
    >>> plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    >>> toolchain.analyze(plant).relative_degree
    2
    >>> toolchain.generate(plant).checks.passed
    True
    >>> toolchain.simulate(plant, duration=0.5).diverged
    False

Design and simulation values are changed by keyword: the key's path in the plant file below
`design:` or `simulation:`, dots written as underscores. `tdc_b_hat=8` sets `design.tdc.b_hat`,
`tdo_alpha=0.9` sets `design.tdo.alpha`, `noise_amplitude=0.01` sets `simulation.noise.amplitude`,
`duration=2` sets `simulation.duration` (the names are in `KEYWORDS`). A value is checked as the
plant file's would be; None removes the key; giving poles where the file gives gains (or
coefficients) replaces them. `with_values` returns the changed plant; `generate`, `simulate` and
`verify` take the same keywords. An unknown keyword is a TypeError that lists the known ones.
Where a MIMO plant gives one block per output (a list under `reference_model`, `tdo` or `pid`), the
value is a list with one entry per output: `tdo_alpha=[0.5, 0.6]`.

Every function works in any thread. The analysis's time limit (`limits.max_seconds`) is checked
at the analysis's own steps in every thread; in the main thread SIGALRM also stops a long single
SymPy call between two of those checks, which elsewhere can run past the limit until it returns.
"""
from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from .analysis import Analysis, AnalysisLimits
from .analysis import analyze as _analyze
from .controllers import generated_controller
from .design import Design
from .design_report import Report, SweepRequest, make_report
from .expr import Limits
from .keywords import KEYWORDS
from .keywords import with_values as _with_values
from .mimo.analysis import MimoAnalysis
from .mimo.design import MimoDesign
from .mimo.simulation import MimoSimulationResult, mimo_result_json
from .mimo.verification import MimoVerification
from .pipeline import Generation, design_for
from .pipeline import generate as _generate
from .plant_model import parameter_values
from .simulation import CONTROLLERS, MAX_STEPS, SimulationResult, result_json, sample_count
from .simulation import simulate as _simulate
from .spec import PlantSpec
from .spec import load_plant as _load_plant
from .spec import plant_from_dict as _plant_from_dict
from .sweeps import MAX_SWEEP_STEPS, ParameterRange, SweepResult, run_sweep, sweep_job
from .tuning import PidOptions, PidTuning, TuneOptions, Tuning, read_source
from .tuning import tune as _tune
from .tuning import tune_pid as _tune_pid
from .verification import Verification
from .verification import verify as _verify

IMPLEMENTATIONS = ("reference", "c", "python")

# A mass on a spring, m p'' = -k p + u, with a design whose checks pass; for examples and first tries.
EXAMPLE_PLANT = {
    "name": "spring_mass",
    "states": ["p", "v"],
    "inputs": ["u"],
    "outputs": ["y"],
    "parameters": {"m": 2.0, "k": 1.0},
    "f": ["v", "-k/m*p"],
    "g": [0, "1/m"],
    "h": ["p"],
    "design": {"sample_time": 0.001,
               "reference_model": {"poles": [-4, -5]},
               "tdc": {"b_hat": 1.25, "delay": 0.01},
               "tdo": {"poles": [-100, -120], "alpha": 0.8, "delay": 0.001}},
    "simulation": {"duration": 2.0, "reference": {"kind": "step", "value": 1.0}},
}


# ---------------------------------------------------------------- plants

def load_plant(path: str | Path, limits: Limits = Limits()) -> PlantSpec:
    """Read and validate a plant file (YAML). Errors are PlantError with `.file`, `.key`, `.line`.

    `limits` bounds the expressions (characters, syntax nodes, exponents).
    """
    return _load_plant(path, limits)


def plant_from_dict(data: Mapping[str, Any], file: str = "<plant>", limits: Limits = Limits()) -> PlantSpec:
    """Validate a plant given as a mapping with the keys of a plant file.

    The checks and messages are those of a file; errors name the key, with no line.

    >>> plant = plant_from_dict(EXAMPLE_PLANT)
    >>> plant.name, [str(x) for x in plant.states]
    ('spring_mass', ['p', 'v'])
    >>> plant_from_dict({**EXAMPLE_PLANT, "f": ["v"]})
    Traceback (most recent call last):
    toolchain.errors.PlantError: <plant>: f: must have 2 entries (one per state), got 1
    """
    return _plant_from_dict(data, file, limits)


def with_values(plant: PlantSpec, **values: Any) -> PlantSpec:
    """`plant` with design and simulation values changed by keyword (see the module's help).

    >>> plant = plant_from_dict(EXAMPLE_PLANT)
    >>> changed = with_values(plant, tdc_b_hat=1.0, tdo_alpha=0.9, duration=1)
    >>> changed.design.tdc.b_hat, changed.design.tdo.alpha, changed.simulation.duration
    (1.0, 0.9, 1.0)
    >>> with_values(plant, tdo_alpha="high")
    Traceback (most recent call last):
    toolchain.errors.PlantError: <plant>: design.tdo.alpha: must be a number, got 'high'...
    """
    return _with_values(plant, **values)


# ---------------------------------------------------------------- the stages

def analyze(plant: PlantSpec, limits: AnalysisLimits = AnalysisLimits()) -> Analysis | MimoAnalysis:
    """Relative degree, normal form and zero dynamics (what `iol-gen analyze` prints); a MIMO plant's is a
    MimoAnalysis (vector relative degree, decoupling matrix b).

    >>> analysis = analyze(plant_from_dict(EXAMPLE_PLANT))
    >>> analysis.relative_degree, analysis.well_defined, analysis.zero_dynamics.classification
    (2, True, 'none')
    >>> analysis.to_json()["b"]
    '1/m'
    """
    return _analyze(plant, limits)


def generate(plant: PlantSpec, *, force: bool = False, templates: str | Path | None = None,
             analysis: Analysis | None = None, limits: AnalysisLimits = AnalysisLimits(),
             **values: Any) -> Generation:
    """Analysis, design, its checks and the generated code; nothing is written until `.write(dir)`.

    A design whose checks fail raises PlantError unless `force` (then `.checks.failures` lists them).
    `templates` is a folder of templates replacing built-in ones of the same name; `analysis`, when
    given, is reused (it must be of the same plant); keywords change design values.

    >>> generation = generate(plant_from_dict(EXAMPLE_PLANT), tdc_b_hat=1.0)
    >>> generation.checks.passed, sorted(generation.files)
    (True, ['spring_mass.c', 'spring_mass.h', 'spring_mass.py', 'summary.json'])
    >>> generation.to_json()["relative_degree"]
    2
    """
    plant = with_values(plant, **values)
    analysis = _analysis_for(plant, analysis, limits)
    return _generate(plant, analysis, None if templates is None else Path(templates), force)


@dataclass(frozen=True, eq=False)
class Simulation(SimulationResult):
    """One closed-loop run (the trajectories and numbers of SimulationResult) and what it ran with."""
    plant: PlantSpec                         # with the keyword changes applied
    design: Design                           # the controller's design; its checks may have failed
    implementation: str | None               # for tdo: reference, c or python; None for the others
    plant_parameters: Mapping[str, float]    # changes of the simulated plant only

    def to_json(self) -> dict:
        """What `iol-gen simulate --json` prints: the contract's keys, then how the run was made."""
        return {**result_json(self), **_run_json(self)}


@dataclass(frozen=True, eq=False)
class MimoSimulation(MimoSimulationResult):
    """A MIMO plant's closed-loop run (MimoSimulationResult: a column per output and input) and what it ran with
    (the fields of Simulation)."""
    plant: PlantSpec
    design: MimoDesign
    implementation: str | None
    plant_parameters: Mapping[str, float]

    def to_json(self) -> dict:
        """The contract's keys (tracking_rms the largest over the outputs), tracking_rms_per_output, then how the
        run was made."""
        return {**mimo_result_json(self), **_run_json(self)}


def _run_json(run: Simulation | MimoSimulation) -> dict:
    return {"implementation": run.implementation, "noise_amplitude": run.plant.simulation.noise_amplitude,
            "plant_parameters": dict(run.plant_parameters), "checks_passed": run.design.checks.passed}


def simulate(plant: PlantSpec, *, controller: str = "tdo", implementation: str = "reference",
             plant_parameters: Mapping[str, float] | None = None, analysis: Analysis | None = None,
             limits: AnalysisLimits = AnalysisLimits(), progress: Callable[[float], None] | None = None,
             max_steps: int = MAX_STEPS, **values: Any) -> Simulation:
    """The closed loop over simulation.duration (what `iol-gen simulate` runs).

    `controller`: tdo (TDC + TDO), numdiff or pid. `implementation` (tdo only): the CasADi
    reference law, or the generated `c` or `python` in the loop. `plant_parameters` (name ->
    value) change the simulated plant only, not the design (model mismatch). A design whose
    checks fail is simulated anyway; a loop that blows up has `.diverged` set (no exception).
    `progress(fraction)` is called now and then; `max_steps` bounds the integration steps (and the
    memory of the trajectory). Keywords change design and simulation values. A MIMO plant's run is a
    MimoSimulation: a column per output and input, `tracking_rms` the largest of `tracking_rms_per_output`.

    >>> result = simulate(plant_from_dict(EXAMPLE_PLANT), duration=1.0, plant_parameters={"m": 2.4})
    >>> result.diverged, result.samples, result.tracking_rms < 0.01
    (False, 1000, True)
    >>> sorted(result.to_json())[:4]
    ['checks_passed', 'controller', 'diverged', 'final_output']
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"implementation must be one of {', '.join(IMPLEMENTATIONS)}, got {implementation!r}")
    if implementation != "reference" and controller != "tdo":
        raise ValueError(f"implementation {implementation!r} is a tdo controller; {controller} has only its own")
    plant = with_values(plant, **values)
    overrides = dict(plant_parameters or {})
    parameter_values(plant, overrides, simulated=True)            # an unknown name fails here, located
    analysis = _analysis_for(plant, analysis, limits)
    design = design_for(plant, analysis, force=True)
    sample_count(plant, design.sample_time, max_steps)      # too long a run fails before code is built
    with tempfile.TemporaryDirectory(prefix="iol-gen-simulate-") as scratch:
        code = None if implementation == "reference" else \
            generated_controller(plant, analysis, implementation, Path(scratch))
        result = _simulate(plant, design, controller, None, overrides, step=None if code is None else code.step,
                           start=None if code is None else code.reset, progress=progress, max_steps=max_steps)
    run = {field.name: getattr(result, field.name) for field in fields(result)}
    return (MimoSimulation if plant.is_mimo else Simulation)(
        **run, plant=plant, design=design, plant_parameters=overrides,
        implementation=implementation if controller == "tdo" else None)


def sweep(plant: PlantSpec, *, runs: int, parameters: Mapping[str, tuple[float, float]] | Sequence[ParameterRange] = (),
          seed: int = 0, noise: float | None = None, workers: int | None = None, scheduler: str | None = None,
          analysis: Analysis | None = None, limits: AnalysisLimits = AnalysisLimits(),
          progress: Callable[[int, int], None] | None = None, max_steps: int = MAX_STEPS,
          max_sweep_steps: int = MAX_SWEEP_STEPS, **values: Any) -> SweepResult:
    """Monte Carlo over the simulated plant's parameters, the design fixed (what `iol-gen sweep` runs).

    `parameters`: name -> (low, high), each drawn uniformly; `noise` overrides simulation.noise.amplitude
    (every run has its own noise seed). Run i's draws depend on (seed, i) only, so the result is the same
    on `workers` local processes (default: every core) or on the Dask cluster at `scheduler`.
    `progress(done, runs)` after each chunk of runs. `max_steps` bounds one run's integration steps (as
    simulate's), `max_sweep_steps` all runs' together. Keywords change design and simulation values.

    >>> result = sweep(plant_from_dict(EXAMPLE_PLANT), runs=16, parameters={"m": (1.5, 2.5)}, workers=1)
    >>> result.runs, int(result.diverged.sum()), sorted(result.to_json()["worst"]["parameters"])
    (16, 0, ['m'])
    """
    plant = with_values(plant, **values)
    design = design_for(plant, _analysis_for(plant, analysis, limits), force=True)
    job = sweep_job(plant, design, runs, _ranges(parameters), seed, noise, max_steps, max_sweep_steps)
    return run_sweep(job, workers, scheduler, progress)


def simulate_worst(result: SweepResult, analysis: Analysis | None = None) -> Simulation:
    """The worst run of a sweep, run again by `simulate` (its parameters, noise amplitude and seed)."""
    worst = result.worst
    noise = {"noise_amplitude": result.noise_amplitude, "noise_seed": int(result.noise_seeds[worst])}
    return simulate(result.plant, plant_parameters=result.worst_parameters(), analysis=analysis, **noise)


def report(plant: PlantSpec, path: str | Path | None = None, *, sweep_runs: int = 0,
           sweep_parameters: Mapping[str, tuple[float, float]] | Sequence[ParameterRange] = (), sweep_seed: int = 0,
           sweep_noise: float | None = None, workers: int | None = None, scheduler: str | None = None,
           analysis: Analysis | None = None, limits: AnalysisLimits = AnalysisLimits(), max_steps: int = MAX_STEPS,
           max_sweep_steps: int = MAX_SWEEP_STEPS, **values: Any) -> Report:
    """The design report (what `iol-gen report` writes): one self-contained HTML page, written atomically to
    `path` when given; returns the Report (`.html`, `.sections`, `.missing`, `.failures`).

    The analysis, the design and its checks (a design that fails them is reported, its failures first), one
    closed-loop run per controller the plant file defines, the generated code and the provenance; with
    `sweep_runs` > 0 also the envelope of a sweep over `sweep_parameters` (as `sweep`: `max_steps` bounds each run,
    `max_sweep_steps` the whole sweep). A plant without a design block gets the analysis and says what is missing.
    Keywords change design and simulation values.

    >>> page = report(plant_from_dict(EXAMPLE_PLANT), duration=0.5)
    >>> page.sections
    ('plant', 'analysis', 'design', 'checks', 'simulation', 'code', 'provenance')
    >>> page.failures, page.html.startswith("<!DOCTYPE html>")
    ((), True)
    """
    plant = with_values(plant, **values)
    analysis = _analysis_for(plant, analysis, limits)
    sweep = SweepRequest(sweep_runs, tuple(_ranges(sweep_parameters)), sweep_seed, sweep_noise, workers,
                         scheduler, max_sweep_steps) if sweep_runs else None
    page = make_report(plant, analysis, sweep, max_steps, path)
    if path is not None:
        page.write(path)
    return page


def verify(plant: PlantSpec, *, generated: str | Path | None = None, compiler: str | None = None,
           analysis: Analysis | None = None, limits: AnalysisLimits = AnalysisLimits(), max_steps: int = MAX_STEPS,
           **values: Any) -> Verification | MimoVerification:
    """The generated C and Python against the CasADi reference law, sample by sample (`iol-gen verify`).

    `generated`: a folder holding NAME.h, NAME.c, NAME.py to verify instead of fresh code;
    `compiler`: the C compiler (default $CC, else gcc). Code that does not compile or run is a
    failed verification (`.passed` false, `.errors` says why), not an exception. `max_steps`: as
    for `simulate`. A MIMO plant's is a MimoVerification: every input compared, one entry each in `.channels`.

    >>> verification = verify(plant_from_dict(EXAMPLE_PLANT), duration=0.2)
    >>> verification.passed, verification.samples
    (True, 200)
    """
    plant = with_values(plant, **values)
    analysis = _analysis_for(plant, analysis, limits)
    return _verify(plant, analysis, None if generated is None else Path(generated), compiler, max_steps=max_steps)


def tune(source: PlantSpec | str | Path | Mapping[str, Any], *, controller: str = "tdo", free: Sequence[str] = (),
         options: TuneOptions | PidOptions | None = None, analysis: Analysis | None = None,
         limits: AnalysisLimits = AnalysisLimits(), progress: Callable[[float], None] | None = None,
         **values: Any) -> Tuning | PidTuning:
    """The designs `iol-gen tune` finds, best first (`tuning[0]` is chosen; `.to_json()` is what
    `iol-gen tune --json` prints). PlantError when none passes, saying what to relax.

    `source`: a plant file's path or a mapping may leave out design.tdc and design.tdo (they are
    searched); a PlantSpec always has them, so name what to search in `free` (tdc, tdo, pid, or one
    key such as tdo.alpha). Every other design key is held, and so is a key set by keyword.
    `controller`: tdo (the TDC + TDO design) or pid (the comparison PID, by ITAE). `options`: the grid
    and criteria (TuneOptions, PidOptions). `progress(fraction)` is called now and then.

    >>> small = TuneOptions(tdc_delays=(1, 2), tdo_delays=(1,), alphas=(0.8,))
    >>> tuning = tune(plant_from_dict(EXAMPLE_PLANT), free=["tdc", "tdo"], options=small)
    >>> tuning[0].checks[0].passed, tuning[0].settled
    (True, True)
    >>> sorted(tuning.to_json())[:3]
    ['b_range', 'checked', 'chosen']
    """
    if controller not in ("tdo", "pid"):
        raise ValueError(f"controller must be tdo or pid, got {controller!r}")
    read = read_source(source, free)
    if values:
        held = {"tdo.observer" if path in ("tdo.gains", "tdo.poles") else path
                for block, path in (KEYWORDS[k] for k in values if k in KEYWORDS) if block == "design"}
        read = dataclasses.replace(read, plant=with_values(read.plant, **values), fixed=read.fixed | held, text=None)
    search = _tune_pid if controller == "pid" else _tune
    return search(read, options=options or (PidOptions() if controller == "pid" else TuneOptions()),
                  analysis=None if analysis is None else _analysis_for(read.plant, analysis, limits),
                  analysis_limits=limits, progress=progress)


def _ranges(parameters: Mapping[str, tuple[float, float]] | Sequence[ParameterRange]) -> list[ParameterRange]:
    """The sweep's ranges, from name -> (low, high) or as given."""
    if isinstance(parameters, Mapping):
        return [ParameterRange(name, *map(float, span)) for name, span in parameters.items()]
    return list(parameters)


def _analysis_for(plant: PlantSpec, analysis: Analysis | None, limits: AnalysisLimits) -> Analysis:
    """The given analysis when it is of this plant's model, else a new one."""
    if analysis is None:
        return analyze(plant, limits)
    model = ("states", "inputs", "parameters", "f", "g", "h", "operating_point", "internal_coordinates")
    if any(getattr(analysis.plant, key) != getattr(plant, key) for key in model):
        raise ValueError(f"the analysis given is of another plant model ({analysis.plant.name}, "
                         f"{analysis.plant.file}) than {plant.name}")
    return analysis
