"""Code generation (lower + render): the generated C and Python against an independent
implementation of the discrete law (docs/algorithm.md) written here, strict compiles, determinism,
traceability, template overrides and the template sandbox, operation counts and the size of the state."""
from __future__ import annotations

import ast
import ctypes
import dataclasses
import hashlib
import importlib.util
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolchain.cli import main
from toolchain.design import Design, DesignChecks
from toolchain.errors import PlantError, TemplateError
from toolchain.lower import TARGETS, lower, operation_counts, state_bytes
from toolchain.render import BUILT_IN, built_in_template, render, render_template
from toolchain.spec import load_plant

from conftest import MINIMAL, PLANTS, ROOT

GCC = shutil.which("gcc")
GXX = shutil.which("g++")
NM = shutil.which("nm")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed")

C_FLAGS = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion",
           "-Wdouble-promotion", "-Wfloat-equal", "-Wshadow", "-Wstrict-prototypes",
           "-Wmissing-prototypes", "-Wcast-qual"]
CXX_FLAGS = ["-x", "c++", "-std=c++11", "-Wall", "-Wextra", "-Werror", "-Wconversion",
             "-Wdouble-promotion", "-Wold-style-cast", "-pedantic"]
# Documented in the generated header: no fused multiply-add, or the bits change.
LIBRARY_FLAGS = ["-std=c99", "-O2", "-ffp-contract=off", "-shared", "-fPIC"]

SAMPLES = 5000
FLOAT_EPSILON = 2.0 ** -23
# Float build against the double reference: the float rounding of y, of the constants and of
# every operation, carried through the controller's loop. Bound: 32 float epsilons of the
# largest |u| of the run (measured: about 4).
FLOAT_BOUND_EPSILONS = 32
# The regrouping of (29) (alpha distributed, b_hat factored) against (29) as printed:
# design.md's "about 1e-12 relative in double".
REGROUPING_BOUND = 1e-12


def paper_design(**changes) -> Design:
    """Lee and Chang, Sec. 4: the third-order plant, r = 2 (ERRATA.md: b_m = -a_m1 = 4)."""
    checks = DesignChecks(region={"x1": (-1.0, 1.0), "x2": (-1.0, 1.0), "x3": (-1.0, 1.0)},
                          b_ratio_min=0.25, b_ratio_max=1.0, stable_ratio_interval=(0.05, 1.9),
                          spectral_radius_max=0.999, zero_dynamics="minimum_phase", failures=())
    values = dict(name="third_order", plant_file="plants/third_order.yaml", relative_degree=2,
                  sample_time=0.001, reference_coefficients=(-4.0, -2.0), reference_gain=4.0,
                  b_hat=4.0, tdc_delay_samples=10, tdo_gains=(-100.0, -1000.0), alpha=0.8,
                  tdo_delay_samples=1, input_limits=None, precision="double", checks=checks)
    values.update(changes)
    return Design(**values)


def chain_design(r: int, **changes) -> Design:
    """A relative-degree-r design: reference poles and observer poles all at -2 and -50."""
    reference = np.poly([-2.0] * r)          # s^r + c_1 s^(r-1) + ... + c_r
    observer = np.poly([-50.0] * r)
    values = dict(name=f"chain{r}", relative_degree=r,
                  reference_coefficients=tuple(-float(c) for c in reference[:0:-1]),
                  reference_gain=float(reference[-1]),
                  tdo_gains=tuple(-float(c) for c in observer[1:]))
    values.update(changes)
    return paper_design(**values)


# ----------------------------------------------------------------------------------------
# The independent implementation: ERRATA.md, per sample, with plain lists as full histories.

def errata_controller(design: Design, ys, rs, number=float, regrouped: bool = True,
                      start: tuple[float, float] = (0.0, 0.0)) -> list:
    """u_k for every sample. `number` is float (double) or np.float32 (float arithmetic);
    `regrouped` writes (29) as the generated code does, alpha w + (alpha b_hat)(u - u_ds) + K_r e,
    otherwise as ERRATA prints it. Constants are computed in double and rounded once. `start` =
    (y0, u0): the law at rest there (zhat = (y0, 0, ...), every u before the first sample u0, every
    w 0), u0 clipped to the input limits."""
    r, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    ts = number(design.sample_time)
    a_m = [number(a) for a in design.reference_coefficients]
    b_m, b_hat, alpha = number(design.reference_gain), number(design.b_hat), number(design.alpha)
    inverse_b_hat, alpha_b_hat = number(1.0 / design.b_hat), number(design.alpha * design.b_hat)
    gains = [number(k) for k in design.tdo_gains]
    zero = number(0.0)
    y0, u0 = number(start[0]), number(start[1])
    if design.input_limits is not None:
        u0 = min(max(u0, number(design.input_limits[0])), number(design.input_limits[1]))
    u_past, w_past = [], []                   # every applied sample, oldest first
    zhat = [y0] + [zero] * (r - 1)
    out = []

    def back(history, delay, before=zero):
        return history[-delay] if len(history) >= delay else before

    for y, command in zip(ys, rs):
        last = u_past[-1] if u_past else u0
        if not (math.isfinite(y) and math.isfinite(command)):
            out.append(last)
            continue
        y, command = number(y), number(command)
        e = zhat[0] - y
        total = -back(w_past, d)
        for i in range(r):
            total = total + a_m[i] * zhat[i]
        u = back(u_past, d, u0) + inverse_b_hat * (total + b_m * command)
        unclipped = u
        if design.input_limits is not None:
            u = min(max(u, number(design.input_limits[0])), number(design.input_limits[1]))
        if regrouped:
            w = alpha * back(w_past, ds) + alpha_b_hat * (u - back(u_past, ds, u0)) + gains[-1] * e
        else:
            w = alpha * (back(w_past, ds) - b_hat * back(u_past, ds, u0) + b_hat * u) + gains[-1] * e
        new = [zhat[i] + ts * (zhat[i + 1] + gains[i] * e) for i in range(r - 1)]
        new.append(zhat[r - 1] + ts * w)
        if not all(math.isfinite(v) for v in (unclipped, w, *new)):
            out.append(last)
            continue
        zhat = new
        u_past.append(u)
        w_past.append(w)
        out.append(u)
    return out


def drive_signals(samples: int = SAMPLES, sample_time: float = 0.001):
    """A sine plus linear-congruential noise as y, a unit step at sample 500 as r."""
    seed, ys, rs = 12345, [], []
    for k in range(samples):
        seed = (1103515245 * seed + 12345) % 2 ** 31
        ys.append(0.5 * math.sin(2 * math.pi * 1.3 * k * sample_time) + 0.05 * (seed / 2 ** 30 - 1))
        rs.append(0.0 if k < 500 else 1.0)
    return ys, rs


# ----------------------------------------------------------------------------------------
# Building and loading the generated code.

def generate(design: Design, folder: Path, templates_dir: Path | None = None) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for file_name, text in render(lower(design), templates_dir).items():
        (folder / file_name).write_text(text)
        paths[Path(file_name).suffix] = folder / file_name
    return paths


def load_python(path: Path):
    spec = importlib.util.spec_from_file_location(f"generated_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class CController:
    """The generated C, compiled into a shared library with a sizeof probe, via ctypes."""

    def __init__(self, design: Design, folder: Path, start: tuple[float, float] | None = None):
        paths = generate(design, folder)
        name = design.name
        probe = folder / "probe.c"
        probe.write_text(f'#include <stddef.h>\n#include "{name}.h"\n'
                         f"size_t probe_state_size(void);\n"
                         f"size_t probe_state_size(void) {{ return sizeof({name}_state_t); }}\n")
        library = folder / f"lib{name}.so"
        subprocess.run([GCC, *LIBRARY_FLAGS, "-o", str(library), str(paths[".c"]), str(probe)],
                       check=True, capture_output=True, text=True)
        self.lib = ctypes.CDLL(str(library))
        real = ctypes.c_double if design.precision == "double" else ctypes.c_float
        self.spec = lower(design)
        fields = [(f.name, real * f.length if f.kind == "real" else ctypes.c_uint32)
                  for f in self.spec.state_fields]
        self.State = type("State", (ctypes.Structure,), {"_fields_": fields})
        self.lib.probe_state_size.restype = ctypes.c_size_t
        getattr(self.lib, f"{name}_init").argtypes = [ctypes.c_void_p]
        self.init_at = getattr(self.lib, f"{name}_init_at")
        self.init_at.argtypes = [ctypes.c_void_p, real, real]
        self._step = getattr(self.lib, f"{name}_step")
        self._step.argtypes = [ctypes.c_void_p, real, real]
        self._step.restype = real
        self.state = self.State()
        if start is None:
            getattr(self.lib, f"{name}_init")(ctypes.byref(self.state))
        else:
            self.init_at(ctypes.byref(self.state), *start)

    def step(self, y: float, r: float) -> float:
        return self._step(ctypes.byref(self.state), y, r)

    def state_values(self) -> list[float]:
        return [v for f in self.spec.state_fields if f.kind == "real"
                for v in getattr(self.state, f.name)] + [self.state.head]


def python_state(controller) -> list[float]:
    return [*controller._zhat, *controller._u_history, *controller._w_history, controller._head]


def run(controller, ys, rs) -> list[float]:
    return [controller.step(y, r) for y, r in zip(ys, rs)]


# ----------------------------------------------------------------------------------------
# Strict compiles and the symbols the object needs.

@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
def test_c_compiles_strictly_and_needs_no_library(tmp_path, precision):
    design = paper_design(precision=precision, input_limits=(-10.0, 10.0))
    paths = generate(design, tmp_path)
    for level in ("-O0", "-O2", "-Os"):
        obj = tmp_path / f"c{level}.o"
        subprocess.run([GCC, *C_FLAGS, level, "-c", str(paths[".c"]), "-o", str(obj)],
                       check=True, capture_output=True, text=True)
        if NM is not None:
            undefined = subprocess.run([NM, "-u", str(obj)], check=True, capture_output=True,
                                       text=True).stdout.split()
            assert undefined == [], f"{level}: the object needs {undefined}"
            symbols = [line.split()[-2:] for line in subprocess.run(
                [NM, "--defined-only", str(obj)], check=True, capture_output=True,
                text=True).stdout.splitlines()]
            # named symbols are code only (no globals: no data, bss or read-only data; the
            # compiler's own .LC constant pool is not a variable); two public functions
            named = [(kind, n) for kind, n in symbols if not n.startswith(".L")]
            assert {kind for kind, _ in named} <= {"T", "t"}, named
            assert sorted(n for kind, n in named if kind == "T") == \
                ["third_order_init", "third_order_init_at", "third_order_step"]
    if GXX is None:
        pytest.skip("g++ not installed: the C++ builds were not tried")
    subprocess.run([GXX, *CXX_FLAGS, "-O2", "-c", str(paths[".c"]), "-o",
                    str(tmp_path / "cxx.o")], check=True, capture_output=True, text=True)
    # the header from C++ code: extern "C" linkage against the C object
    user = tmp_path / "user.cpp"
    user.write_text(f'#include "{design.name}.h"\nint main() {{ {design.name}_state_t s; '
                    f"{design.name}_init(&s); return {design.name}_step(&s, 0, 0) > 1 ? 1 : 0; }}\n")
    subprocess.run([GXX, "-std=c++11", "-Wall", "-Wextra", "-Werror", str(user),
                    str(tmp_path / "c-O2.o"), "-I", str(tmp_path), "-o", str(tmp_path / "user")],
                   check=True, capture_output=True, text=True)
    assert subprocess.run([str(tmp_path / "user")]).returncode == 0


def test_c_follows_the_firmware_rules(tmp_path):
    design = paper_design(precision="float", input_limits=(-10.0, 10.0))
    files = render(lower(design))
    c_source, header = files["third_order.c"], files["third_order.h"]
    for text in (c_source, header):
        assert "//" not in text                                     # /* */ comments only
        assert not re.search(r"\b(malloc|free|printf|puts|FILE)\b", text)
        assert "#include <math.h>" not in text
    # every literal in a float build carries the f suffix (no promotion to double)
    without_comments = re.sub(r"/\*.*?\*/", "", c_source + header, flags=re.S)
    literals = re.findall(r"(?<![\w.])(\d+\.\d*(?:e[+-]?\d+)?f?|\d+e[+-]?\d+f?)", without_comments)
    assert literals and all(lit.endswith("f") for lit in literals), literals
    assert "#ifndef THIRD_ORDER_H" in header and 'extern "C"' in header
    prototypes = " ".join(without_comments.split())      # a prototype may be laid out on several lines
    assert "void third_order_init(third_order_state_t *s);" in prototypes
    assert ("void third_order_init_at(third_order_state_t *s, third_order_real_t y0, "
            "third_order_real_t u0);") in prototypes
    assert ("third_order_real_t third_order_step(third_order_state_t *s, third_order_real_t y, "
            "third_order_real_t r);") in prototypes
    # every macro is prefixed
    assert all(m.startswith("THIRD_ORDER_") for m in re.findall(r"#define (\w+)", c_source + header))


def test_python_uses_only_the_standard_library():
    tree = ast.parse(render(lower(paper_design()))["third_order.py"])
    imported = {alias.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, (ast.Import, ast.ImportFrom))
                for alias in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module)])}
    assert imported == {"math"}


# ----------------------------------------------------------------------------------------
# Numbers: C, Python and the independent implementation.

DESIGNS = {
    "paper": paper_design(),                                            # d = 10 > ds = 1
    "r3_observer_delay_longer": chain_design(3, tdc_delay_samples=2, tdo_delay_samples=5),
    "r1_equal_delays": chain_design(1, tdc_delay_samples=3, tdo_delay_samples=3),
}


@needs_gcc
@pytest.mark.parametrize("which", sorted(DESIGNS))
def test_double_c_and_python_equal_the_errata_equations_exactly(tmp_path, which):
    design = DESIGNS[which]
    ys, rs = drive_signals()
    expected = errata_controller(design, ys, rs)
    c_output = run(CController(design, tmp_path), ys, rs)
    python_output = run(load_python(generate(design, tmp_path / "py")[".py"]).Controller(), ys, rs)
    assert max(abs(u) for u in expected) > 1.0                       # the run does something
    assert c_output == expected
    assert python_output == expected
    # (29) as ERRATA prints it: the regrouping moves roundings only
    printed = errata_controller(design, ys, rs, regrouped=False)
    scale = max(abs(u) for u in printed)
    assert max(abs(a - b) for a, b in zip(c_output, printed)) <= REGROUPING_BOUND * scale


@needs_gcc
def test_float_c_equals_float_arithmetic_and_stays_near_double(tmp_path):
    design = paper_design(precision="float")
    ys, rs = drive_signals()
    c_output = run(CController(design, tmp_path), ys, rs)
    in_float = [float(u) for u in errata_controller(design, ys, rs, number=np.float32)]
    assert c_output == in_float                  # IEEE single, no FMA: the same bits
    in_double = errata_controller(design, ys, rs)
    scale = max(abs(u) for u in in_double)
    error = max(abs(a - b) for a, b in zip(c_output, in_double))
    assert 0 < error <= FLOAT_BOUND_EPSILONS * FLOAT_EPSILON * scale


@needs_gcc
def test_saturation_stores_the_clipped_input(tmp_path):
    limits = (-5.0, 5.0)
    design = paper_design(input_limits=limits)
    ys, rs = drive_signals()
    expected = errata_controller(design, ys, rs)
    c_output = run(CController(design, tmp_path), ys, rs)
    python_output = run(load_python(generate(design, tmp_path / "py")[".py"]).Controller(), ys, rs)
    assert all(limits[0] <= u <= limits[1] for u in c_output + python_output)
    assert sum(u in limits for u in c_output) > SAMPLES // 10          # the limits are active
    assert c_output == expected and python_output == expected
    # a controller that stored the unclipped input and clipped only its output differs
    unclipped = [min(max(u, limits[0]), limits[1])
                 for u in errata_controller(paper_design(), ys, rs)]
    assert unclipped != expected


# ----------------------------------------------------------------------------------------
# The bumpless start: NAME_init_at(s, y0, u0) and Controller.reset(y0, u0).

STARTS = {"inside the limits": (0.5, 0.3), "u0 above the high limit": (-0.25, 7.5)}


@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
def test_init_with_no_arguments_is_init_at_zero_zero(tmp_path, precision):
    """NAME_init(s) leaves the same fields as NAME_init_at(s, 0, 0) (every one +0.0, the ring index 0),
    over a state filled with NaN patterns first; reset() the same lists as reset(0.0, 0.0) after a run."""
    design = paper_design(precision=precision, input_limits=(-2.0, 3.0))
    c = CController(design, tmp_path)
    name = design.name
    states = []
    for start in (None, (0.0, 0.0)):
        state = c.State()
        ctypes.memset(ctypes.byref(state), 0xFF, ctypes.sizeof(state))
        if start is None:
            getattr(c.lib, f"{name}_init")(ctypes.byref(state))
        else:
            c.init_at(ctypes.byref(state), *start)
        c.state = state
        states.append(c.state_values())
    assert states[0] == states[1] == [0.0] * (2 + 2 * 10) + [0]
    assert all(math.copysign(1.0, v) == 1.0 for v in states[0])          # +0.0, not -0.0
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    run(python, *drive_signals(100))
    python.reset()
    after_reset = python_state(python)
    python.reset(0.0, 0.0)
    assert python_state(python) == after_reset == [0.0] * (2 + 2 * 10) + [0]


@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("which", sorted(STARTS))
def test_init_at_starts_c_python_and_the_errata_equations_alike(tmp_path, precision, which):
    """From init_at(y0, u0) the double C, the Python and the independent implementation give the
    same bits over a run (the float C the float arithmetic's); u0 beyond a limit is clipped."""
    start = STARTS[which]
    design = paper_design(precision=precision, input_limits=(-5.0, 5.0))
    ys, rs = drive_signals(2000)
    c_output = run(CController(design, tmp_path, start), ys, rs)
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    python.reset(*start)
    python_output = run(python, ys, rs)
    number = float if precision == "double" else np.float32
    expected = [float(u) for u in errata_controller(design, ys, rs, number=number, start=start)]
    assert c_output == expected
    if precision == "double":
        assert python_output == expected
    # the start matters: from rest at 0 the same signals give other inputs
    assert expected[:50] != [float(u) for u in errata_controller(design, ys, rs, number=number)][:50]


@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
def test_at_rest_at_the_start_the_input_stays_u0(tmp_path, precision):
    """Bumpless: started at (y0, u0) and fed y = r = y0 (b_m = -a_m1: the reference model is at rest
    there), the law returns exactly u0 at every sample and its observer stays at y0."""
    design = paper_design(precision=precision)
    y0, u0 = 0.5, -1.25                      # exact in float: no rounding hides a bump
    c = CController(design, tmp_path, (y0, u0))
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    python.reset(y0, u0)
    samples = 3 * design.tdc_delay_samples + 5          # past every delay line
    assert run(c, [y0] * samples, [y0] * samples) == [u0] * samples
    assert run(python, [y0] * samples, [y0] * samples) == [u0] * samples
    assert list(c.state.zhat) == python._zhat == [y0, 0.0]
    # started at rest at 0 instead, the same signals move the input
    from_zero = run(CController(design, tmp_path / "zero"), [y0] * samples, [y0] * samples)
    assert max(abs(u - u0) for u in from_zero) > 0.1


def test_generate_says_that_firmware_must_start_with_init_at_where_the_output_is_not_zero(tmp_path, capsys):
    """The tank's level is 0.5 m at its operating point: generate's summary.json records the start there
    (the level, and the pump's steady flow 1000 a2 sqrt(2 g h2)) and its text says to start with
    tank_level_init_at; for the paper's plant (output 0 at the operating point) it says nothing."""
    tank = ROOT / "plants" / "tank_level.yaml"
    assert main(["generate", str(tank), "-o", str(tmp_path / "tank")]) == 0
    text = capsys.readouterr().out
    assert "note: the output is 0.5 at the operating point, not 0: firmware must start the controller with " \
           "tank_level_init_at(&state, y, u0)" in text
    start = json.loads((tmp_path / "tank" / "summary.json").read_text())["start"]
    assert start["output"] == 0.5 and start["input"] == pytest.approx(1000 * 1.5e-4 * math.sqrt(2 * 9.81 * 0.5))
    assert main(["generate", str(ROOT / "plants" / "third_order.yaml"), "-o", str(tmp_path / "paper"), "--force"]) == 0
    assert "init_at" not in capsys.readouterr().out
    assert json.loads((tmp_path / "paper" / "summary.json").read_text())["start"] == {"output": 0.0, "input": 0.0}


@needs_gcc
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_init_at_takes_a_non_finite_start_as_zero(tmp_path, bad):
    """A y0 or u0 that is not finite starts from 0 there: the state stays finite, in C and Python."""
    design = paper_design(input_limits=(-5.0, 5.0))
    c = CController(design, tmp_path)
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    for start, same_as in (((bad, 0.3), (0.0, 0.3)), ((0.5, bad), (0.5, 0.0))):
        c.init_at(ctypes.byref(c.state), *start)
        python.reset(*start)
        bad_c, bad_python = c.state_values(), python_state(python)
        c.init_at(ctypes.byref(c.state), *same_as)
        python.reset(*same_as)
        assert bad_c == c.state_values() and bad_python == python_state(python)
        assert all(math.isfinite(v) for v in bad_c)


@needs_gcc
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e308])
def test_non_finite_sample_is_dropped(tmp_path, bad):
    """NaN or inf in y (or r), or a finite y so large that w overflows: the step returns the
    last applied input and the state is left as it was."""
    design = paper_design()
    ys, rs = drive_signals(600)
    ys[0] = ys[300] = bad                    # sample 0: right after init, the last input is 0
    rs[450] = math.nan
    dropped = (0, 300, 450)
    expected = errata_controller(design, ys, rs)
    c = CController(design, tmp_path)
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    for k, (y, r) in enumerate(zip(ys, rs)):
        before_c, before_python = c.state_values(), python_state(python)
        u_c, u_python = c.step(y, r), python.step(y, r)
        assert u_c == u_python == expected[k]
        if k in dropped:
            assert u_c == (expected[k - 1] if k else 0.0)
            assert c.state_values() == before_c
            assert python_state(python) == before_python
        assert all(math.isfinite(v) for v in c.state_values() + python_state(python))


@needs_gcc
def test_overflowing_input_is_dropped_not_clipped(tmp_path):
    """A finite command so large that u_k overflows: dropped, even where clipping would have
    turned the infinity into the limit."""
    design = paper_design(input_limits=(-5.0, 5.0))
    ys, rs = drive_signals(100)
    rs[60] = 1e308                           # b_m r overflows
    expected = errata_controller(design, ys, rs)
    c = CController(design, tmp_path)
    python = load_python(generate(design, tmp_path / "py")[".py"]).Controller()
    for k, (y, r) in enumerate(zip(ys, rs)):
        before = c.state_values()
        assert c.step(y, r) == python.step(y, r) == expected[k]
        if k == 60:
            assert expected[k] == expected[k - 1] and c.state_values() == before


# ----------------------------------------------------------------------------------------
# Rendering.

def test_generating_twice_is_byte_identical():
    for design in (paper_design(), paper_design(precision="float", input_limits=(-1.0, 2.0))):
        first, second = render(lower(design)), render(lower(design))
        assert first == second
        assert sorted(first) == ["third_order.c", "third_order.h", "third_order.py"]


def test_generated_files_name_the_plant_file_and_its_sha256_not_its_path():
    digest = hashlib.sha256(b"plant text").hexdigest()
    design = paper_design(plant_file="/home/someone/plants/third_order.yaml")
    files = render(lower(design, digest))
    for name, text in files.items():
        # the digest on the line below the file name (the lines stay within 100 characters)
        assert re.search(rf"plant file: third_order\.yaml, SHA-256\n[ *]+{digest}\n", text), name
        assert "/home/someone" not in text and "plants/" not in text
        target = "python" if name.endswith(".py") else "c"
        assert f"template:   {target}/controller.{name.split('.')[-1]}.jinja (built in)" in text
        # no timestamp, no tool version: the golden files stay the same on every machine and upgrade
        assert not re.search(r"\b(19|20)\d\d-\d\d-\d\d\b|\bversion\b", text, re.I)
    # the design numbers, and where the discrete law is written down
    header = files["third_order.h"]
    assert "TDC: b_hat = 4.0, L = d Ts, d = 10" in header and "alpha = 0.8" in header
    assert "docs/algorithm.md" in header and "ERRATA" not in header and "shared" not in header
    # a design that was not read from a file says so instead of inventing a hash
    assert "plant file: not read from a file (no SHA-256)" in render(lower(design))["third_order.c"]


def test_a_third_target_is_a_spelling_and_a_template_folder():
    """Every target's templates exist in its folder, their names are unique (the flat --templates
    folder matches by name), and every target has its printed pieces in the CodegenSpec."""
    spec = lower(paper_design())
    names = [name for target in TARGETS for name in target.outputs]
    assert len(names) == len(set(names))
    assert set(spec.code) == {t.name for t in TARGETS}
    for target in TARGETS:
        for file_name in target.outputs:
            assert (BUILT_IN / target.name / file_name).is_file()
        code = spec.code[target.name]
        assert [s.equation for s in code.step] == [s.equation for s in spec.code["c"].step]


def test_template_override_changes_only_that_file(tmp_path):
    spec = lower(paper_design())
    overrides = tmp_path / "ours"
    overrides.mkdir()
    original = (BUILT_IN / "c" / "controller.c.jinja").read_text()
    ours = original.replace('#include "{{ n }}.h"', '#include "{{ n }}.h"\n/* team banner */')
    (overrides / "controller.c.jinja").write_text(ours)
    built_in, overridden = render(spec), render(spec, overrides)
    assert overridden["third_order.h"] == built_in["third_order.h"]
    assert overridden["third_order.py"] == built_in["third_order.py"]
    assert overridden["third_order.c"] != built_in["third_order.c"]
    assert "/* team banner */" in overridden["third_order.c"]
    # the user's template is named by its file name and SHA-256, never by its folder
    digest = hashlib.sha256(ours.encode()).hexdigest()
    assert f"controller.c.jinja (from --templates, SHA-256 {digest})" in overridden["third_order.c"]
    assert str(tmp_path) not in overridden["third_order.c"]
    (overrides / "controler.h.jinja").write_text("misspelt")
    with pytest.raises(PlantError, match="unknown template controler.h.jinja"):
        render(spec, overrides)
    with pytest.raises(PlantError, match="not a folder"):
        render(spec, tmp_path / "missing")


TEMPLATE_FAILURES = {        # template text -> (line, what the message says)
    "syntax": ("ok\n{% for x in %}\n", 2, "syntax error"),
    "undefined": ("{{ spec.name }}\n\n{{ spec.no_such_field }}\n", 3, "undefined: .*no_such_field"),
    "division by zero": ("a\nb\nc\n{{ 1 // (spec.relative_degree - 2) }}\n", 4, "ZeroDivisionError"),
    "type": ("{% for s in code.step %}\n{{ s.text + 1 }}\n{% endfor %}", 2, "TypeError"),
    "recursion": ("{% macro f() %}{{ f() }}{% endmacro %}\n{{ f() }}", 1, "RecursionError"),
    "include": ("\n{% include 'controller.h.jinja' %}", 2, "may not include or import"),
    # escapes from the sandbox: Python internals, the os module, mutating what the template is given
    "mro": ("x\n{{ ''.__class__.__mro__[1].__subclasses__() }}", 2, "sandbox: .*__class__"),
    "globals": ("{{ cycler.__init__.__globals__.os.system('touch pwned') }}", 1, "sandbox: .*__init__"),
    "attr filter": ("{{ spec|attr('__class__') }}", 1, "sandbox: .*__class__"),
    "format": ("{{ '{0.__class__}'.format(spec) }}", 1, "sandbox: .*__class__"),
    "mutation": ("{{ spec.code.clear() }}", 1, "sandbox: .*clear"),
}


@pytest.mark.parametrize("kind", sorted(TEMPLATE_FAILURES))
def test_every_template_failure_names_the_template_and_line(tmp_path, monkeypatch, kind):
    monkeypatch.chdir(tmp_path)                       # where an escape would run `touch pwned`
    text, line, message = TEMPLATE_FAILURES[kind]
    template = tmp_path / "controller.py.jinja"
    template.write_text(text)
    spec = lower(paper_design())
    with pytest.raises(TemplateError, match=message) as caught:
        render(spec, tmp_path)
    assert (caught.value.file, caught.value.line) == (str(template), line)
    assert not (tmp_path / "pwned").exists()
    assert spec.code["c"].step                        # the spec is untouched


def test_unreadable_templates_name_the_template(tmp_path):
    template = tmp_path / "controller.h.jinja"
    template.write_bytes(b"fine\nfine\n\xff\xfe not UTF-8\n")
    with pytest.raises(TemplateError, match="not UTF-8") as caught:
        render(lower(paper_design()), tmp_path)
    assert (caught.value.file, caught.value.line) == (str(template), 3)
    template.unlink()
    template.mkdir()                                  # a folder where a file should be
    with pytest.raises(TemplateError, match="is a folder") as caught:
        render(lower(paper_design()), tmp_path)
    assert caught.value.file == str(template)


def test_the_built_in_templates_render_in_the_same_sandbox():
    """A built-in template that failed would be a bug (an internal error, not the user's)."""
    escape = dataclasses.replace(built_in_template("c", "controller.c.jinja"), text="{{ ''.__class__ }}")
    with pytest.raises(RuntimeError, match="built-in template c/controller.c.jinja .* sandbox"):
        render_template(escape, spec=lower(paper_design()))


# ----------------------------------------------------------------------------------------
# Cost and size.

def count_c_operators(spec) -> tuple[int, int, int]:
    """(additions, multiplications, divisions) in the C text of the step statements."""
    text = " ".join(s.text.split("=", 1)[1] for s in spec.code["c"].step).replace("->", ".")
    return text.count("+") + text.count("-"), text.count("*"), text.count("/")


@pytest.mark.parametrize("r", [2, 3, 4])
def test_operation_counts(r):
    spec = lower(chain_design(r))
    counts = operation_counts(spec)
    # by hand from the equations: e 1 add; (29) 3 mul 3 add; zhat_i (i < r) 2 mul 2 add;
    # zhat_r 1 mul 1 add; (30) r + 2 multiplications and r + 2 additions
    assert (counts["tdo_additions"], counts["tdo_multiplications"]) == (2 * r + 3, 2 * r + 2)
    assert (counts["tdc_additions"], counts["tdc_multiplications"]) == (r + 2, r + 2)
    assert (counts["additions"], counts["multiplications"], counts["divisions"]) == \
        count_c_operators(spec) == (3 * r + 5, 3 * r + 4, 0)
    # the paper, Sec. 3.1: (3r + 2) additions and (2r + 3) multiplications for the observer
    assert (counts["paper_tdo_additions"], counts["paper_tdo_multiplications"]) == \
        (3 * r + 2, 2 * r + 3)
    assert counts["comparisons"] == 0 and counts["finiteness_checks"] == r + 2      # u, w, zhat_next
    clipped = operation_counts(lower(chain_design(r, input_limits=(-1.0, 1.0))))
    assert clipped["comparisons"] == 2 and clipped["additions"] == counts["additions"]


@needs_gcc
@pytest.mark.parametrize("precision", ["double", "float"])
@pytest.mark.parametrize("r, d, ds", [(2, 10, 1), (3, 2, 5), (1, 3, 3)])
def test_state_bytes_is_sizeof_the_struct(tmp_path, precision, r, d, ds):
    design = chain_design(r, tdc_delay_samples=d, tdo_delay_samples=ds, precision=precision)
    controller = CController(design, tmp_path)
    assert controller.lib.probe_state_size() == state_bytes(lower(design))
    assert ctypes.sizeof(controller.State) == state_bytes(lower(design))


def test_ring_buffers_hold_the_longer_delay():
    for d, ds in [(10, 1), (2, 5), (3, 3)]:
        spec = lower(paper_design(tdc_delay_samples=d, tdo_delay_samples=ds))
        assert spec.history_length == max(d, ds)
        lengths = {f.name: f.length for f in spec.state_fields}
        assert lengths == {"zhat": 2, "u_history": max(d, ds), "w_history": max(d, ds), "head": 1}


def test_literals_are_exact_in_their_precision():
    design = paper_design(precision="float", sample_time=0.001, alpha=0.7, b_hat=3.0)
    spec = lower(design)
    c = {k.name: k.literal for k in spec.code["c"].constants}
    python = {k.name: k.literal for k in spec.code["python"].constants}
    assert python["INV_B_HAT"] == repr(1.0 / 3.0)
    # the float literal names the float nearest the double constant
    assert np.float32(c["INV_B_HAT"].rstrip("f")) == np.float32(1.0 / 3.0)
    assert np.float32(c["ALPHA_B_HAT"].rstrip("f")) == np.float32(0.7 * 3.0)
    assert c["K_1"] == "(-100.0f)" and python["A_M1"] == "-4.0"
    double = lower(dataclasses.replace(design, precision="double")).code["c"].constants
    assert {k.name: k.literal for k in double}["INV_B_HAT"] == repr(1.0 / 3.0)


def test_lower_refuses_what_it_cannot_generate():
    for bad in (dict(tdo_delay_samples=0), dict(precision="half"), dict(tdo_gains=(-1.0,)),
                dict(input_limits=(1.0, -1.0)), dict(alpha=math.nan),
                dict(precision="float", sample_time=1e-50)):
        with pytest.raises(ValueError):
            lower(paper_design(**bad))


# ----------------------------------------------------------------------------------------
# Names: the generated module is imported by the plant's name.

@pytest.mark.parametrize("name, kind", [("class", "a Python keyword"), ("lambda", "a Python keyword"),
                                        ("math", "a module of Python.s standard library"), ("random", "a module of Python.s standard library"),
                                        ("json", "a module of Python.s standard library")])
def test_a_plant_named_after_a_keyword_or_standard_module_is_refused(plant_file, name, kind):
    path = plant_file(MINIMAL.replace("name: demo", f"name: {name}"))
    with pytest.raises(PlantError, match=f"'{name}' is {kind}.*could not be imported as {name}") as caught:
        load_plant(path)
    assert (caught.value.file, caught.value.key, caught.value.line) == (str(path), "name", 1)


ACCEPTED_NAMES = sorted({load_plant(p).name for p in PLANTS.glob("*.yaml")} | {"math_plant", "classes", "os2", "match"})


def test_every_accepted_name_imports_as_itself(tmp_path):
    """The plants' names and near misses of refused ones (`match` is a soft keyword, which
    `import match` accepts) import as the module the generator wrote, from a fresh interpreter."""
    for name in ACCEPTED_NAMES:
        generate(paper_design(name=name), tmp_path / name)
    check = ("import importlib, sys\n"
             "for folder, name in zip(sys.argv[1::2], sys.argv[2::2]):\n"
             "    sys.path.insert(0, folder)\n"
             "    module = importlib.import_module(name)\n"
             "    assert module.__file__ == f'{folder}/{name}.py' and module.Controller().step(0.0, 1.0) != 0.0, name\n")
    arguments = [str(a) for name in ACCEPTED_NAMES for a in (tmp_path / name, name)]
    subprocess.run([sys.executable, "-I", "-B", "-c", check, *arguments], check=True, cwd=tmp_path,
                   capture_output=True, text=True)


@pytest.mark.parametrize("kind", ["syntax", "mro"])
def test_a_failing_template_is_exit_2_with_one_line_and_nothing_written(tmp_path, capsys, kind):
    text, line, _ = TEMPLATE_FAILURES[kind]
    templates = tmp_path / "ours"
    templates.mkdir()
    (templates / "controller.py.jinja").write_text(text)
    out = tmp_path / "out"
    code = main(["generate", str(PLANTS / "third_order.yaml"), "-o", str(out), "--force",
                 "--templates", str(templates)])
    error = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert error.startswith(f"iol-gen: error: {templates / 'controller.py.jinja'}:{line}: ")
    assert error.count("\n") == 1 and "Traceback" not in error


def test_a_template_that_is_a_fifo_or_endless_is_refused_without_reading_it(tmp_path):
    """--templates files are read as plant files are: regular files only, at most MAX_TEMPLATE_BYTES."""
    import os
    from toolchain.errors import TemplateError
    from toolchain.render import MAX_TEMPLATE_BYTES, user_template
    fifo = tmp_path / "controller.c.jinja"
    os.mkfifo(fifo)
    with pytest.raises(TemplateError, match="FIFO"):
        user_template(fifo)
    endless = tmp_path / "controller.h.jinja"
    endless.symlink_to("/dev/zero")
    with pytest.raises(TemplateError, match="character device"):
        user_template(endless)
    large = tmp_path / "controller.py.jinja"
    large.write_bytes(b"x" * (MAX_TEMPLATE_BYTES + 1))
    with pytest.raises(TemplateError, match=f"more than {MAX_TEMPLATE_BYTES} bytes"):
        user_template(large)
