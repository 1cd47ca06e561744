"""Symbolic analysis time on n-state chains (relative degree n): iol-gen against plain iterated SymPy.

The chain: x_i' = x_(i+1) + sin(x_i) x_(i-1) - x_i^3/3 (x_0 := 1), x_n' = -x_n + sin(x_1) x_n^2 + u, y = x_1.
"""
from __future__ import annotations

import multiprocessing
import time

import sympy as sp

from toolchain.analysis import analysis_json, analyze
from toolchain.spec import parse_plant


def chain_text(n: int) -> str:
    states = [f"x{i}" for i in range(1, n + 1)]
    f = [f"x{i + 1} + sin(x{i})*{'x' + str(i - 1) if i > 1 else 1} - x{i}**3/3" for i in range(1, n)]
    f.append(f"-x{n} + sin(x1)*x{n}**2")
    return (f"name: chain{n}\nstates: [{', '.join(states)}]\ninputs: [u]\noutputs: [y]\n"
            f"f: [{', '.join(repr(e) for e in f)}]\ng: [{', '.join(['0'] * (n - 1) + ['1'])}]\nh: [x1]\n")


def iol_gen_seconds(n: int) -> tuple[float, int]:
    """Wall time of reading, analysing and printing the JSON report; returns (seconds, relative degree)."""
    start = time.perf_counter()
    out = analysis_json(analyze(parse_plant(chain_text(n), f"chain{n}.yaml")))
    return time.perf_counter() - start, out["relative_degree"]


def plain_sympy_seconds(n: int) -> float:
    """The textbook loop: L <- grad(L) . f until grad(L) . g is not zero, no simplification."""
    start = time.perf_counter()
    plant = parse_plant(chain_text(n), "chain.yaml")
    lie = plant.h[0]
    for _ in range(n):
        if sum(sp.diff(lie, x) * gx for x, gx in zip(plant.states, plant.g)) != 0:
            break
        lie = sum(sp.diff(lie, x) * fx for x, fx in zip(plant.states, plant.f))
    b = sum(sp.diff(lie, x) * gx for x, gx in zip(plant.states, plant.g))
    a = sum(sp.diff(lie, x) * fx for x, fx in zip(plant.states, plant.f))
    str(a), str(b)
    return time.perf_counter() - start


def _plain_worker(n, queue):
    queue.put(plain_sympy_seconds(n))


def plain_sympy_with_timeout(n: int, timeout: float) -> float | None:
    """Plain SymPy in a child process; None when it did not finish within `timeout` seconds."""
    queue: multiprocessing.Queue = multiprocessing.Queue()
    process = multiprocessing.Process(target=_plain_worker, args=(n, queue))
    process.start()
    process.join(timeout)
    if process.is_alive():
        process.terminate()
        process.join()
        return None
    return queue.get()
