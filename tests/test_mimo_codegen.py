"""Code generation for square MIMO designs: the generated C (NAME_step(s, y[m], r[m], u[m])) and Python
(Controller.step(y, r) -> list) against an independent implementation of the MIMO law written here (the
per-sample equations of docs/mimo.md, with full histories and full matrix products), strict compiles as C and
C++, the non-finite guard on vectors, the bumpless start, operation counts and the size of the state.
A SISO design is the m = 1 case of the same lowering (tests/test_generated.py holds its golden files)."""
from __future__ import annotations

import ast
import ctypes
import dataclasses
import json
import math
import re
import subprocess

import numpy as np
import pytest

from toolchain.cli import main
from toolchain.design import code_constants
from toolchain.figures import rounded
from toolchain.lower import _constants, Names, law_of, lower, operation_counts, state_bytes
from toolchain.mimo.design import Channel, MimoDesign, MimoDesignChecks, mimo_checks_json, mimo_code_constants
from toolchain.pipeline import generate, load_and_analyze
from toolchain.render import render

from conftest import PLANTS, paper_design
from test_sanitizers import FLAGS as SANITIZER_FLAGS
from test_sanitizers import DRIVER, MIMO_CASES, SANITIZE, VALGRIND, hostile_sequence
from test_sanitizers import generated as sanitizer_generation
from test_sanitizers import run as run_sanitized
from test_codegen import (C_FLAGS, CXX_FLAGS, FLOAT_BOUND_EPSILONS, FLOAT_EPSILON, GCC, GXX, LIBRARY_FLAGS, NM,
                          REGROUPING_BOUND, load_python, needs_gcc)

SAMPLES = 3000
CHECKS = MimoDesignChecks(region={}, region_source="given", spectral_radius_max=0.5, decoupling_norm_max=0.2,
                          zero_dynamics="none", failures=())


def channel(output: str, reference_poles, observer_poles, alpha: float, ds: int) -> Channel:
    """Output `output`'s reference model and observer from their poles (b_m = -a_m1: at rest at r = y)."""
    reference, observer = np.poly(reference_poles), np.poly(observer_poles)
    coefficients = tuple(-float(c) for c in reference[:0:-1])
    return Channel(output, len(reference_poles), coefficients, -coefficients[0],
                   tuple(-float(c) for c in observer[1:]), alpha, ds)


def mimo_design(b_hat, channels, d: int = 3, limits=None, precision: str = "double", name: str = "arm") -> MimoDesign:
    """A hand-built MimoDesign: B_hat^-1 by numpy, the checks passed."""
    m = len(channels)
    inverse = tuple(tuple(float(v) for v in row) for row in np.linalg.inv(np.array(b_hat, dtype=float)))
    return MimoDesign(name=name, plant_file=f"plants/{name}.yaml", inputs=tuple(f"tau{j + 1}" for j in range(m)),
                      outputs=tuple(c.output for c in channels), sample_time=0.001, channels=tuple(channels),
                      b_hat=tuple(tuple(float(v) for v in row) for row in b_hat), b_hat_inverse=inverse,
                      tdc_delay_samples=d, input_limits=limits, precision=precision, checks=CHECKS)


# r = (1, 2), a full B_hat, d != ds_i (one longer, one shorter), limits; r = (2, 2) with a diagonal B_hat and
# an observer delay longer than d; r = (2, 1, 3), full, d = ds_i.
DESIGNS = {
    "r12_full": mimo_design(((2.0, 0.6), (-0.4, 3.0)),
                            [channel("q1", [-3.0], [-60.0], 0.9, 2), channel("q2", [-4.0, -5.0], [-80.0, -90.0], 0.8, 5)],
                            d=3, limits=((-6.0, 6.0), (-5.0, 5.0))),
    "r22_diagonal": mimo_design(((2.0, 0.0), (0.0, 4.0)),
                                [channel("q1", [-4.0, -4.0], [-100.0, -100.0], 0.8, 4),
                                 channel("q2", [-3.0, -6.0], [-70.0, -70.0], 1.0, 1)], d=2),
    "r213_full": mimo_design(((3.0, 0.5, -0.2), (0.4, 2.0, 0.3), (0.1, -0.6, 4.0)),
                             [channel("q1", [-3.0, -4.0], [-50.0, -60.0], 0.9, 2), channel("q2", [-5.0], [-40.0], 0.7, 2),
                              channel("q3", [-2.0, -3.0, -4.0], [-50.0, -55.0, -60.0], 1.0, 2)],
                             d=2, limits=((-8.0, 8.0), (-8.0, 8.0), (-8.0, 8.0))),
}


# ----------------------------------------------------------------------------------------
# The independent implementation: the MIMO law of docs/mimo.md, per sample, with plain lists as full histories.

def mimo_law(design: MimoDesign, ys, rs, number=float, regrouped: bool = True, start=None,
             store_unclipped: bool = False) -> list[list]:
    """u_k (a list of m) for every sample. `number` is float (double) or np.float32; constants are computed in
    double and rounded once. `regrouped` writes w as the generated code does, alpha_i w_i,k-ds_i +
    sum_j (alpha_i B_hat_ij) (u_j,k - u_j,k-ds_i) + K_i,r_i e_i,k, otherwise as the law prints it. `start` =
    (y0, u0) lists: zhat_i = (y0_i, 0 ...), every u before the first sample u0 (clipped), every w 0; a
    non-finite entry counts as 0. `store_unclipped` builds the wrong controller that keeps the unclipped input."""
    m, d = design.num_outputs, design.tdc_delay_samples
    zero = number(0.0)
    ts = number(design.sample_time)
    b_hat = [[number(v) for v in row] for row in design.b_hat]
    inverse = [[number(v) for v in row] for row in design.b_hat_inverse]
    alpha_b_hat = [[number(c.alpha * v) for v in row] for c, row in zip(design.channels, design.b_hat)]
    limits = None if design.input_limits is None else [(number(lo), number(hi)) for lo, hi in design.input_limits]

    def clip(values):
        return values if limits is None else [min(max(v, lo), hi) for v, (lo, hi) in zip(values, limits)]

    def finite_or_zero(values):
        return [number(v) if math.isfinite(v) else zero for v in values]

    y0, u0 = ([0.0] * m, [0.0] * m) if start is None else start
    u0 = clip(finite_or_zero(u0))
    zhat = [[v] + [zero] * (c.relative_degree - 1) for v, c in zip(finite_or_zero(y0), design.channels)]
    u_past, w_past = [], []              # every stored vector, oldest first
    out = []

    def back(history, delay, before):
        return history[-delay] if len(history) >= delay else before

    for y, r in zip(ys, rs):
        last = u_past[-1] if u_past else u0
        if not all(math.isfinite(v) for v in (*y, *r)):
            out.append(list(last))
            continue
        y, r = [number(v) for v in y], [number(v) for v in r]
        e = [zhat[i][0] - y[i] for i in range(m)]
        w_d, u_d = back(w_past, d, [zero] * m), back(u_past, d, u0)
        delta = []
        for i, c in enumerate(design.channels):
            total = -w_d[i]
            for j in range(c.relative_degree):
                total = total + number(c.reference_coefficients[j]) * zhat[i][j]
            delta.append(total + number(c.reference_gain) * r[i])
        unclipped = []
        for j in range(m):
            total = u_d[j]
            for i in range(m):
                total = total + inverse[j][i] * delta[i]
            unclipped.append(total)
        u = clip(unclipped)
        stored = unclipped if store_unclipped else u
        w = []
        for i, c in enumerate(design.channels):
            ds = c.tdo_delay_samples
            w_ds, u_ds = back(w_past, ds, [zero] * m)[i], back(u_past, ds, u0)
            if regrouped:
                total = number(c.alpha) * w_ds
                for j in range(m):
                    total = total + alpha_b_hat[i][j] * (stored[j] - u_ds[j])
            else:
                total = w_ds
                for j in range(m):
                    total = total - b_hat[i][j] * u_ds[j]
                for j in range(m):
                    total = total + b_hat[i][j] * stored[j]
                total = number(c.alpha) * total
            w.append(total + number(c.tdo_gains[-1]) * e[i])
        new = []
        for i, c in enumerate(design.channels):
            gains = [number(k) for k in c.tdo_gains]
            new.append([zhat[i][j] + ts * (zhat[i][j + 1] + gains[j] * e[i]) for j in range(c.relative_degree - 1)]
                       + [zhat[i][-1] + ts * w[i]])
        if not all(math.isfinite(v) for v in (*unclipped, *w, *(x for z in new for x in z))):
            out.append(list(last))
            continue
        zhat = new
        u_past.append(stored)
        w_past.append(w)
        out.append(u)
    return out


def drive_signals(m: int, samples: int = SAMPLES, seed: int = 7):
    """Random y (a slow sine per output plus noise) and r (random steps every 300 samples) sequences."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) * 1e-3
    ys = [[0.4 * math.sin(2 * math.pi * (1.0 + 0.3 * i) * tk + i) + 0.05 * rng.standard_normal() for i in range(m)]
          for tk in t]
    levels = rng.uniform(-1.5, 1.5, size=(samples // 300 + 1, m))
    rs = [[float(levels[k // 300][i]) for i in range(m)] for k in range(samples)]
    return ys, rs


# ----------------------------------------------------------------------------------------
# Building and loading the generated code.

def write(design, folder):
    folder.mkdir(parents=True, exist_ok=True)
    files = render(lower(design))
    for file_name, text in files.items():
        (folder / file_name).write_text(text)
    return {file_name.rsplit(".", 1)[1]: folder / file_name for file_name in files}


class CController:
    """The generated MIMO C in a shared library (with a sizeof probe), via ctypes; the state as a ctypes
    Structure laid out from the CodegenSpec's state fields."""

    def __init__(self, design: MimoDesign, folder, start=None):
        paths = write(design, folder)
        name, m = design.name, design.num_outputs
        probe = folder / "probe.c"
        probe.write_text(f'#include <stddef.h>\n#include "{name}.h"\nsize_t probe_state_size(void);\n'
                         f"size_t probe_state_size(void) {{ return sizeof({name}_state_t); }}\n")
        library = folder / f"lib{name}.so"
        subprocess.run([GCC, *LIBRARY_FLAGS, "-o", str(library), str(paths["c"]), str(probe)],
                       check=True, capture_output=True, text=True)
        self.lib = ctypes.CDLL(str(library))
        self.real = ctypes.c_double if design.precision == "double" else ctypes.c_float
        self.vector = self.real * m
        self.spec = lower(design)
        fields = [(f.name, self.real * f.columns * f.length if f.kind == "real" else ctypes.c_uint32)
                  for f in self.spec.state_fields]
        self.State = type("State", (ctypes.Structure,), {"_fields_": fields})
        self.lib.probe_state_size.restype = ctypes.c_size_t
        pointer = ctypes.POINTER(self.real)
        self.init = getattr(self.lib, f"{name}_init")
        self.init.argtypes = [ctypes.c_void_p]
        self._init_at = getattr(self.lib, f"{name}_init_at")
        self._init_at.argtypes = [ctypes.c_void_p, pointer, pointer]
        self._step = getattr(self.lib, f"{name}_step")
        self._step.argtypes = [ctypes.c_void_p, pointer, pointer, pointer]
        self._step.restype = None
        self.state = self.State()
        if start is None:
            self.init(ctypes.byref(self.state))
        else:
            self.init_at(*start)

    def init_at(self, y0, u0) -> None:
        self._init_at(ctypes.byref(self.state), self.vector(*y0), self.vector(*u0))

    def step(self, y, r) -> list[float]:
        u = self.vector()
        self._step(ctypes.byref(self.state), self.vector(*y), self.vector(*r), u)
        return list(u)

    def state_values(self) -> list[float]:
        values = []
        for f in self.spec.state_fields:
            field = getattr(self.state, f.name)
            values += [field] if f.kind == "index" else [v for row in field for v in row]
        return values


def python_controller(design, folder, start=None):
    controller = load_python(write(design, folder)["py"]).Controller()
    if start is not None:
        controller.reset(*start)
    return controller


def python_state(controller) -> list[float]:
    return [*controller._zhat, *(v for row in controller._u_history for v in row),
            *(v for row in controller._w_history for v in row), controller._head]


def run(controller, ys, rs) -> list[list[float]]:
    return [controller.step(y, r) for y, r in zip(ys, rs)]


def as_float(rows) -> list[list[float]]:
    return [[float(v) for v in row] for row in rows]


# ----------------------------------------------------------------------------------------
# Numbers: C, Python and the independent implementation.

@needs_gcc
@pytest.mark.parametrize("which", sorted(DESIGNS))
def test_double_c_and_python_equal_the_mimo_law_exactly(tmp_path, which):
    design = DESIGNS[which]
    ys, rs = drive_signals(design.num_outputs)
    expected = mimo_law(design, ys, rs)
    c_output = run(CController(design, tmp_path / "c"), ys, rs)
    python_output = run(python_controller(design, tmp_path / "py"), ys, rs)
    assert max(abs(v) for u in expected for v in u) > 1.0                   # the run does something
    assert c_output == expected
    assert python_output == expected
    # w as the law prints it: the regrouping moves roundings only
    printed = mimo_law(design, ys, rs, regrouped=False)
    scale = max(abs(v) for u in printed for v in u)
    assert max(abs(a - b) for u, p in zip(c_output, printed) for a, b in zip(u, p)) <= REGROUPING_BOUND * scale


@needs_gcc
@pytest.mark.parametrize("which", ["r12_full", "r213_full"])
def test_float_c_equals_float_arithmetic_and_stays_near_double(tmp_path, which):
    """Without limits (a clipped sample moves the float and double runs apart by more than a rounding: the
    rounding-noise bound holds for the linear law; measured about 4 epsilons, as SISO)."""
    design = dataclasses.replace(DESIGNS[which], precision="float", input_limits=None)
    ys, rs = drive_signals(design.num_outputs, 2000)
    c_output = run(CController(design, tmp_path), ys, rs)
    assert c_output == as_float(mimo_law(design, ys, rs, number=np.float32))     # IEEE single, no FMA
    limited = dataclasses.replace(design, input_limits=DESIGNS[which].input_limits)
    assert run(CController(limited, tmp_path / "limited"), ys, rs) == \
        as_float(mimo_law(limited, ys, rs, number=np.float32))
    in_double = mimo_law(design, ys, rs)
    scale = max(abs(v) for u in in_double for v in u)
    error = max(abs(a - b) for u, p in zip(c_output, in_double) for a, b in zip(u, p))
    assert 0 < error <= FLOAT_BOUND_EPSILONS * FLOAT_EPSILON * scale


@needs_gcc
def test_each_input_is_clipped_to_its_own_limits_and_the_clipped_input_is_stored(tmp_path):
    design = DESIGNS["r12_full"]
    limits = design.input_limits
    ys, rs = drive_signals(2)
    expected = mimo_law(design, ys, rs)
    c_output = run(CController(design, tmp_path / "c"), ys, rs)
    python_output = run(python_controller(design, tmp_path / "py"), ys, rs)
    assert c_output == expected and python_output == expected
    for j, (low, high) in enumerate(limits):
        column = [u[j] for u in c_output]
        assert low <= min(column) and max(column) <= high
        assert sum(v in (low, high) for v in column) > SAMPLES // 20, f"input {j}: the limits are not hit"
    # a controller that stored the unclipped input (and clipped only its output) differs
    assert mimo_law(design, ys, rs, store_unclipped=True) != expected


# ----------------------------------------------------------------------------------------
# Non-finite values: the whole sample is dropped.

@needs_gcc
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e308])
def test_a_non_finite_entry_drops_the_whole_sample(tmp_path, bad):
    """NaN or inf in one entry of y or r, or a finite y so large that w overflows: u receives the last applied
    input vector and the state is left as it was, in C and in Python."""
    design = DESIGNS["r12_full"]
    ys, rs = drive_signals(2, 600)
    ys[0][1] = ys[300][0] = bad           # sample 0: right after init, the last input is 0
    rs[450][1] = math.nan
    dropped = (0, 300, 450)
    expected = mimo_law(design, ys, rs)
    c = CController(design, tmp_path / "c")
    python = python_controller(design, tmp_path / "py")
    for k, (y, r) in enumerate(zip(ys, rs)):
        before_c, before_python = c.state_values(), python_state(python)
        u_c, u_python = c.step(y, r), python.step(y, r)
        assert u_c == u_python == expected[k]
        if k in dropped:
            assert u_c == (expected[k - 1] if k else [0.0, 0.0])
            assert c.state_values() == before_c and python_state(python) == before_python
        assert all(math.isfinite(v) for v in c.state_values() + python_state(python))
    assert expected[300] == expected[299] != expected[301]


@needs_gcc
def test_the_returned_list_is_a_copy_and_u_may_alias_y(tmp_path):
    """Python: changing a returned list (a held one too) changes nothing inside. C: u may be the array y."""
    design = DESIGNS["r22_diagonal"]
    ys, rs = drive_signals(2, 300)
    ys[100] = [math.nan, 0.0]
    expected = mimo_law(design, ys, rs)
    python = python_controller(design, tmp_path / "py")
    c = CController(design, tmp_path / "c")
    for k, (y, r) in enumerate(zip(ys, rs)):
        u = python.step(y, r)
        assert u == expected[k]
        u[0] = 1e9
        buffer = c.vector(*y)
        c._step(ctypes.byref(c.state), buffer, c.vector(*r), buffer)
        assert list(buffer) == expected[k]
    assert expected[100] == expected[99]


# ----------------------------------------------------------------------------------------
# The bumpless start: NAME_init_at(s, y0[m], u0[m]) and Controller.reset(y0, u0).

@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
def test_init_at_starts_c_python_and_the_law_alike(tmp_path, precision):
    """From init_at(y0, u0) the C, the Python and the independent implementation give the same bits (float: the
    float arithmetic's); an entry of u0 beyond its limit is clipped; init is init_at of zeros."""
    design = dataclasses.replace(DESIGNS["r12_full"], precision=precision)
    start = ([0.5, -0.25], [7.5, 0.25])                  # u0[0] above its limit 6
    ys, rs = drive_signals(2, 1500)
    c = CController(design, tmp_path / "c", start)
    assert c.state_values()[3:5] == [6.0, 0.25]           # u_history[0] holds the clipped u0
    c_output = run(c, ys, rs)
    number = float if precision == "double" else np.float32
    expected = as_float(mimo_law(design, ys, rs, number=number, start=start))
    assert c_output == expected
    if precision == "double":
        assert run(python_controller(design, tmp_path / "py", start), ys, rs) == expected
    assert expected[:50] != as_float(mimo_law(design, ys, rs, number=number))[:50]   # the start matters
    # init == init_at(zeros), over a state filled with NaN patterns first; reset() == reset([0, 0], [0, 0])
    states = []
    for zeros in (None, ([0.0, 0.0], [0.0, 0.0])):
        ctypes.memset(ctypes.byref(c.state), 0xFF, ctypes.sizeof(c.state))
        c.init(ctypes.byref(c.state)) if zeros is None else c.init_at(*zeros)
        states.append(c.state_values())
    assert states[0] == states[1] == [0.0] * len(states[0][:-1]) + [0]
    assert all(math.copysign(1.0, v) == 1.0 for v in states[0])
    python = python_controller(design, tmp_path / "py0")
    run(python, ys[:100], rs[:100])
    python.reset()
    after_reset = python_state(python)
    python.reset([0.0, 0.0], [0.0, 0.0])
    assert python_state(python) == after_reset == states[0]


@needs_gcc
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_init_at_takes_a_non_finite_entry_as_zero(tmp_path, bad):
    design = DESIGNS["r12_full"]
    c = CController(design, tmp_path / "c")
    python = python_controller(design, tmp_path / "py")
    for start, same_as in ((([bad, 0.5], [1.0, bad]), ([0.0, 0.5], [1.0, 0.0])),
                           (([0.2, bad], [bad, -1.0]), ([0.2, 0.0], [0.0, -1.0]))):
        c.init_at(*start)
        python.reset(*start)
        bad_c, bad_python = c.state_values(), python_state(python)
        c.init_at(*same_as)
        python.reset(*same_as)
        assert bad_c == c.state_values() == python_state(python) == bad_python
        assert all(math.isfinite(v) for v in bad_c)


@needs_gcc
def test_at_rest_at_the_start_the_input_stays_u0(tmp_path):
    """Started at (y0, u0) and fed y = r = y0 (b_mi = -a_mi,1), every sample returns exactly u0."""
    design = DESIGNS["r213_full"]
    y0, u0 = [0.5, -0.25, 1.5], [-1.25, 2.0, 0.75]            # exact in binary
    samples = 3 * design.tdc_delay_samples + 5
    c = CController(design, tmp_path / "c", (y0, u0))
    python = python_controller(design, tmp_path / "py", (y0, u0))
    assert run(c, [y0] * samples, [y0] * samples) == [u0] * samples
    assert run(python, [y0] * samples, [y0] * samples) == [u0] * samples
    assert python._zhat == c.state_values()[:6] == [0.5, 0.0, -0.25, 1.5, 0.0, 0.0]
    moved = run(CController(design, tmp_path / "zero"), [y0] * samples, [y0] * samples)
    assert max(abs(a - b) for u in moved for a, b in zip(u, u0)) > 0.1


def test_python_checks_the_length_of_its_vectors(tmp_path):
    python = python_controller(DESIGNS["r12_full"], tmp_path)
    with pytest.raises(ValueError, match="y must have 2 entries, got 3"):
        python.step([0.0, 0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="u0 must have 2 entries, got 1"):
        python.reset([0.0, 0.0], [1.0])


# ----------------------------------------------------------------------------------------
# Strict compiles, firmware rules, the API of the contract.

@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
def test_c_compiles_strictly_as_c_and_cxx_and_needs_no_library(tmp_path, precision):
    design = dataclasses.replace(DESIGNS["r213_full"], precision=precision)
    paths = write(design, tmp_path)
    for level in ("-O0", "-O2", "-Os"):
        obj = tmp_path / f"c{level}.o"
        subprocess.run([GCC, *C_FLAGS, level, "-c", str(paths["c"]), "-o", str(obj)],
                       check=True, capture_output=True, text=True)
        if NM is not None:
            assert subprocess.run([NM, "-u", str(obj)], check=True, capture_output=True,
                                  text=True).stdout.split() == []
            symbols = [line.split()[-2:] for line in subprocess.run(
                [NM, "--defined-only", str(obj)], check=True, capture_output=True, text=True).stdout.splitlines()]
            named = [(kind, n) for kind, n in symbols if not n.startswith(".L")]
            assert {kind for kind, _ in named} <= {"T", "t"}, named
            assert sorted(n for kind, n in named if kind == "T") == ["arm_init", "arm_init_at", "arm_step"]
    if GXX is None:
        pytest.skip("g++ not installed: the C++ builds were not tried")
    subprocess.run([GXX, *CXX_FLAGS, "-O2", "-c", str(paths["c"]), "-o", str(tmp_path / "cxx.o")],
                   check=True, capture_output=True, text=True)
    user = tmp_path / "user.cpp"
    user.write_text('#include "arm.h"\nint main() { arm_state_t s; const arm_real_t y[ARM_NUM_OUTPUTS] = {0, 0, 0};\n'
                    "arm_real_t u[ARM_NUM_OUTPUTS]; arm_init_at(&s, y, y); arm_step(&s, y, y, u);\n"
                    "return u[0] == 0 && u[2] == 0 ? 0 : 1; }\n")
    subprocess.run([GXX, "-std=c++11", "-Wall", "-Wextra", "-Werror", "-Wno-float-equal", str(user),
                    str(tmp_path / "c-O2.o"), "-I", str(tmp_path), "-o", str(tmp_path / "user")],
                   check=True, capture_output=True, text=True)
    assert subprocess.run([str(tmp_path / "user")]).returncode == 0


def test_the_api_of_the_contract_and_the_firmware_rules():
    design = dataclasses.replace(DESIGNS["r12_full"], precision="float")
    files = render(lower(design))
    c_source, header = files["arm.c"], files["arm.h"]
    assert "#define ARM_NUM_OUTPUTS 2u" in header
    prototypes = " ".join(header.split())        # a prototype may be laid out on several lines
    assert ("void arm_step(arm_state_t *s, const arm_real_t y[ARM_NUM_OUTPUTS], const arm_real_t r[ARM_NUM_OUTPUTS],"
            " arm_real_t u[ARM_NUM_OUTPUTS]);") in prototypes
    assert "void arm_init(arm_state_t *s);" in prototypes
    assert ("void arm_init_at(arm_state_t *s, const arm_real_t y0[ARM_NUM_OUTPUTS], "
            "const arm_real_t u0[ARM_NUM_OUTPUTS]);") in prototypes
    # one ring buffer per delayed vector
    assert "arm_real_t u_history[ARM_HISTORY_LENGTH][ARM_NUM_OUTPUTS];" in header
    assert "arm_real_t w_history[ARM_HISTORY_LENGTH][ARM_NUM_OUTPUTS];" in header
    for text in (c_source, header):
        assert "//" not in text and "#include <math.h>" not in text
        assert not re.search(r"\b(malloc|free|printf|puts|FILE)\b", text)
    without_comments = re.sub(r"/\*.*?\*/", "", c_source + header, flags=re.S)
    literals = re.findall(r"(?<![\w.])(\d+\.\d*(?:e[+-]?\d+)?f?|\d+e[+-]?\d+f?)", without_comments)
    assert literals and all(lit.endswith("f") for lit in literals), literals
    assert all(m.startswith("ARM_") for m in re.findall(r"#define (\w+)", c_source + header))
    # B_hat^-1 is folded: its entries are literals, and nothing divides
    inverse = design.b_hat_inverse
    for j in range(2):
        for i in range(2):
            literal = re.search(rf"#define ARM_INV_B_HAT_{j + 1}_{i + 1} \(?([-0-9.e]+)f\)?", c_source).group(1)
            assert np.float32(float(literal)) == np.float32(inverse[j][i])
    assert "/" not in re.sub(r"/\*.*?\*/", "", c_source, flags=re.S).replace('#include "arm.h"', "")
    # the design's numbers, in the header's comment
    assert "TDC: B_hat = [[2.0, 0.6], [-0.4, 3.0]]" in header and "input limits: [-6.0, 6.0] [-5.0, 5.0]" in header
    assert "y[1], r[1]: output q2; u[1]: input tau2" in header


def test_python_uses_only_the_standard_library():
    tree = ast.parse(render(lower(DESIGNS["r213_full"]))["arm.py"])
    imported = {alias.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, (ast.Import, ast.ImportFrom))
                for alias in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module)])}
    assert imported == {"math"}


def test_a_diagonal_b_hat_multiplies_by_no_zero_and_needs_no_local():
    """A 0 entry of B_hat or B_hat^-1 multiplies nothing: with a diagonal B_hat each input is its output's SISO
    law (delta_i inlined, as m = 1 prints it)."""
    step = "\n".join(s.text for s in lower(DESIGNS["r22_diagonal"]).code["c"].step)
    assert "INV_B_HAT_1_2" not in step and "ALPHA_B_HAT_2 " not in step.replace("Y2_ALPHA_B_HAT_2", "")
    assert "delta" not in step
    assert "delta_1" in "\n".join(s.text for s in lower(DESIGNS["r12_full"]).code["c"].step)


# ----------------------------------------------------------------------------------------
# Operation counts and the size of the state.

def test_operation_counts_grow_as_the_law_says():
    """Decoupled channels (a diagonal B_hat) cost exactly their SISO laws together; a full B_hat adds, per pair
    i != j, one multiplication and one addition in u_j and one multiplication and two additions (the
    subtraction u_j - u_j,k-ds_i and its sum) in w_i."""
    def siso(c: Channel, limits):
        design = paper_design(relative_degree=c.relative_degree, reference_coefficients=c.reference_coefficients,
                              reference_gain=c.reference_gain, tdo_gains=c.tdo_gains, alpha=c.alpha,
                              tdo_delay_samples=c.tdo_delay_samples, b_hat=2.0, tdc_delay_samples=3,
                              input_limits=limits)
        return operation_counts(lower(design))
    for which in DESIGNS:
        design = DESIGNS[which]
        m = design.num_outputs
        limits = design.input_limits or [None] * m
        parts = [siso(c, limits[i]) for i, c in enumerate(design.channels)]
        diagonal = dataclasses.replace(design, b_hat=tuple(tuple(v if i == j else 0.0 for j, v in enumerate(row))
                                                            for i, row in enumerate(design.b_hat)),
                                       b_hat_inverse=tuple(tuple(1.0 / row[i] if i == j else 0.0 for j in range(m))
                                                           for i, row in enumerate(design.b_hat)))
        decoupled = operation_counts(lower(diagonal))
        full = operation_counts(lower(design))
        for key in decoupled:
            assert decoupled[key] == sum(p[key] for p in parts), key
        off_diagonal = sum(v != 0 for i, row in enumerate(design.b_hat) for j, v in enumerate(row) if i != j)
        assert full["multiplications"] - decoupled["multiplications"] == 2 * off_diagonal
        assert full["additions"] - decoupled["additions"] == 3 * off_diagonal
        assert full["divisions"] == 0 and full["finiteness_checks"] == 2 * m + sum(
            c.relative_degree for c in design.channels)


@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("which", sorted(DESIGNS))
def test_state_bytes_is_sizeof_the_struct(tmp_path, precision, which):
    design = dataclasses.replace(DESIGNS[which], precision=precision)
    c = CController(design, tmp_path)
    assert state_bytes(c.spec) == c.lib.probe_state_size() == ctypes.sizeof(c.State)


# ----------------------------------------------------------------------------------------
# One lowering: SISO is its m = 1 case.

@pytest.mark.parametrize("limits", [None, (-2.0, 3.0)])
def test_the_siso_constants_are_those_the_design_stage_checks(limits):
    """The lowering's coefficients of a SISO design are design.code_constants (which the design stage checks
    for representability), by name, meaning and value, in the same order."""
    design = paper_design(input_limits=limits)
    law = law_of(design)
    folded = [(name, meaning, value) for name, meaning, value, _ in code_constants(design) if name != "SAMPLE_TIME"]
    assert _constants(law, Names(law)) == folded


@pytest.mark.parametrize("plant_name", ["two_link_arm", "quadruple_tank"])
def test_the_mimo_constants_are_those_the_design_stage_checks(plant_name):
    """The lowering's coefficients of a MIMO design are mimo_code_constants (which the design stage checks for
    representability and the design report lists), by name, meaning and value, in the same order: the products
    alpha_i B_hat_i,j included, the zero entries of B_hat and B_hat^-1 left out."""
    plant, analysis = load_and_analyze(PLANTS / f"{plant_name}.yaml")
    design = generate(plant, analysis).design
    law = law_of(design)
    folded = [(name, meaning, value) for name, meaning, value, _ in mimo_code_constants(plant, design)
              if name != "SAMPLE_TIME"]
    assert _constants(law, Names(law)) == folded
    assert any("ALPHA_B_HAT" in name for name, _, _ in folded)


def test_lower_refuses_what_it_cannot_generate():
    design = DESIGNS["r12_full"]
    with pytest.raises(ValueError, match="not the inverse of b_hat"):
        lower(dataclasses.replace(design, b_hat_inverse=((0.5, 0.0), (0.0, 1 / 3))))
    with pytest.raises(ValueError, match="must be 2 x 2"):
        lower(dataclasses.replace(design, b_hat=((2.0, 0.6),)))
    with pytest.raises(ValueError, match="one \\[min, max\\] per input"):
        lower(dataclasses.replace(design, input_limits=((-1.0, 1.0),)))
    with pytest.raises(ValueError, match="min < max"):
        lower(dataclasses.replace(design, input_limits=((-1.0, 1.0), (2.0, 1.0))))
    with pytest.raises(ValueError, match="output q2: relative degree 2 does not match 1 reference coefficients"):
        lower(dataclasses.replace(design, channels=(design.channels[0], dataclasses.replace(
            design.channels[1], reference_coefficients=(-1.0,)))))
    with pytest.raises(ValueError, match="at least one sample"):
        lower(dataclasses.replace(design, channels=(design.channels[0], dataclasses.replace(
            design.channels[1], tdo_delay_samples=0))))
    with pytest.raises(ValueError, match="finite"):
        lower(dataclasses.replace(design, b_hat=((2.0, math.inf), (-0.4, 3.0))))


# ----------------------------------------------------------------------------------------
# generate for a MIMO plant file: the real design (make_mimo_design), summary.json, the CLI.

@pytest.fixture(scope="module")
def arm_generation():
    plant, analysis = load_and_analyze(PLANTS / "two_link_arm.yaml")
    return generate(plant, analysis, force=True)


def test_summary_json_of_a_mimo_plant(arm_generation):
    """relative_degree a list, the checks of mimo_checks_json, the counts and size of the generated step, and the
    start: h_i(x0) per output and an input vector that holds x0 at rest (f(x0) + sum_j g_j(x0) u_j = 0, evaluated
    here with SymPy)."""
    plant, design = arm_generation.plant, arm_generation.design
    summary = json.loads(arm_generation.files["summary.json"])
    assert summary["relative_degree"] == [c.relative_degree for c in design.channels] == [2, 2]
    assert summary["checks"] == rounded(json.loads(json.dumps(mimo_checks_json(design))))   # to FIGURE_DIGITS
    spec = lower(design, plant.sha256)
    assert summary["operations_per_step"] == operation_counts(spec) and summary["state_bytes"] == state_bytes(spec)
    assert summary["files"] == ["two_link_arm.c", "two_link_arm.h", "two_link_arm.py"]
    at_x0 = {**plant.parameters, **plant.operating_point}
    assert summary["start"]["output"] == rounded([float(h.subs(at_x0)) for h in plant.h])
    u0 = summary["start"]["input"]
    residual = [float((f + sum(g[k] * u for g, u in zip(plant.g_columns, u0))).subs(at_x0))
                for k, f in enumerate(plant.f)]
    assert max(abs(v) for v in residual) < 1e-9 * max(1.0, max(abs(u) for u in u0))
    assert "two_link_arm_init_at(&state, y, u0)" in arm_generation.start_note


@needs_gcc
def test_the_arms_generated_code_equals_the_mimo_law_of_its_design(arm_generation, tmp_path):
    """The checked-in plant's own design (make_mimo_design): C and Python from `generate` against the law here."""
    design = arm_generation.design
    folder = tmp_path / "arm"
    folder.mkdir()
    for name, text in arm_generation.files.items():
        (folder / name).write_text(text)
    ys, rs = drive_signals(2, 2000, seed=3)
    start = (ys[0], [3.0, -1.0])
    expected = mimo_law(design, ys, rs, start=start)
    python = load_python(folder / "two_link_arm.py").Controller()
    python.reset(*start)
    assert run(python, ys, rs) == expected
    assert run(CController(design, tmp_path / "c", start), ys, rs) == expected
    assert any(u[j] in design.input_limits[j] for u in expected for j in range(2))     # the limits are hit


def test_generate_cli_for_a_mimo_plant_and_the_refused_unicycle(tmp_path, capsys):
    assert main(["generate", str(PLANTS / "two_link_arm.yaml"), "-o", str(tmp_path / "arm")]) == 0
    text = capsys.readouterr().out
    assert "generated summary.json, two_link_arm.c, two_link_arm.h, two_link_arm.py" in text
    assert "the paper counts sum (3r_i+2) = 16 and sum (2r_i+3) = 14" in text
    # the singular decoupling matrix: exit 2, one line with the file, line and key, no traceback, nothing written
    assert main(["generate", str(PLANTS / "unicycle.yaml"), "-o", str(tmp_path / "unicycle")]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "Traceback" not in captured.err
    assert re.fullmatch(r"iol-gen: error: \S*unicycle\.yaml:\d+: h: the decoupling matrix b\(x\) is singular .*\n",
                        captured.err)
    assert not (tmp_path / "unicycle").exists()


# ----------------------------------------------------------------------------------------
# Under AddressSanitizer and UndefinedBehaviorSanitizer (and valgrind): hostile vectors, as tests/test_sanitizers.py
# does for one input.

SANITIZER_SAMPLES = 60_000
# test_sanitizers' driver with vectors: per sample MACRO_NUM_OUTPUTS y then as many r from argv[1], u to argv[2]
MIMO_DRIVER = DRIVER
for single, vector in (
        ("/* Test driver: (y, r) pairs of NAME_real_t", "/* Test driver: MACRO_NUM_OUTPUTS y, then as many r, of NAME_real_t"),
        ("#define CHUNK 4096u\n", "#define CHUNK 4096u\n#define M MACRO_NUM_OUTPUTS\n"),
        ("in[2u * CHUNK]", "in[2u * M * CHUNK]"), ("out[CHUNK]", "out[M * CHUNK]"),
        ("fread(in, 2u * sizeof in[0], CHUNK", "fread(in, 2u * M * sizeof in[0], CHUNK"),
        ("out[i] = NAME_step(state, in[2u * i], in[2u * i + 1u]);",
         "NAME_step(state, &in[2u * M * i], &in[2u * M * i + M], &out[M * i]);"),
        ("fwrite(out, sizeof out[0], pairs", "fwrite(out, M * sizeof out[0], pairs")):
    assert MIMO_DRIVER.count(single) == 1, single
    MIMO_DRIVER = MIMO_DRIVER.replace(single, vector)


def hostile_vectors(samples: int, precision: str, m: int, seed: int):
    """(y, r), each (samples, m): test_sanitizers' hostile sequence for every output, each with its own seed."""
    pairs = [hostile_sequence(samples, precision, seed=seed + i) for i in range(m)]
    return np.column_stack([y for y, _ in pairs]), np.column_stack([r for _, r in pairs])


def run_driver(command: list, folder, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """test_sanitizers' run (its column_stack of (samples, m) arrays is the driver's y then r per sample)."""
    return run_sanitized(command, folder, y, r).reshape(y.shape)


def build_driver(folder, name: str, flags: list[str]):
    (folder / "main.c").write_text(MIMO_DRIVER.replace("NAME", name).replace("MACRO", name.upper()))
    binary = folder / "driver"
    command = [GCC, *SANITIZER_FLAGS, *flags, f"-I{folder}", str(folder / f"{name}.c"), str(folder / "main.c"),
               "-o", str(binary)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(command)}\n{result.stderr}"
    return binary


def assert_vector_contract(u: np.ndarray, y: np.ndarray, r: np.ndarray, limits) -> None:
    """Every u finite and inside its input's limits; a sample with any non-finite entry of y or r writes the last
    applied input vector, bit for bit."""
    bad = ~np.isfinite(u)
    assert not bad.any(), f"{int(bad.sum())} non-finite inputs"
    for j, (low, high) in enumerate(limits or ()):
        assert u[:, j].min() >= np.asarray(low, u.dtype) and u[:, j].max() <= np.asarray(high, u.dtype)
    dropped = ~(np.isfinite(y).all(axis=1) & np.isfinite(r).all(axis=1))
    previous = np.vstack([np.zeros((1, u.shape[1]), u.dtype), u[:-1]])
    assert np.array_equal(u[dropped].view(np.uint8), previous[dropped].view(np.uint8)), \
        "a sample with a non-finite entry did not write the last applied input"
    assert 0 < dropped.sum() < len(u) and all(np.ptp(u[~dropped][:, j]) > 0 for j in range(u.shape[1]))


@needs_gcc
@pytest.mark.parametrize("case", list(MIMO_CASES.values()), ids=list(MIMO_CASES))
def test_generated_mimo_c_under_sanitizers(case, tmp_path):
    generation = sanitizer_generation(case, tmp_path)
    name, m = generation.plant.name, generation.design.num_outputs
    binary = build_driver(tmp_path, name, SANITIZE)
    y, r = hostile_vectors(SANITIZER_SAMPLES, case.precision, m, seed=len(case.text()))
    u = run_driver([binary], tmp_path, y, r)
    assert_vector_contract(u, y, r, case.input_limits)
    if case.precision == "double":
        controller = load_python(tmp_path / f"{name}.py").Controller()
        reference = np.array([controller.step(a, b) for a, b in zip(y.tolist(), r.tolist())])
        assert np.array_equal(u.view(np.uint64), reference.view(np.uint64))


@pytest.mark.skipif(GCC is None or VALGRIND is None, reason="needs gcc and valgrind (Debian: valgrind)")
def test_generated_mimo_c_under_valgrind(tmp_path):
    case = MIMO_CASES["coupled_pair_float_limits"]
    generation = sanitizer_generation(case, tmp_path)
    binary = build_driver(tmp_path, generation.plant.name, [])
    y, r = hostile_vectors(10_000, case.precision, generation.design.num_outputs, seed=1)
    u = run_driver([VALGRIND, "-q", "--error-exitcode=1", "--track-origins=yes", "--leak-check=full", binary],
                   tmp_path, y, r)
    assert_vector_contract(u, y, r, case.input_limits)


@pytest.mark.parametrize("b_hat", [((1e300, 1e300), (-1e300, 1e300)), ((1e-300, 0.0), (0.0, 1e-300))])
def test_extreme_b_hat_is_lowered(b_hat):
    """B_hat at the ends of the double range lowers: lower's check that B_hat^-1 is B_hat's inverse scales by the
    largest entries (the Frobenius norms over- and underflowed to inf x 0 = nan, and lower refused the design as an
    internal error); a B_hat^-1 that is not the inverse is still refused."""
    channels = [channel("q1", [-3.0], [-60.0], 0.9, 1), channel("q2", [-4.0], [-60.0], 0.9, 1)]
    design = mimo_design(b_hat, channels)
    assert lower(design).num_outputs == 2
    wrong = dataclasses.replace(design, b_hat_inverse=tuple(tuple(2 * v for v in row) for row in design.b_hat_inverse))
    with pytest.raises(ValueError, match="not the inverse"):
        lower(wrong)
