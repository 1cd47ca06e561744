"""Monte Carlo sweeps: the closed loop run over sampled plant parameters (and noise seeds), the design fixed.

Run i of a sweep with seed S draws its parameters and its noise seed from numpy's generator seeded
with (S, i) only: each parameter uniform in its range, in the order of the names, then the noise
seed. A run's numbers therefore do not depend on how the runs are split, on the number of workers,
or on whether local processes or a Dask cluster run them; `iol-gen simulate --plant-param NAME=VALUE
... --noise-seed SEED` runs any of them again (the worst case prints that command).

Runs go in chunks (tasks) of at most CHUNK_RUNS runs and CHUNK_SAMPLES run-samples through the compiled
loop (toolchain.fastloop): LANES runs side by side per call. Each chunk returns the runs' numbers and the
envelope (min and max over the runs that did not diverge, per sample) of y, y - y_m and u. The chunks are
taken as they finish, a few per worker in flight: each chunk's numbers go into arrays of one entry per run
and its envelope is merged into one (order-free, -0.0 below 0.0), so the memory is the runs' numbers and
one envelope whatever the number of chunks.

A local worker process ends when the sweep's process ends, SIGKILL included. A scheduler is checked before
anything is sent: something must answer at its address within Dask's connect timeout with a Dask
handshake, and say it is a scheduler.

A MIMO plant (as many outputs as inputs) is swept as simulate_mimo runs it: every output its command, its
reference model and its noise (seeded with the run's noise seed + i); a run's tracking_rms and tracking_max
are the largest over the outputs, and the envelopes have one column per output (per input for u).
"""
from __future__ import annotations

import asyncio
import ctypes
import io
import math
import multiprocessing
import os
import re
import select
import signal
import socket
import ssl
import struct
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from contextlib import ExitStack
from dataclasses import dataclass, fields
from functools import lru_cache
from itertools import islice
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from .closed_loop import (DIVERGENCE_FACTOR, MAX_STEPS, at_limit, measurement_noise, sample_count, settle_tolerance,
                          tail_swing)
from .commands import command, initial_state
from .dag import DOUBLE_MIN
from .design import Design, json_number
from .errors import PlantError, quoted, shown
from .fastloop import LANES, LoopProgram, compile_loop, fits, loop_program, run_loops, start_state
from .mimo.simulation import input_limits_per_input, plottable, steady_inputs
from .output import write_file
from .plant_model import output_function, parameter_values
from .simulation import input_limits, steady_input
from .spec import PlantSpec, channel_simulation, underflows

CHUNK_RUNS = 64                          # the most runs per task (a multiple of fastloop.LANES)
CHUNK_SAMPLES = 2 ** 19                  # the most run-samples per task: it keeps its runs' trajectories
MAX_RUNS = 1_000_000                     # the sweep keeps about 100 bytes per run
MAX_SWEEP_STEPS = 10 ** 10               # integration steps of a sweep: runs x samples x substeps
MAX_WORKERS = 256                        # local processes (each holds its own iol-gen)
IN_FLIGHT = 2                            # chunks per worker submitted and not yet taken
SCHEMES = ("tcp", "tls", "inproc")       # of a scheduler's address; inproc: a cluster in this process
HANDSHAKE_BYTES = 1 << 16                # the most a scheduler's first message may hold (Dask's: about 60)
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
        raise ValueError(f"expected NAME=LOW:HIGH, got {quoted(text)}")
    name, low, high = match.group(1), *(_finite(part, text) for part in match.group(2, 3))
    return ParameterRange(name, low, high)


def _finite(part: str, text: str) -> float:
    try:
        value = float(part)
    except ValueError:
        raise ValueError(f"{quoted(part.strip())} in {quoted(text)} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{quoted(part.strip())} in {quoted(text)} is not a finite number")
    if underflows(part, value) or (value and abs(value) < DOUBLE_MIN):
        raise ValueError(f"{quoted(part.strip())} in {quoted(text)} is below the range of a double (about 2.2e-308)")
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


def merge_envelopes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two chunks' envelopes as one, the same bits in either order: fmin and fmax pass over the NaN of a chunk
    where no run counted, and of two zeros the minimum is -0.0 and the maximum 0.0 (fmin and fmax return
    either)."""
    zeros = (a == 0) & (b == 0)
    low = np.where(zeros[:, 0], np.where(np.signbit(a[:, 0]) | np.signbit(b[:, 0]), -0.0, 0.0),
                   np.fmin(a[:, 0], b[:, 0]))
    high = np.where(zeros[:, 1], np.where(np.signbit(a[:, 1]) & np.signbit(b[:, 1]), -0.0, 0.0),
                    np.fmax(a[:, 1], b[:, 1]))
    return np.stack([low, high], axis=1)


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
              noise_amplitude: float | None = None, max_steps: int = MAX_STEPS,
              max_sweep_steps: int = MAX_SWEEP_STEPS) -> SweepJob:
    """The checked sweep: PlantError for a bad count, an unknown parameter, an empty, inverted or too wide
    range, a plant the compiled loop does not run (simulation.integrator: cvodes), a run of more than
    `max_steps` integration steps or a sweep of more than `max_sweep_steps`."""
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
            raise PlantError(f"unknown parameter {quoted(span.name)} (the simulated plant's parameters: "
                             f"{', '.join(known) or 'none'})", plant.file, "--param")
        if span.name in seen:
            raise PlantError(f"{shown(span.name)} is given twice", plant.file, "--param")
        if not span.low < span.high:
            what = "an empty range" if span.low == span.high else "an inverted range"
            raise PlantError(f"{shown(span.name)}={span.low!r}:{span.high!r} is {what}: give LOW < HIGH", plant.file,
                             "--param")
        if not math.isfinite(span.high - span.low):
            raise PlantError(f"{shown(span.name)}={span.low!r}:{span.high!r} is wider than the double range (HIGH - LOW "
                             f"overflows): give a narrower range", plant.file, "--param")
        seen.add(span.name)
    samples = sample_count(plant, design.sample_time, max_steps)
    steps = runs * samples * simulation.substeps
    if steps > max_sweep_steps:
        raise PlantError(f"{runs} runs of {samples} samples x {simulation.substeps} RK4 substeps are {steps:.4g} "
                         f"integration steps, more than the bound of {max_sweep_steps} for a sweep (raise it with "
                         f"--max-sweep-steps)", plant.file, "--runs")
    amplitude = simulation.noise_amplitude if noise_amplitude is None else float(noise_amplitude)
    return SweepJob(plant=plant, design=design, program=loop_program(plant, design, simulation.substeps),
                    ranges=tuple(sorted(ranges, key=lambda span: span.name)), seed=int(seed), runs=runs,
                    samples=samples, noise_kind=simulation.noise_kind, noise_amplitude=amplitude)


def chunk_runs(samples: int) -> int:
    """Runs per chunk for runs of `samples` samples: CHUNK_RUNS, fewer for long runs so that a chunk's
    trajectories stay within CHUNK_SAMPLES run-samples, a multiple of LANES (at least LANES)."""
    return LANES * max(1, min(CHUNK_RUNS // LANES, CHUNK_SAMPLES // (LANES * samples)))


def check_workers(workers: int, file: str = "") -> int:
    """`workers` (of --workers) if it is from 1 to MAX_WORKERS, else PlantError at --workers."""
    if not 1 <= workers <= MAX_WORKERS:
        raise PlantError(f"must be a whole number from 1 to {MAX_WORKERS}, got {workers}", file, "--workers")
    return workers


def run_sweep(job: SweepJob, workers: int | None = None, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> SweepResult:
    """All runs of `job`: on `workers` local processes (default: every core, at most MAX_WORKERS; 1 runs
    them here), or on the Dask cluster at `scheduler` (checked first: connect_scheduler). `progress(done,
    runs)` after each chunk."""
    size = chunk_runs(job.samples)
    chunks = [(first, min(first + size, job.runs)) for first in range(0, job.runs, size)]
    with ExitStack() as stack:
        client = None if scheduler is None else stack.enter_context(connect_scheduler(scheduler, job.plant.file))
        count = min(check_workers(workers, job.plant.file) if workers is not None else os.cpu_count() or 1,
                    MAX_WORKERS, len(chunks))
        loop = compile_loop(job.program)             # once, here: the workers find it in the cache
        start = time.perf_counter()
        if client is not None:
            engine, results = f"dask ({scheduler})", _dask(client, job, chunks)
        else:
            engine = "in-process" if count == 1 else f"processes ({count})"
            results = _local(job, chunks) if count == 1 else _processes(job, chunks, count)
        per_run, envelope = _collect(job, results, progress)
    return SweepResult(plant=job.plant, design=job.design, ranges=job.ranges, seed=job.seed,
                       noise_amplitude=job.noise_amplitude, engine=engine, **per_run, envelope=envelope,
                       compile_seconds=loop.compile_seconds, run_seconds=time.perf_counter() - start)


def _collect(job: SweepJob, chunks: Iterable[Chunk],
             progress: Callable[[int, int], None] | None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The chunks' numbers, one entry per run in run order, and their envelopes merged, taken as the chunks
    arrive in any order: no chunk is kept once taken."""
    per_run: dict[str, np.ndarray] = {}
    envelope = None
    done = 0
    for chunk in chunks:
        span = slice(chunk.first, chunk.first + len(chunk.tracking_rms))
        for name in PER_RUN:
            values = getattr(chunk, name)
            if name not in per_run:
                per_run[name] = np.empty((job.runs, *values.shape[1:]), dtype=values.dtype)
            per_run[name][span] = values
        envelope = chunk.envelope if envelope is None else merge_envelopes(envelope, chunk.envelope)
        done += span.stop - span.start
        if progress is not None:
            progress(done, job.runs)
    return per_run, envelope


def in_flight(submit: Callable[[int, int], object], first_done: Callable[[set], tuple[set, set]],
              chunks: Iterable[tuple[int, int]], window: int) -> Iterator[Chunk]:
    """The results of the chunks (first, last), each submitted by `submit` and taken as it finishes, with at
    most `window` submitted and not yet taken (the rest wait here, not as finished results in memory).
    `first_done(pending)` waits for one or more: (done, not done), as concurrent.futures.wait."""
    waiting = iter(chunks)
    pending = {submit(first, last) for first, last in islice(waiting, window)}
    try:
        while pending:
            done, pending = first_done(pending)
            for future in done:
                yield future.result()
                for first, last in islice(waiting, 1):
                    pending.add(submit(first, last))
    finally:
        for future in pending:
            future.cancel()


def _local(job: SweepJob, chunks: Sequence[tuple[int, int]]) -> Iterator[Chunk]:
    for first, last in chunks:
        yield run_chunk(job, first, last)


_worker_job: SweepJob | None = None      # in a local worker process: the job it was started with
PR_SET_PDEATHSIG = 1                     # prctl(2): the signal this process gets when its parent ends


def _start_worker(job: SweepJob, sweep: int) -> None:
    """A local worker's start: keep the job; end with the sweep's process `sweep`, even when that one is
    killed (SIGKILL leaves it no time to stop its workers)."""
    global _worker_job
    _worker_job = job
    if sys.platform.startswith("linux"):          # the parent: the fork server (it ends with the sweep) or the sweep
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    threading.Thread(target=_end_with, args=(sweep, os.getppid()), name="iol-gen sweep watchdog", daemon=True).start()


def _end_with(sweep: int, parent: int) -> None:
    """Wait for the process `sweep` to end (or, without pidfd_open, this process's `parent`: once a second),
    then end this process at once. The parent's signal above can be missed: it may end before prctl."""
    try:
        watched = os.pidfd_open(sweep)
    except ProcessLookupError:                    # gone already
        os._exit(1)
    except (AttributeError, OSError):             # not Linux 5.3+
        while os.getppid() == parent:
            time.sleep(1.0)
    else:
        select.select([watched], [], [])
    os._exit(1)


def _worker_chunk(first: int, last: int) -> Chunk:
    return run_chunk(_worker_job, first, last)


def _processes(job: SweepJob, chunks: Sequence[tuple[int, int]], workers: int) -> Iterator[Chunk]:
    """Local worker processes, each sent the job once (forked from a server that has this module
    loaded, where the platform has one; else started afresh); each ends when this process does."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload([__name__])
    else:
        context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_start_worker,
                             initargs=(job, os.getpid())) as pool:
        yield from in_flight(lambda first, last: pool.submit(_worker_chunk, first, last),
                             lambda pending: wait(pending, return_when=FIRST_COMPLETED), chunks, IN_FLIGHT * workers)


def _dask(client, job: SweepJob, chunks: Sequence[tuple[int, int]]) -> Iterator[Chunk]:
    """The chunks on the cluster of `client` (a distributed.Client), the job sent to every worker once."""
    from distributed import wait as dask_wait
    shared = client.scatter(job, broadcast=True)
    window = IN_FLIGHT * max(sum(client.nthreads().values()), 8)      # workers may join later
    yield from in_flight(lambda first, last: client.submit(run_chunk, shared, first, last, pure=False),
                         lambda pending: dask_wait(pending, return_when="FIRST_COMPLETED"), chunks, window)


# ---------------------------------------------------------------- the scheduler

def scheduler_address(text: str) -> str:
    """The address of --scheduler as Dask writes it: tcp://HOST:PORT (also given as HOST:PORT),
    tls://HOST:PORT, or inproc://... (a cluster in this process). ValueError with what is wrong."""
    scheme, separator, place = text.partition("://")
    if not separator:
        scheme, place = "tcp", text
    if scheme not in SCHEMES:
        raise ValueError(f"{quoted(scheme)} is not the scheme of a Dask scheduler's address: give tcp://HOST:PORT or "
                         f"tls://HOST:PORT, got {quoted(text)}")
    if scheme == "inproc" and not place:
        raise ValueError(f"expected inproc://ADDRESS (a cluster in this process), got {quoted(text)}")
    if scheme != "inproc":
        _host_port(place, text)
    return f"{scheme}://{place}"


def _host_port(place: str, text: str) -> tuple[str, int]:
    """HOST:PORT ([HOST]:PORT for IPv6) -> (HOST, PORT); ValueError naming `text` otherwise."""
    host, colon, port = place.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not (colon and host and port.isascii() and port.isdigit() and len(port) <= 5 and 1 <= int(port) <= 65535) \
            or any(character.isspace() or character in "/[]@" for character in host):
        raise ValueError(f"expected tcp://HOST:PORT or tls://HOST:PORT (PORT from 1 to 65535; a scheduler's is "
                         f"8786 unless it was started with another), got {quoted(text)}")
    return host, int(port)


def connect_scheduler(address: str, file: str = ""):
    """A distributed.Client of the Dask scheduler at `address`, once something answered there within Dask's
    connect timeout (distributed.comm.timeouts.connect) with a Dask handshake and said it is a scheduler;
    PlantError at --scheduler ("no Dask scheduler at ADDRESS: why") otherwise. Dask's TLS settings
    (distributed.comm.tls) apply, for tls:// addresses."""
    import dask                                   # slow to import: only with a scheduler
    from dask.utils import parse_timedelta
    from distributed import Client
    from distributed.security import Security

    def refused(why: str) -> PlantError:
        return PlantError(f"no Dask scheduler at {shown(address)}: {why}", file, "--scheduler")
    try:
        address = scheduler_address(address)
    except ValueError as exc:
        raise PlantError(str(exc), file, "--scheduler") from None
    timeout = parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), default="seconds")
    try:
        security = Security()
        arguments = security.get_connection_args("client")
    except (OSError, ValueError) as exc:          # a TLS file of the configuration that cannot be read
        given = ", ".join(f"{key} {quoted(str(dask.config.get('distributed.comm.tls.' + key, None)))}"
                          for key in ("ca-file", "client.cert", "client.key"))
        raise PlantError(f"Dask's TLS settings (distributed.comm.tls: {given}) cannot be used: "
                         f"{getattr(exc, 'strerror', None) or exc}", file, "--scheduler") from None
    scheme = address.partition("://")[0]
    if arguments["require_encryption"] and scheme != "tls":
        raise refused("Dask's configuration requires encryption (distributed.comm.require-encryption): give a "
                      "tls:// address")
    if scheme == "tls" and arguments["ssl_context"] is None:
        raise refused("tls:// needs Dask's TLS settings: distributed.comm.tls.ca-file, .client.cert and "
                      ".client.key (docs/sweep.md)")
    if scheme != "inproc":
        try:
            _hello(address, timeout, arguments["ssl_context"])
        except (OSError, ValueError) as exc:
            raise refused(_reason(exc, timeout)) from None
    try:
        kind = _identity(address, timeout, arguments)
    except Exception as exc:                      # what the server sent back, its own errors too: not iol-gen's
        raise refused(_reason(exc, timeout)) from None
    if kind != "Scheduler":
        raise refused(f"a Dask {kind} answers there, not a scheduler (give its scheduler's address)")
    try:
        return Client(address, timeout=timeout, security=security)
    except (OSError, ValueError, asyncio.TimeoutError) as exc:
        raise refused(_reason(exc, timeout)) from None


def _hello(address: str, timeout: float, context: ssl.SSLContext | None) -> None:
    """Check what answers at the tcp:// or tls:// `address`: a Dask server speaks first, one message of
    frames (8 bytes of its length, then the frame count, each frame's length and the frames), which must
    come within `timeout` s and hold at most HANDSHAKE_BYTES (Dask itself waits without end, and takes
    whatever it reads first for the length: a proxy's text asked numpy for exabytes). ValueError with what
    answered instead; OSError (TimeoutError, ConnectionRefusedError, ...) from the connection."""
    scheme, _, place = address.partition("://")
    deadline = time.monotonic() + timeout
    with socket.create_connection(_host_port(place, address), timeout=timeout) as connection:
        with context.wrap_socket(connection) if scheme == "tls" else connection as stream:
            head = _receive(stream, 8, deadline)
            (size,) = struct.unpack("Q", head)
            if not (16 <= size <= HANDSHAKE_BYTES and _framed(_receive(stream, size, deadline))):
                raise ValueError(f"what answers is not Dask (its first bytes: {head!r})")


def _framed(body: bytes) -> bool:
    """Whether `body` is Dask's frames: their count, each one's length (8 bytes each), the frames."""
    (count,) = struct.unpack_from("Q", body)
    return 1 <= count < len(body) // 8 and 8 * (count + 1) + sum(struct.unpack_from(f"{count}Q", body, 8)) == len(body)


def _receive(stream: socket.socket, size: int, deadline: float) -> bytes:
    """`size` bytes from `stream` by `deadline` (time.monotonic); TimeoutError, or ConnectionError at its end."""
    data = b""
    while len(data) < size:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("nothing answered")
        stream.settimeout(left)
        piece = stream.recv(size - len(data))
        if not piece:
            raise ConnectionError("it closed the connection" + (" without a word" if not data else " mid-message"))
        data += piece
    return data


def _reason(failure: BaseException, timeout: float) -> str:
    """What a failed connection says, in a few words."""
    if isinstance(failure, (TimeoutError, asyncio.TimeoutError)):
        return (f"nothing answered within {timeout:g} s (distributed.comm.timeouts.connect); a Dask scheduler "
                f"answers at once: is this another server's port (the dashboard's), or a tls:// scheduler's?")
    if isinstance(failure, ssl.SSLError):
        return f"TLS: {failure.reason or failure}"
    if isinstance(failure, socket.gaierror):
        return f"its host is not known ({failure.strerror})"
    if isinstance(failure, OSError) and failure.strerror:
        return failure.strerror
    return str(failure) or type(failure).__name__


def _identity(address: str, timeout: float, arguments: dict) -> str:
    """What the Dask server at `address` says it is ("Scheduler", "Worker", "Nanny"), asked within `timeout` s
    on an event loop of its own (the caller's thread may run one)."""
    from distributed.core import rpc

    async def ask() -> dict:
        async with rpc(address, timeout=timeout, connection_args=arguments) as server:
            return await server.identity()
    with ThreadPoolExecutor(1) as thread:
        answer = thread.submit(asyncio.run, asyncio.wait_for(ask(), timeout)).result()
    return str(answer.get("type")) if isinstance(answer, dict) else "server of another kind"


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
