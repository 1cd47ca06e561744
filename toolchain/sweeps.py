"""Monte Carlo sweeps: the closed loop run over sampled plant parameters (and noise seeds), the design fixed.

Run i of a sweep with seed S draws its parameters and its noise seed from numpy's generator seeded
with (S, i) only: each parameter uniform in its range, in the order of the names, then the noise
seed. A run's numbers therefore do not depend on how the runs are split, on the number of workers,
or on whether local processes or a Dask cluster run them; `iol-gen simulate --plant-param NAME=VALUE
... --noise-seed SEED` runs any of them again (the worst case prints that command).

Runs go in chunks of CHUNK_RUNS through the compiled loop (toolchain.fastloop): LANES runs side by
side per call. Each chunk returns the runs' numbers and the envelope (min and max over the runs that
did not diverge, per sample) of y, y - y_m and u; the envelopes of chunks merge by min and max.

A MIMO plant (as many outputs as inputs) is swept as simulate_mimo runs it: every output its command, its
reference model and its noise (seeded with the run's noise seed + i); a run's tracking_rms and tracking_max
are the largest over the outputs, and the envelopes have one column per output (per input for u).
"""
from __future__ import annotations

import io
import math
import multiprocessing
import os
import re
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Callable, Iterator, Sequence

import numpy as np

from .design import Design, json_number
from .errors import PlantError
from .fastloop import LoopProgram, compile_loop, fits, loop_program, run_loops, start_state
from .mimo.simulation import input_limits_per_input, plottable, steady_inputs
from .output import write_file
from .reference import output_function, parameter_values
from .simulation import (DIVERGENCE_FACTOR, at_limit, command, initial_state, input_limits, measurement_noise,
                       sample_count, settle_tolerance, steady_input, tail_swing)
from .spec import PlantSpec, channel_simulation

CHUNK_RUNS = 64                          # runs per task (a multiple of fastloop.LANES)
MAX_RUNS = 10_000_000
RANGE = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([^:]+):(.+)\Z")


@dataclass(frozen=True)
class ParameterRange:
    name: str
    low: float
    high: float


def parse_range(text: str) -> ParameterRange:
    """NAME=LOW:HIGH (of --param); ValueError with what is wrong."""
    match = RANGE.match(text)
    if not match:
        raise ValueError(f"expected NAME=LOW:HIGH, got {text!r}")
    name, low, high = match.group(1), *(_finite(part, text) for part in match.group(2, 3))
    return ParameterRange(name, low, high)


def _finite(part: str, text: str) -> float:
    try:
        value = float(part)
    except ValueError:
        raise ValueError(f"{part.strip()!r} in {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{part.strip()!r} in {text!r} is not a finite number")
    return value


@dataclass(frozen=True, eq=False)
class SweepJob:
    """What every worker needs to run any chunk of the sweep (picklable: sent to processes and Dask)."""
    plant: PlantSpec
    design: Design
    program: LoopProgram
    ranges: tuple[ParameterRange, ...]   # sorted by name: the order of the draws
    seed: int
    runs: int
    samples: int
    noise_kind: str
    noise_amplitude: float


@dataclass(frozen=True, eq=False)
class Runs:
    """The numbers of some runs of a sweep, one entry per run in run order (simulate's, per run), and
    their envelope."""
    parameters: np.ndarray               # (runs, swept) in job.ranges order
    noise_seeds: np.ndarray
    tracking_rms: np.ndarray             # over the samples run (a diverged run's too); MIMO: the largest output's
    tracking_max: np.ndarray
    diverged: np.ndarray
    samples: np.ndarray
    settled: np.ndarray
    saturated_fraction: np.ndarray
    max_abs_input: np.ndarray            # MIMO: the largest over the inputs
    envelope: np.ndarray                 # (3, 2, N): y, y - y_m, u; min, max over the runs that did not
                                         # diverge (NaN where none counts); MIMO (3, 2, N, m)


PER_RUN = tuple(field.name for field in fields(Runs) if field.name != "envelope")


@dataclass(frozen=True, eq=False)
class Chunk(Runs):
    """The runs first .. first + len - 1 of a sweep."""
    first: int


def run_draws(job: SweepJob, index: int) -> tuple[dict[str, float], int]:
    """Run `index`'s parameters and noise seed: from (seed, index) only."""
    rng = np.random.default_rng([job.seed, index])
    values = {span.name: float(rng.uniform(span.low, span.high)) for span in job.ranges}
    return values, int(rng.integers(0, 2 ** 63 - 1))


@dataclass(frozen=True, eq=False)
class _Prepared:
    """What every chunk of a job shares, made once per job and process."""
    loop: object                         # fastloop.CompiledLoop
    names: tuple[str, ...]               # the parameters input's order
    nominal: dict[str, float]
    x0: np.ndarray
    u0: float | np.ndarray               # MIMO: a vector of m
    output: object                       # casadi Function y(x, p)


@lru_cache(maxsize=4)
def _prepared(job: SweepJob) -> _Prepared:
    base = parameter_values(job.plant, simulated=True)
    x0 = initial_state(job.plant)
    u0 = steady_inputs(job.plant, x0) if job.plant.is_mimo else steady_input(job.plant, x0)
    at_rest = np.zeros(len(job.plant.inputs)) if job.plant.is_mimo else 0.0     # where no constant input holds x0
    return _Prepared(loop=compile_loop(job.program), names=tuple(s.name for s in base),
                     nominal={s.name: float(v) for s, v in base.items()}, x0=x0, u0=at_rest if u0 is None else u0,
                     output=output_function(job.plant, simulated=True, parametric=True))


def run_chunk(job: SweepJob, first: int, last: int) -> Chunk:
    """Runs first .. last - 1 of the sweep, through the compiled loop (a MIMO plant's as simulate_mimo's: every
    output's tracking and settling, the largest output's tracking numbers, some input at a limit)."""
    plant, design, simulation = job.plant, job.design, job.plant.simulation
    shared = _prepared(job)
    names, x0 = list(shared.names), shared.x0
    draws = [run_draws(job, i) for i in range(first, last)]
    runs = len(draws)
    parameters = np.array([[values.get(name, shared.nominal[name]) for name in names]
                           for values, _ in draws]).reshape(runs, len(names))
    channels = [channel_simulation(simulation, i) for i in range(len(plant.outputs))] if plant.is_mimo else [simulation]
    y0 = np.array([shared.output(x0, p).full().ravel() for p in parameters])                  # (runs, m)
    law_states = np.array([start_state(plant, design, "tdo", y if plant.is_mimo else y[0], shared.u0) for y in y0])
    commands = np.array([[command(channel, design.sample_time, job.samples, y[i]) for i, channel in enumerate(channels)]
                         for y in y0]).transpose(0, 2, 1)                                     # (runs, N, m)
    noise = np.array([[measurement_noise(job.noise_kind, job.noise_amplitude, seed + i, job.samples)
                       for i in range(len(channels))] for _, seed in draws]).transpose(0, 2, 1)
    with np.errstate(over="ignore", invalid="ignore"):           # a command near the double range: bound inf
        bounds = DIVERGENCE_FACTOR * (1.0 + np.max(np.abs(commands), axis=(1, 2)))
    loops = run_loops(shared.loop, np.tile(x0, (runs, 1)), law_states, y0, parameters, commands, noise)
    samples, diverged = loops.divergence(bounds)
    kept = np.arange(job.samples)[None, :] < samples[:, None]
    y, y_m, u = (np.reshape(values, (runs, job.samples, -1)) for values in (loops.y, loops.y_m, loops.u))
    with np.errstate(over="ignore", invalid="ignore"):
        error = y - y_m                                                                       # (runs, N, m)
        per_output = range(error.shape[2])
        tracking_rms = np.max([np.sqrt(np.where(kept, error[:, :, i] ** 2, 0.0).sum(axis=1) / samples)
                               for i in per_output], axis=0)
        tracking_max = np.max([np.where(kept, np.abs(error[:, :, i]), 0.0).max(axis=1) for i in per_output], axis=0)
        max_abs_input = np.where(kept[:, :, None], np.abs(u), 0.0).max(axis=(1, 2))
        swing = np.array([[tail_swing(row[:, i]) for i in per_output] for row in error])
    tolerance = np.array([[settle_tolerance(channel, float(y[i])) for i, channel in enumerate(channels)] for y in y0])
    limits = input_limits_per_input(design, plant) if plant.is_mimo else [input_limits(design, simulation)]
    saturated = np.array([np.mean(np.any([at_limit(u[b, :samples[b], j], pairs) for j, pairs in enumerate(limits)],
                                         axis=0)) for b in range(runs)])
    return Chunk(first=first, parameters=parameters[:, [names.index(span.name) for span in job.ranges]],
                 noise_seeds=np.array([seed for _, seed in draws], dtype=np.int64),
                 tracking_rms=tracking_rms, tracking_max=tracking_max, diverged=diverged, samples=samples,
                 settled=~diverged & np.all(swing <= tolerance, axis=1), saturated_fraction=saturated,
                 max_abs_input=max_abs_input,
                 envelope=_envelope([loops.y, np.reshape(error, loops.y.shape), loops.u], ~diverged))


def _envelope(signals: Sequence[np.ndarray], counted: np.ndarray) -> np.ndarray:
    """(len(signals), 2, N): per sample the min and max over the counted runs (NaN where none counts)."""
    if not counted.any():
        return np.full((len(signals), 2, signals[0].shape[1]), np.nan)
    return np.array([[s[counted].min(axis=0), s[counted].max(axis=0)] for s in signals])


def _merged(envelopes: Sequence[np.ndarray]) -> np.ndarray:
    """The chunks' envelopes as one: fmin and fmax pass over the NaN of a chunk where no run counted."""
    stacked = np.array(envelopes)
    return np.stack([np.fmin.reduce(stacked[:, :, 0], axis=0), np.fmax.reduce(stacked[:, :, 1], axis=0)], axis=1)


# ---------------------------------------------------------------- the sweep

@dataclass(frozen=True, eq=False)
class SweepResult(Runs):
    """A sweep: every run's numbers (Runs) and how the sweep was made; to_json has the statistics."""
    plant: PlantSpec
    design: Design
    ranges: tuple[ParameterRange, ...]
    seed: int
    noise_amplitude: float
    engine: str                          # "processes (W)", "in-process" or "dask (ADDRESS)"
    compile_seconds: float               # compiling the loop (0 when it was in the cache)
    run_seconds: float                   # the runs, after compiling

    @property
    def runs(self) -> int:
        return len(self.tracking_rms)

    @property
    def worst(self) -> int:
        """The worst run: the first that diverged soonest, else the largest tracking rms (the first such)."""
        if self.diverged.any():
            return int(np.lexsort((np.arange(self.runs), self.samples, ~self.diverged))[0])
        return int(np.argmax(self.tracking_rms))

    def worst_parameters(self) -> dict[str, float]:
        return {span.name: float(value) for span, value in zip(self.ranges, self.parameters[self.worst])}

    def reproduce_command(self) -> str:
        """The simulate command line of the worst run."""
        worst = self.worst
        words = ["iol-gen", "simulate", self.plant.file, *(f"--plant-param {name}={value!r}"
                                                           for name, value in self.worst_parameters().items())]
        if self.noise_amplitude:
            words += [f"--noise {self.noise_amplitude!r}", f"--noise-seed {int(self.noise_seeds[worst])}"]
        return " ".join(words)

    def to_json(self) -> dict:
        """What `iol-gen sweep --json` prints: the contract's keys, then how the sweep was made."""
        rms = np.where(self.diverged, np.inf, self.tracking_rms)
        worst = self.worst
        return {
            "runs": self.runs,
            "diverged": int(self.diverged.sum()),
            "tracking_rms": {"median": json_number(_percentile(rms, 50)), "p95": json_number(_percentile(rms, 95)),
                             "max": json_number(float(np.max(rms)))},
            "worst": {"parameters": self.worst_parameters(), "tracking_rms": json_number(float(rms[worst])),
                      "run": worst, "noise_seed": int(self.noise_seeds[worst]), "diverged": bool(self.diverged[worst]),
                      "command": self.reproduce_command()},
            "settled": int(self.settled.sum()),
            "saturated_fraction_max": float(np.max(self.saturated_fraction)),
            "parameters": {span.name: [span.low, span.high] for span in self.ranges},
            "seed": self.seed,
            "noise_amplitude": self.noise_amplitude,
            "samples": int(self.envelope.shape[2]),
            "engine": self.engine,
            "compile_seconds": round(self.compile_seconds, 3),
            "run_seconds": round(self.run_seconds, 3),
        }


def _percentile(values: np.ndarray, q: float) -> float:
    """numpy's (linear) percentile, inf where it falls between two diverged runs (inf - inf)."""
    with np.errstate(invalid="ignore"):
        value = float(np.percentile(values, q))
    return math.inf if math.isnan(value) else value


def sweep_job(plant: PlantSpec, design: Design, runs: int, ranges: Sequence[ParameterRange], seed: int = 0,
              noise_amplitude: float | None = None) -> SweepJob:
    """The checked sweep: PlantError for a bad count, an unknown parameter, an empty or inverted range,
    a plant the compiled loop does not run (simulation.integrator: cvodes)."""
    simulation = plant.simulation
    if simulation is None:
        raise plant.error("simulation", "a sweep simulates: the plant file needs the simulation block")
    if not 1 <= runs <= MAX_RUNS:
        raise PlantError(f"must be a whole number from 1 to {MAX_RUNS}, got {runs}", plant.file, "--runs")
    if not fits(plant, "tdo", simulation.integrator):
        raise plant.error("simulation.integrator", "simulation.integrator is cvodes, the per-sample reference; a "
                                                   "sweep runs the compiled RK4 (integrator: rk4)")
    known = [symbol.name for symbol in parameter_values(plant, simulated=True)]
    seen = set()
    for span in ranges:
        if span.name not in known:
            raise PlantError(f"unknown parameter {span.name!r} (the simulated plant's parameters: "
                             f"{', '.join(known) or 'none'})", plant.file, "--param")
        if span.name in seen:
            raise PlantError(f"{span.name} is given twice", plant.file, "--param")
        if not span.low < span.high:
            what = "an empty range" if span.low == span.high else "an inverted range"
            raise PlantError(f"{span.name}={span.low!r}:{span.high!r} is {what}: give LOW < HIGH", plant.file, "--param")
        seen.add(span.name)
    samples = sample_count(plant, design.sample_time)
    amplitude = simulation.noise_amplitude if noise_amplitude is None else float(noise_amplitude)
    return SweepJob(plant=plant, design=design, program=loop_program(plant, design, simulation.substeps),
                    ranges=tuple(sorted(ranges, key=lambda span: span.name)), seed=int(seed), runs=runs,
                    samples=samples, noise_kind=simulation.noise_kind, noise_amplitude=amplitude)


def run_sweep(job: SweepJob, workers: int | None = None, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> SweepResult:
    """All runs of `job`: on `workers` local processes (default: every core; 1 runs them here), or on
    the Dask cluster at `scheduler`. `progress(done, runs)` after each chunk."""
    loop = compile_loop(job.program)             # once, here: the workers find it in the cache
    chunks = [(first, min(first + CHUNK_RUNS, job.runs)) for first in range(0, job.runs, CHUNK_RUNS)]
    start = time.perf_counter()
    if scheduler is not None:
        engine, results = f"dask ({scheduler})", _dask(job, chunks, scheduler)
    else:
        count = min(workers or os.cpu_count() or 1, len(chunks))
        engine = "in-process" if count == 1 else f"processes ({count})"
        results = _local(job, chunks) if count == 1 else _processes(job, chunks, count)
    done = {}
    for chunk in results:
        done[chunk.first] = chunk
        if progress is not None:
            progress(sum(len(c.tracking_rms) for c in done.values()), job.runs)
    ordered = [done[first] for first, _ in chunks]

    joined = {name: np.concatenate([getattr(chunk, name) for chunk in ordered]) for name in PER_RUN}
    return SweepResult(plant=job.plant, design=job.design, ranges=job.ranges, seed=job.seed,
                       noise_amplitude=job.noise_amplitude, engine=engine, **joined,
                       envelope=_merged([chunk.envelope for chunk in ordered]),
                       compile_seconds=loop.compile_seconds, run_seconds=time.perf_counter() - start)


def _local(job: SweepJob, chunks: Sequence[tuple[int, int]]) -> Iterator[Chunk]:
    for first, last in chunks:
        yield run_chunk(job, first, last)


_worker_job: SweepJob | None = None      # in a local worker process: the job it was started with


def _start_worker(job: SweepJob) -> None:
    global _worker_job
    _worker_job = job


def _worker_chunk(first: int, last: int) -> Chunk:
    return run_chunk(_worker_job, first, last)


def _processes(job: SweepJob, chunks: Sequence[tuple[int, int]], workers: int) -> Iterator[Chunk]:
    """Local worker processes, each sent the job once (forked from a server that has this module
    loaded, where the platform has one; else started afresh)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
    else:
        context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_start_worker,
                             initargs=(job,)) as pool:
        futures = [pool.submit(_worker_chunk, first, last) for first, last in chunks]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


def _dask(job: SweepJob, chunks: Sequence[tuple[int, int]], scheduler: str) -> Iterator[Chunk]:
    from distributed import Client, as_completed as completed      # slow to import: only with a scheduler
    with Client(scheduler) as client:
        shared = client.scatter(job, broadcast=True)
        futures = [client.submit(run_chunk, shared, first, last, pure=False) for first, last in chunks]
        for future in completed(futures):
            yield future.result()


# ---------------------------------------------------------------- text and plot

def sweep_text(result: SweepResult) -> str:
    summary = result.to_json()
    rms = summary["tracking_rms"]
    ranges = ", ".join(f"{span.name} in [{span.low:g}, {span.high:g}]" for span in result.ranges) or "no parameters"

    def number(value) -> str:
        return "inf (diverged)" if value is None else f"{value:.4g}"
    lines = [f"sweep {result.plant.name}: {result.runs} runs, {ranges}, seed {result.seed}, "
             f"noise {result.noise_amplitude:g} ({result.engine})",
             f"  diverged: {summary['diverged']}; settled: {summary['settled']}",
             f"  tracking rms: median {number(rms['median'])}, p95 {number(rms['p95'])}, max {number(rms['max'])}",
             f"  worst: run {summary['worst']['run']}, " + ", ".join(f"{k} = {v:.6g}" for k, v in
                                                                    summary["worst"]["parameters"].items()),
             f"    again: {summary['worst']['command']}",
             f"  {result.run_seconds:.2f} s for the runs (compiling the loop: {result.compile_seconds:.2f} s)"]
    return "\n".join(lines) + "\n"


def plot_sweep(result: SweepResult, worst_run, path) -> None:
    """PNG: the envelopes of y, y - y_m and u over the runs that did not diverge, with the worst run
    (`worst_run`, a SimulationResult of it) and its reference model; a MIMO plant: a row for each output's y_i
    and y_i - y_m,i, then one for each input. Written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg     # matplotlib is slow to import: only to plot
    from matplotlib.figure import Figure

    mimo = result.plant.is_mimo
    samples = result.envelope.shape[2]
    t = np.arange(samples) * result.design.sample_time
    bands = plottable(result.envelope if mimo else result.envelope[..., None])      # (3, 2, N, m)
    worst_y, worst_y_m, worst_u = (np.reshape(plottable(values), (len(worst_run.t), -1))
                                   for values in (worst_run.y, worst_run.y_m, worst_run.u))
    rows = []                                                                       # (label, band, worst, model)
    for i, out in enumerate(result.plant.outputs):
        rows += [(out, bands[0, :, :, i], worst_y[:, i], worst_y_m[:, i]),
                 (f"{out} - {out}_m", bands[1, :, :, i], plottable(worst_y[:, i] - worst_y_m[:, i]), None)]
    for j, name in enumerate([s.name for s in result.plant.inputs] if mimo else ["u"]):
        rows.append((name, bands[2, :, :, j], worst_u[:, j], None))
    figure = Figure(figsize=(8, 2.5 * len(rows)))
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for axis, (label, band, line, model) in zip(axes, rows):
        axis.fill_between(t, band[0], band[1], color="tab:blue", alpha=0.3, linewidth=0,
                          label=f"envelope of {result.runs - int(result.diverged.sum())} runs")
        axis.plot(worst_run.t, line, color="tab:red", linewidth=0.9, label=f"worst (run {result.worst})")
        if model is not None:
            axis.plot(worst_run.t, model, "k--", linewidth=0.9, label=f"{label}_m of the worst run")
        axis.set_ylabel(label)
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("t [s]")
    ranges = ", ".join(f"{span.name} in [{span.low:g}, {span.high:g}]" for span in result.ranges)
    figure.suptitle(f"{result.plant.name}: {result.runs} runs, {ranges}")
    figure.tight_layout()
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=100)
    write_file(image.getvalue(), path)
