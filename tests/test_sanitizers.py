"""The generated C under AddressSanitizer and UndefinedBehaviorSanitizer (and valgrind's memcheck), fed long
hostile sequences: ordinary values mixed with NaN, infinities, the largest finite numbers and denormals, in y
and in r. No sanitizer report, every returned input finite (and inside input_limits), a dropped sample returns
the last input, and the double build equal to the generated Python bit for bit through all of it."""
from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from toolchain.analysis import analyze
from toolchain.pipeline import generate
from toolchain.spec import parse_plant

GCC = shutil.which("gcc")
VALGRIND = shutil.which("valgrind")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed (Debian: gcc, with libasan and libubsan)")

# gcc's -fsanitize=undefined leaves out float-cast-overflow and float-divide-by-zero; the generated code
# has neither a float-to-integer conversion nor a division, so both must stay silent too.
SANITIZE = ["-fsanitize=address,undefined,float-cast-overflow,float-divide-by-zero", "-fno-sanitize-recover=all"]
FLAGS = ["-std=c99", "-g", "-O1", "-ffp-contract=off", "-fno-omit-frame-pointer", "-Wall", "-Wextra", "-Werror"]
SANITIZER_ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:halt_on_error=1:detect_stack_use_after_return=1",
                 "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1"}
SAMPLES = 200_000
PYTHON_SAMPLES = SAMPLES        # all of them compared with the generated Python (pure Python: about 0.5 s)
VALGRIND_SAMPLES = 20_000
BLOCK = 1000                     # the sequence is made of blocks of this many samples, each of one kind

DRIVER = r"""
/* Test driver: (y, r) pairs of NAME_real_t from argv[1], u to argv[2]; the state on the heap, filled
 * with 0xFF bytes (NaN patterns) before NAME_init, so ASan sees its bounds and init must clear it all. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "NAME.h"

#define CHUNK 4096u

int main(int argc, char **argv)
{
    static NAME_real_t in[2u * CHUNK];
    static NAME_real_t out[CHUNK];
    NAME_state_t *state;
    FILE *source;
    FILE *sink;
    size_t pairs;
    size_t i;
    if (argc != 3) { return 2; }
    source = fopen(argv[1], "rb");
    sink = fopen(argv[2], "wb");
    state = (NAME_state_t *)malloc(sizeof *state);
    if (source == NULL || sink == NULL || state == NULL) { return 2; }
    memset(state, 0xFF, sizeof *state);
    NAME_init(state);
    while ((pairs = fread(in, 2u * sizeof in[0], CHUNK, source)) > 0u) {
        for (i = 0u; i < pairs; ++i) { out[i] = NAME_step(state, in[2u * i], in[2u * i + 1u]); }
        if (fwrite(out, sizeof out[0], pairs, sink) != pairs) { return 3; }
    }
    free(state);
    if (fclose(source) != 0 || fclose(sink) != 0) { return 3; }
    return 0;
}
"""

THIRD_ORDER = (Path(__file__).resolve().parent.parent / "plants" / "third_order.yaml").read_text()
FIRST_ORDER = """\
name: first_order
states: [x1]
inputs: [u]
outputs: [y]
f: [-x1]
g: [1]
h: [x1]
design:
  sample_time: 0.001
  reference_model: {coefficients: [-4]}
  tdc: {b_hat: 1, delay: 0.003}
  tdo: {gains: [-200], alpha: 0.9, delay: 0.001}
"""
CHAIN_3 = """\
name: chain3
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
f: [x2, x3, -x1 - x2*x3]
g: [0, 0, 2]
h: [x1]
design:
  sample_time: 0.001
  reference_model: {poles: [-2, "-3+1j", "-3-1j"]}
  tdc: {b_hat: 2, delay: 0.002}
  tdo: {poles: [-60, -70, -80], alpha: 1.0, delay: 0.005}
"""


@dataclass(frozen=True)
class Case:
    """One generated controller: plant text, and the design keys changed for it."""
    plant: str
    precision: str
    input_limits: tuple[float, float] | tuple[tuple[float, float], ...] | None = None   # MIMO: a pair per input
    delays: tuple[float, float] | None = None        # (tdc, tdo) [s]

    def text(self) -> str:
        text = re.sub(r"(?m)^ +precision: .*\n", "", self.plant)
        lines = [f"  precision: {self.precision}"]
        if self.input_limits is not None and isinstance(self.input_limits[0], tuple):     # MIMO: a pair per input
            lines.append(f"  input_limits: [{', '.join(f'[{low!r}, {high!r}]' for low, high in self.input_limits)}]")
        elif self.input_limits is not None:
            lines.append(f"  input_limits: [{self.input_limits[0]!r}, {self.input_limits[1]!r}]")
        text = text.replace("design:\n", "design:\n" + "\n".join(lines) + "\n", 1)
        if self.delays is not None:
            text = text.replace("delay: 0.01\n", f"delay: {self.delays[0]!r}\n", 1)
            text = text.replace("delay: 0.001\n", f"delay: {self.delays[1]!r}\n", 1)
        return text


CASES = {
    "third_order_double": Case(THIRD_ORDER, "double"),
    "third_order_float": Case(THIRD_ORDER, "float"),
    "third_order_double_limits": Case(THIRD_ORDER, "double", (-10.0, 10.0)),
    "third_order_float_limits": Case(THIRD_ORDER, "float", (-10.0, 10.0)),
    "third_order_float_wide_limits": Case(THIRD_ORDER, "float", (-3e38, 3e38)),
    "third_order_double_observer_delay_longer": Case(THIRD_ORDER, "double", delays=(0.002, 0.003)),
    "first_order_float": Case(FIRST_ORDER, "float", (-5.0, 5.0)),
    "chain3_double": Case(CHAIN_3, "double"),
}

# MIMO: two coupled double integrators, B_hat = b full, the checks passed (tests/test_mimo_codegen.py runs them under
# the sanitizers)
COUPLED_PAIR = """\
name: coupled_pair
states: [x1, x2, v1, v2]
inputs: [u1, u2]
outputs: [y1, y2]
f: [v1, v2, -x1 - 0.1*v1, -x2 + 0.2*v1]
g: {u1: [0, 0, 2, 0.3], u2: [0, 0, -0.2, 1.5]}
h: [x1, x2]
design:
  sample_time: 0.001
  reference_model: [{poles: [-4, -5]}, {poles: [-3, -3]}]
  tdc: {b_hat: [[2, -0.2], [0.3, 1.5]], delay: 0.001}
  tdo: [{poles: [-400, -400], alpha: 0.5, delay: 0.005}, {poles: [-300, -300], alpha: 0.6, delay: 0.004}]
"""
MIMO_CASES = {
    "coupled_pair_double": Case(COUPLED_PAIR, "double"),
    "coupled_pair_float_limits": Case(COUPLED_PAIR, "float", ((-10.0, 10.0), (-8.0, 8.0))),
}


def generated(case: Case, folder: Path):
    """Generate the controller of `case` into `folder` (force: the design checks are not the subject)."""
    plant_file = folder / "plant.yaml"
    plant_file.write_text(case.text())
    plant = parse_plant(plant_file.read_text(), str(plant_file))
    assert plant.design.precision == case.precision and plant.design.input_limits == case.input_limits
    generation = generate(plant, analyze(plant), force=True)
    for name, text in generation.files.items():
        (folder / name).write_text(text)
    return generation


# ----------------------------------------------------------------------------- hostile input

def specials(precision: str) -> np.ndarray:
    info = np.finfo(np.float64 if precision == "double" else np.float32)
    tiny = float(info.smallest_subnormal)
    return np.array([np.nan, -np.nan, np.inf, -np.inf, float(info.max), -float(info.max),
                     1e308 if precision == "double" else 1e38, -1e308 if precision == "double" else -1e38,
                     tiny, -tiny, float(info.tiny) / 3, float(info.tiny), 0.0, -0.0,
                     float(np.sqrt(info.max)), -float(np.sqrt(info.max)), float(np.sqrt(info.tiny))],
                    dtype=info.dtype)


def hostile_sequence(samples: int, precision: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(y, r): blocks of ordinary signals, of ordinary signals sprinkled with specials, of constant or
    alternating huge values, of denormals, and of NaN runs, in a random order."""
    dtype = np.float64 if precision == "double" else np.float32
    rng = np.random.default_rng(seed)
    t = np.arange(samples) * 1e-3
    y = np.sin(2 * np.pi * 0.5 * t) + 0.01 * rng.standard_normal(samples)
    r = np.sign(np.sin(2 * np.pi * 0.1 * t))
    y, r = y.astype(dtype), r.astype(dtype)
    special = specials(precision)
    kinds = rng.choice(["ordinary", "sprinkled", "huge", "alternating", "denormal", "nan"], size=samples // BLOCK,
                       p=[0.3, 0.3, 0.1, 0.1, 0.1, 0.1])
    for block, kind in enumerate(kinds):
        part = slice(block * BLOCK, (block + 1) * BLOCK)
        target = [y, r][rng.integers(2)]
        if kind == "sprinkled":
            for signal in (y, r):
                hit = rng.random(BLOCK) < 0.05
                signal[part][hit] = rng.choice(special, size=int(hit.sum()))
        elif kind == "huge":
            target[part] = rng.choice(special[4:8])
        elif kind == "alternating":
            big = special[4]
            target[part] = np.where(np.arange(BLOCK) % 2 == 0, big, -big)
        elif kind == "denormal":
            y[part] = rng.choice(special[8:12], size=BLOCK)
            r[part] = rng.choice(special[8:12], size=BLOCK)
        elif kind == "nan":
            target[part] = np.nan
    return y, r


# ----------------------------------------------------------------------------- running

def build(folder: Path, name: str, flags: list[str]) -> Path:
    (folder / "main.c").write_text(DRIVER.replace("NAME", name))
    binary = folder / "driver"
    command = [GCC, *FLAGS, *flags, f"-I{folder}", str(folder / f"{name}.c"), str(folder / "main.c"), "-o", str(binary)]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(command)}\n{result.stderr}"
    return binary


def run(command: list, folder: Path, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Feed (y, r) to the driver; its u, after checking that it ran clean."""
    source, sink = folder / "in.bin", folder / "out.bin"
    np.column_stack([y, r]).astype(y.dtype).tofile(source)
    result = subprocess.run([*command, str(source), str(sink)], capture_output=True, text=True, timeout=300,
                            env={**os.environ, **SANITIZER_ENV})
    report = result.stderr.strip()
    assert result.returncode == 0 and not report, f"exit {result.returncode}\n{report[-4000:]}"
    return np.fromfile(sink, dtype=y.dtype)


def assert_contract(u: np.ndarray, y: np.ndarray, r: np.ndarray, limits: tuple[float, float] | None) -> None:
    """Every u finite and inside the limits; a sample with a non-finite y or r returns the last input."""
    assert u.shape == y.shape
    bad = ~np.isfinite(u)
    assert not bad.any(), f"{int(bad.sum())} non-finite inputs, the first at sample {int(np.argmax(bad))}"
    if limits is not None:
        assert u.min() >= np.asarray(limits[0], u.dtype) and u.max() <= np.asarray(limits[1], u.dtype)
    dropped = ~(np.isfinite(y) & np.isfinite(r))
    previous = np.concatenate([[0.0], u[:-1]]).astype(u.dtype)
    assert np.array_equal(u[dropped].view(np.uint8), previous[dropped].view(np.uint8)), \
        "a sample with a non-finite y or r did not return the last applied input"
    assert not dropped.all() and np.ptp(u[~dropped]) > 0       # the controller did work in between


def python_inputs(folder: Path, name: str, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    spec = importlib.util.spec_from_file_location(f"sanitized_{name}", folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    controller = module.Controller()
    return np.array([controller.step(a, b) for a, b in zip(y.tolist(), r.tolist())])


@needs_gcc
@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_generated_c_under_sanitizers(case, tmp_path):
    generation = generated(case, tmp_path)
    name = generation.plant.name
    binary = build(tmp_path, name, SANITIZE)
    y, r = hostile_sequence(SAMPLES, case.precision, seed=len(case.text()))
    u = run([binary], tmp_path, y, r)
    assert_contract(u, y, r, case.input_limits)
    if case.precision == "double":
        reference = python_inputs(tmp_path, name, y[:PYTHON_SAMPLES], r[:PYTHON_SAMPLES])
        assert np.array_equal(u[:PYTHON_SAMPLES].view(np.uint64), reference.view(np.uint64)), \
            f"C and Python differ first at sample {int(np.argmax(u[:PYTHON_SAMPLES] != reference))}"


@pytest.mark.skipif(GCC is None or VALGRIND is None, reason="needs gcc and valgrind (Debian: valgrind)")
@pytest.mark.parametrize("precision", ["double", "float"])
def test_generated_c_under_valgrind(precision, tmp_path):
    """memcheck sees what ASan does not: a read of memory that init did not write."""
    case = Case(THIRD_ORDER, precision, (-10.0, 10.0))
    name = generated(case, tmp_path).plant.name
    binary = build(tmp_path, name, [])
    y, r = hostile_sequence(VALGRIND_SAMPLES, precision, seed=1)
    u = run([VALGRIND, "-q", "--error-exitcode=1", "--track-origins=yes", "--leak-check=full", binary], tmp_path, y, r)
    assert_contract(u, y, r, case.input_limits)


def test_hostile_sequence_is_hostile():
    """The input holds what the sanitizer runs claim to have survived: NaN and both infinities in y and in
    r, the largest finite numbers, denormals, and long stretches of ordinary values."""
    for precision in ("double", "float"):
        y, r = hostile_sequence(SAMPLES, precision)
        info = np.finfo(y.dtype)
        for signal in (y, r):
            assert np.isnan(signal).any() and np.isposinf(signal).any() and np.isneginf(signal).any()
            assert (signal == info.max).any() and (signal == -info.max).any()
            assert ((signal != 0) & (np.abs(signal) < info.tiny)).any()
        assert (np.isfinite(y) & np.isfinite(r) & (np.abs(y) < 2)).sum() > SAMPLES // 3


# ----------------------------------------------------------------------------- the harness catches bugs

CANARY = r"""
#include <stdlib.h>
#include <limits.h>
int main(int argc, char **argv)
{
    (void)argv;
    if (argc == 2) { int *a = (int *)calloc(2u, sizeof(int)); int v = (a == NULL) ? 0 : a[argc]; free(a); return v; }
    if (argc == 3) { int big = INT_MAX; return big + argc; }
    return 0;
}
"""


@needs_gcc
@pytest.mark.parametrize("arguments, report", [(["x"], "canary.c:7"), (["x", "y"], "canary.c:8")],
                         ids=["heap_overflow", "signed_overflow"])
def test_the_sanitizers_report(arguments, report, tmp_path):
    """The same flags and environment turn a heap overflow and a signed overflow into a failed run."""
    (tmp_path / "canary.c").write_text(CANARY)
    binary = tmp_path / "canary"
    subprocess.run([GCC, *FLAGS, *SANITIZE, str(tmp_path / "canary.c"), "-o", str(binary)], check=True)
    result = subprocess.run([binary, *arguments], capture_output=True, text=True, env={**os.environ, **SANITIZER_ENV})
    assert result.returncode != 0 and report in result.stderr
