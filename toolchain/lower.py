"""Lower a Design to a CodegenSpec: dimensions, folded constants, the printed step (stage 4).

Every number is decided and printed here, once per target language, from one description of the
step (`_step`), so every target performs the same operations in the same order. A target is a
`Spelling` (how its language writes a literal, a local, a state field, the finiteness test ...)
and a template folder (templates/NAME/) listing which templates render to which files: a new
language is a new spelling and a new folder, not new fields here. Render only lays out the
strings. No SymPy past this point.

The step is the discrete algorithm of docs/algorithm.md (equation numbers are the paper's).
Constants are folded at generation time where that saves an operation, and nowhere else (a fold
that saves nothing only moves a rounding):
  u_k = u_{k-d} + INV_B_HAT * (A_M1 zhat_1 - w_{k-d} + ... + A_Mr zhat_r + B_M r_k)
        (30) as printed, with 1/b_hat folded; -w + x is written x - w, which rounds identically;
  w_k = ALPHA w_{k-ds} + ALPHA_B_HAT (u_k - u_{k-ds}) + K_r e_k
        (29) with alpha distributed and b_hat factored: 3 multiplications instead of 4;
  zhat_i,k+1 = zhat_i,k + SAMPLE_TIME (zhat_i+1,k + K_i e_k)
        as printed: folding Ts*K_i would still cost 2 multiplications (Ts multiplies zhat_i+1 too).
"""
from __future__ import annotations

import ast
import math
import os
import struct
import urllib.parse
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Callable, Mapping, Protocol, Sequence

from .design import Design, code_constants

PRECISIONS = {"double": 8, "float": 4}       # sizeof(NAME_real_t) [bytes]
INDEX_BYTES = 4                              # sizeof(uint32_t), the ring index


@dataclass(frozen=True)
class Constant:
    """A named number, in one target's spelling."""
    name: str        # upper case, without the plant prefix: INV_B_HAT
    meaning: str     # what it is, for the comment next to it: "1 / b_hat"
    literal: str     # C in the design's precision: "0.25f", "10u"; Python, repr-exact: "0.25", "10"


@dataclass(frozen=True)
class StateField:
    """One field of the controller state (the C struct, the Python instance)."""
    name: str            # zhat, u_history, w_history, head
    kind: str            # "real" | "index"
    length: int          # number of elements; 1 for a scalar
    length_name: str     # the constant holding the length (RELATIVE_DEGREE), "" for a scalar
    meaning: str


@dataclass(frozen=True)
class FieldCode:
    """A state field in one target's spelling."""
    name: str
    meaning: str
    declaration: str     # C: "third_order_real_t zhat[THIRD_ORDER_RELATIVE_DEGREE];"; "" where none


@dataclass(frozen=True)
class Statement:
    """One statement of the step, in one target's spelling."""
    text: str
    part: str            # "tdo" (observer), "tdc" (control law), "index" (ring slots), "state"
    equation: str        # what it implements, for the comment above it; "" for none


@dataclass(frozen=True)
class TargetCode:
    """Everything a target's templates lay out, printed in its language."""
    public_constants: tuple[Constant, ...]   # dimensions, sample time (the C header's macros)
    constants: tuple[Constant, ...]          # the step's coefficients (the .c file's macros)
    zero: str                                # 0 in the design's precision: "0.0" | "0.0f"
    state_fields: tuple[FieldCode, ...]
    start: tuple[Statement, ...]             # the state at rest at the output y0 with the input u0 held
                                             # (the body of NAME_init_at; of reset in Python)
    slots: tuple[Statement, ...]             # ring slots of the delayed samples
    step: tuple[Statement, ...]              # the arithmetic of one sample, in order
    finite_check: Statement                  # condition: every new value is finite
    commit: tuple[Statement, ...]            # write the new state
    last_input: str                          # expression: the last applied input


@dataclass(frozen=True)
class CodegenSpec:
    """Everything the templates lay out; all of it already printed."""
    name: str                                # plant name, prefix of every C symbol
    macro_prefix: str                        # NAME in upper case, prefix of every C macro
    plant_file: str                          # the plant file's name (no folder), percent-encoded
    plant_sha256: str | None                 # of the plant file's bytes; None: not read from a file
    source: str                              # both, as the generated files print them
    precision: str                           # "double" | "float"
    relative_degree: int                     # r
    tdc_delay_samples: int                   # d = L / Ts
    tdo_delay_samples: int                   # ds = L* / Ts
    history_length: int                      # max(d, ds): entries of each ring buffer
    summary: tuple[str, ...]                 # the design's numbers, one line each, for comments
    state_fields: tuple[StateField, ...]
    result: str                              # variable holding u_k (the same name in every target)
    code: Mapping[str, TargetCode]           # target name ("c", "python") -> its printed pieces


class Spelling(Protocol):
    """How one target language writes the pieces of the step."""

    def integer(self, value: int) -> str: ...                     # an unsigned literal
    def real(self, value: float) -> str: ...                      # a literal in the design's precision
    def constant(self, name: str) -> str: ...                     # a named constant, in the step
    def field(self, name: str) -> str: ...                        # a state field, in the step
    def member(self, name: str) -> str: ...                       # a state field, outside the step
    def let(self, name: str, value: str) -> str: ...              # a new real local
    def assign(self, target: str, value: str) -> str: ...
    def all_finite(self, values: Sequence[str]) -> str: ...       # condition: every value finite
    def select(self, condition: str, then: str, otherwise: str) -> str: ...   # expression
    def clip(self, value: str, low: str, high: str) -> str: ...   # expression
    def slot(self, name: str, delay: str, full: bool) -> str: ...  # head - delay, wrapped (full: delay = N)
    def advance(self) -> str: ...                                 # move the ring index on one slot
    def declaration(self, field: StateField) -> str: ...
    def opaque_zero(self, name: str) -> tuple[str, ...]: ...      # a real local 0 the compiler cannot fold
    def fill(self, field: StateField, value: str) -> str: ...     # every entry of a real field to value
    def last_input(self) -> str: ...                              # expression: the last applied input


class CSpelling:
    """C99: macros and symbols prefixed with the plant name, the state behind `s->`, literals in
    the design's precision, the finiteness test without <math.h>."""

    def __init__(self, design: Design):
        self.prefix = design.name
        self.macro = design.name.upper()
        self.real_type = f"{design.name}_real_t"
        self.precision = design.precision

    def integer(self, value: int) -> str:
        return f"{value}u"

    def real(self, value: float) -> str:
        return _c_literal(value, self.precision)

    def constant(self, name: str) -> str:
        return f"{self.macro}_{name}"

    def field(self, name: str) -> str:
        return f"s->{name}"

    def member(self, name: str) -> str:
        return f"s->{name}"

    def let(self, name: str, value: str) -> str:
        return f"const {self.real_type} {name} = {value};"

    def assign(self, target: str, value: str) -> str:
        return f"{target} = {value};"

    def all_finite(self, values: Sequence[str]) -> str:
        # one test of the sum of (v - v), which is NaN unless every v is finite
        return f"{self.prefix}_is_number({' + '.join(f'({v} - {v})' for v in values)})"

    def select(self, condition: str, then: str, otherwise: str) -> str:
        return f"{condition} ? {then} : {otherwise}"

    def clip(self, value: str, low: str, high: str) -> str:
        return f"({value} < {low}) ? {low} : (({value} > {high}) ? {high} : {value})"

    def slot(self, name: str, delay: str, full: bool) -> str:
        if full:
            return f"const uint32_t {name} = s->head;"
        length = self.constant("HISTORY_LENGTH")
        return f"const uint32_t {name} = (s->head >= {delay}) ? s->head - {delay} : s->head + ({length} - {delay});"

    def advance(self) -> str:
        length = self.constant("HISTORY_LENGTH")
        return f"s->head = (s->head + 1u < {length}) ? s->head + 1u : 0u;"

    def declaration(self, field: StateField) -> str:
        if field.kind == "index":
            return f"uint32_t {field.name};"
        return f"{self.real_type} {field.name}[{self.constant(field.length_name)}];"

    def opaque_zero(self, name: str) -> tuple[str, ...]:
        # read through a volatile: no loop that stores it can become a call to memset
        return (f"volatile {self.real_type} {name}_source = {self.real(0.0)};",
                f"const {self.real_type} {name} = {name}_source;")

    def fill(self, field: StateField, value: str) -> str:
        return (f"for (uint32_t i = 0u; i < {self.constant(field.length_name)}; ++i) "
                f"{{ s->{field.name}[i] = {value}; }}")

    def last_input(self) -> str:
        length = self.constant("HISTORY_LENGTH")
        return f"s->u_history[(s->head == 0u) ? {length} - 1u : s->head - 1u]"


class PythonSpelling:
    """Python 3, standard library only: module constants, the state in locals bound to the
    instance's lists, double arithmetic (repr-exact literals)."""

    def integer(self, value: int) -> str:
        return str(value)

    def real(self, value: float) -> str:
        return repr(float(value))

    def constant(self, name: str) -> str:
        return name

    def field(self, name: str) -> str:
        return name

    def member(self, name: str) -> str:
        return f"self._{name}"

    def let(self, name: str, value: str) -> str:
        return f"{name} = {value}"

    def assign(self, target: str, value: str) -> str:
        return f"{target} = {value}"

    def all_finite(self, values: Sequence[str]) -> str:
        return " and ".join(f"isfinite({v})" for v in values)

    def select(self, condition: str, then: str, otherwise: str) -> str:
        return f"{then} if {condition} else {otherwise}"

    def clip(self, value: str, low: str, high: str) -> str:
        return f"{low} if {value} < {low} else ({high} if {value} > {high} else {value})"

    def slot(self, name: str, delay: str, full: bool) -> str:
        return f"{name} = head - {delay}"          # negative before head: the index wraps the ring

    def advance(self) -> str:
        return "self._head = head + 1 if head + 1 < HISTORY_LENGTH else 0"

    def declaration(self, field: StateField) -> str:
        return ""

    def opaque_zero(self, name: str) -> tuple[str, ...]:
        return (f"{name} = {self.real(0.0)}",)

    def fill(self, field: StateField, value: str) -> str:
        return f"self._{field.name} = [{value}] * {field.length_name}"

    def last_input(self) -> str:
        return "u_history[head - 1]"


@dataclass(frozen=True)
class Target:
    """One output language: its spelling, and its templates (templates/NAME/) with the file each
    renders to (NAME in a file name is the plant name)."""
    name: str
    spelling: Callable[[Design], Spelling]
    outputs: Mapping[str, str]


TARGETS = (
    Target("c", CSpelling, {"controller.h.jinja": "NAME.h", "controller.c.jinja": "NAME.c"}),
    Target("python", lambda design: PythonSpelling(), {"controller.py.jinja": "NAME.py"}),
)


def lower(design: Design, plant_sha256: str | None = None) -> CodegenSpec:
    """The CodegenSpec of a validated design, in every target's spelling.

    `plant_sha256` is the SHA-256 of the plant file the design was read from (PlantSpec.sha256);
    the generated files print it beside the file's name.
    """
    _check(design)
    r = design.relative_degree
    n = max(design.tdc_delay_samples, design.tdo_delay_samples)
    plant_file = printable_file_name(design.plant_file)
    if plant_sha256 is None:
        source = "not read from a file (no SHA-256)"
    else:
        source = f"{plant_file}, SHA-256 {plant_sha256}"
    return CodegenSpec(
        name=design.name, macro_prefix=design.name.upper(),
        plant_file=plant_file, plant_sha256=plant_sha256, source=source,
        precision=design.precision, relative_degree=r,
        tdc_delay_samples=design.tdc_delay_samples, tdo_delay_samples=design.tdo_delay_samples,
        history_length=n, summary=_summary(design), state_fields=_state_fields(r, n), result="u",
        code={target.name: _target_code(design, target.spelling(design)) for target in TARGETS},
    )


def printable_file_name(path: str) -> str:
    """The last part of `path`, percent-encoded (RFC 3986) outside A-Z a-z 0-9 and -._~: plain
    ASCII that no C comment, Python string or JSON text can misread (no quote, backslash,
    star, slash, control character), and that names the original bytes exactly."""
    return urllib.parse.quote(os.fsencode(Path(path).name), safe="")


def operation_counts(spec: CodegenSpec) -> dict[str, int]:
    """Floating-point operations of one step, counted in the Python target's statements (which
    `ast` parses; every target spells the same operations).

    Additions count + and -, comparisons the clipping to input_limits; the finiteness guard
    (in C one subtraction per checked value, their sum and one comparison) is counted apart as
    the number of values it checks. The paper's count for the observer alone (Sec. 3.1) is
    returned beside the observer's own count.
    """
    code = spec.code["python"]
    parts = {"tdo": _count([s.text for s in code.step if s.part == "tdo"]),
             "tdc": _count([s.text for s in code.step if s.part == "tdc"])}
    total = _count([s.text for s in code.step])
    guard = ast.parse(code.finite_check.text, mode="eval")
    r = spec.relative_degree
    return {
        "additions": total["additions"],
        "multiplications": total["multiplications"],
        "divisions": total["divisions"],
        "comparisons": total["comparisons"],
        "negations": total["negations"],
        "tdo_additions": parts["tdo"]["additions"],
        "tdo_multiplications": parts["tdo"]["multiplications"],
        "tdc_additions": parts["tdc"]["additions"],
        "tdc_multiplications": parts["tdc"]["multiplications"],
        "finiteness_checks": sum(isinstance(node, ast.Call) for node in ast.walk(guard)),
        "paper_tdo_additions": 3 * r + 2,
        "paper_tdo_multiplications": 2 * r + 3,
    }


def state_bytes(spec: CodegenSpec) -> int:
    """sizeof(NAME_state_t), for an ABI that aligns float, double and uint32_t to their size."""
    real = PRECISIONS[spec.precision]
    offset = 0
    alignment = 1
    for field in spec.state_fields:
        size = real if field.kind == "real" else INDEX_BYTES
        offset = -(-offset // size) * size + size * field.length
        alignment = max(alignment, size)
    return -(-offset // alignment) * alignment


def _check(design: Design) -> None:
    """Refuse a design the generated code could not implement (the design stage validates)."""
    r = design.relative_degree
    if r < 1 or len(design.reference_coefficients) != r or len(design.tdo_gains) != r:
        raise ValueError(f"{design.name}: relative degree {r} does not match "
                         f"{len(design.reference_coefficients)} reference coefficients "
                         f"and {len(design.tdo_gains)} observer gains")
    if design.tdc_delay_samples < 1 or design.tdo_delay_samples < 1:
        raise ValueError(f"{design.name}: delays must be at least one sample")
    if max(design.tdc_delay_samples, design.tdo_delay_samples) >= 2 ** 32:
        raise ValueError(f"{design.name}: a ring buffer that long does not fit a uint32_t index")
    if design.precision not in PRECISIONS:
        raise ValueError(f"{design.name}: precision must be one of {sorted(PRECISIONS)}")
    if design.b_hat == 0:
        raise ValueError(f"{design.name}: b_hat must not be 0")
    numbers = (design.sample_time, design.b_hat, design.reference_gain, design.alpha,
               *design.reference_coefficients, *design.tdo_gains, *(design.input_limits or ()))
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{design.name}: every design number must be finite")
    if design.input_limits is not None and not design.input_limits[0] < design.input_limits[1]:
        raise ValueError(f"{design.name}: input_limits must be [min, max] with min < max")


def _summary(design: Design) -> tuple[str, ...]:
    limits = "none" if design.input_limits is None else \
        f"[{float(design.input_limits[0])!r}, {float(design.input_limits[1])!r}] " \
        "(the clipped input is stored)"
    return (
        f"relative degree r = {design.relative_degree}, "
        f"sample time Ts = {float(design.sample_time)!r} s",
        f"reference model a_m = {[float(a) for a in design.reference_coefficients]!r}, "
        f"b_m = {float(design.reference_gain)!r}",
        f"TDC: b_hat = {float(design.b_hat)!r}, L = d Ts, d = {design.tdc_delay_samples}",
        f"TDO: K = {[float(k) for k in design.tdo_gains]!r}, alpha = {float(design.alpha)!r}, "
        f"L* = ds Ts, ds = {design.tdo_delay_samples}",
        f"input limits: {limits}",
        f"precision: {design.precision}",
    )


def _target_code(design: Design, say: Spelling) -> TargetCode:
    """The printed pieces of one target."""
    r = design.relative_degree
    d, ds = design.tdc_delay_samples, design.tdo_delay_samples
    n = max(d, ds)
    folded = {name: (meaning, value) for name, meaning, value, _ in code_constants(design)}
    ts_meaning, ts = folded.pop("SAMPLE_TIME")          # public, below; the rest are folded coefficients
    public = (
        Constant("RELATIVE_DEGREE", "r: observer states zhat_1 ... zhat_r", say.integer(r)),
        Constant("TDC_DELAY", "d = L / Ts: delay of the control law [samples]", say.integer(d)),
        Constant("TDO_DELAY", "ds = L* / Ts: delay of the observer [samples]", say.integer(ds)),
        Constant("HISTORY_LENGTH", "max(d, ds): entries of each ring buffer", say.integer(n)),
        Constant("SAMPLE_TIME", ts_meaning, say.real(ts)),
    )
    step, finite, commit = _step(design, say)
    return TargetCode(
        public_constants=public,
        constants=tuple(Constant(name, meaning, say.real(value)) for name, (meaning, value) in folded.items()),
        zero=say.real(0.0),
        state_fields=tuple(FieldCode(f.name, f.meaning, say.declaration(f)) for f in _state_fields(r, n)),
        start=_start(design, say, _state_fields(r, n)),
        slots=_slots(say, d, ds, n),
        step=step,
        finite_check=Statement(finite, "state",
                               "every new value finite, else the sample is dropped (y_k reaches w_k "
                               "through K_r e_k, K_r != 0, and r_k reaches u_k through b_m r_k)"),
        commit=commit,
        last_input=say.last_input(),
    )


def _state_fields(r: int, n: int) -> tuple[StateField, ...]:
    return (
        StateField("zhat", "real", r, "RELATIVE_DEGREE", "observer state zhat_1,k ... zhat_r,k"),
        StateField("u_history", "real", n, "HISTORY_LENGTH", "ring: applied inputs u_{k-1} ... u_{k-N}"),
        StateField("w_history", "real", n, "HISTORY_LENGTH", "ring: observer estimates w_{k-1} ... w_{k-N}"),
        StateField("head", "index", 1, "", "ring slot of u_{k-N}, w_{k-N}; written next"),
    )


def _start(design: Design, say: Spelling, fields: Sequence[StateField]) -> tuple[Statement, ...]:
    """NAME_init_at(s, y0, u0): the law at rest at the output y0 with the input u0 held, so that a
    step with r_k = y0 and y_k = y0 returns u0 and changes nothing. A y0 or u0 that is not finite
    is taken as 0 (the state stays finite, as the step keeps it); u0 is clipped to input_limits
    (the delay line holds inputs that were applied)."""
    zhat, u_history, w_history, head = fields
    k = say.constant
    zero = say.opaque_zero("zero")
    start = [Statement(zero[0], "state", "0 that the compiler cannot fold (C reads it through a volatile, so no "
                                         "loop below becomes a call to memset, which a bare-metal build may not link)")]
    start += [Statement(text, "state", "") for text in zero[1:]]
    finite_u = "u_finite" if design.input_limits is not None else "u_start"
    start += [
        Statement(say.let("y_start", say.select(say.all_finite(["y0"]), "y0", "zero")), "state",
                  "a y0 or u0 that is not finite starts from 0: the state stays finite"),
        Statement(say.let(finite_u, say.select(say.all_finite(["u0"]), "u0", "zero")), "state", ""),
    ]
    if design.input_limits is not None:
        start.append(Statement(say.let("u_start", say.clip(finite_u, k("U_MIN"), k("U_MAX"))), "state",
                               "u0 clipped to input_limits: the delay line holds inputs that were applied"))
    start += [
        Statement(say.fill(zhat, "zero"), "tdo", "observer at rest at y0: zhat_1 = y0, its derivatives "
                                                 "zhat_2 ... zhat_r = 0"),
        Statement(say.assign(f"{say.member(zhat.name)}[0]", "y_start"), "tdo", ""),
        Statement(say.fill(u_history, "u_start"), "tdc", "u_{k-1} ... u_{k-N}: u0 held"),
        Statement(say.fill(w_history, "zero"), "tdo", "w_{k-1} ... w_{k-N}, the estimates of y^(r): 0 at rest"),
        Statement(say.assign(say.member(head.name), say.integer(0)), "index", "ring index to the first slot"),
    ]
    return tuple(start)


def _slots(say: Spelling, d: int, ds: int, n: int) -> tuple[Statement, ...]:
    """Ring slots of the samples d and ds steps back: head - delay, wrapped."""
    def slot(name: str, delay_name: str, delay: int, symbol: str) -> Statement:
        return Statement(say.slot(name, say.constant(delay_name), delay == n), "index",
                         f"ring slot of u_{{k-{symbol}}} and w_{{k-{symbol}}}")
    return (slot("slot_d", "TDC_DELAY", d, "d"), slot("slot_ds", "TDO_DELAY", ds, "ds"))


def _step(design: Design, say: Spelling) -> tuple[tuple[Statement, ...], str, tuple[Statement, ...]]:
    """One sample in one target: the arithmetic, the finiteness condition on its results, and the
    statements that commit them to the state."""
    r = design.relative_degree
    clipped = design.input_limits is not None
    k = say.constant
    zhat = [f"{say.field('zhat')}[{i}]" for i in range(r)]
    u_history, w_history = say.field("u_history"), say.field("w_history")

    law = [f"{k('A_M1')} * {zhat[0]} - {w_history}[slot_d]"]
    law += [f"{k(f'A_M{i + 1}')} * {zhat[i]}" for i in range(1, r)]
    law += [f"{k('B_M')} * r"]
    command = "u_unclipped" if clipped else "u"
    step = [
        Statement(say.let("e", f"{zhat[0]} - y"), "tdo", "e_k = zhat_1,k - y_k"),
        Statement(say.let(command, f"{u_history}[slot_d] + {k('INV_B_HAT')} * ({' + '.join(law)})"), "tdc",
                  "(30) u_k = u_{k-d} + (1/b_hat) (-w_{k-d} + sum_i a_mi zhat_i,k + b_m r_k)"),
    ]
    if clipped:
        step.append(Statement(say.let("u", say.clip(command, k("U_MIN"), k("U_MAX"))), "tdc",
                              "u_k clipped to input_limits: the applied input is what is stored"))
    step.append(Statement(say.let("w", f"{k('ALPHA')} * {w_history}[slot_ds] + {k('ALPHA_B_HAT')} * "
                                       f"(u - {u_history}[slot_ds]) + {k(f'K_{r}')} * e"), "tdo",
                          "(29) w_k = alpha (w_{k-ds} - b_hat u_{k-ds} + b_hat u_k) + K_r e_k, "
                          "as alpha w_{k-ds} + (alpha b_hat) (u_k - u_{k-ds}) + K_r e_k"))
    for i in range(r - 1):
        step.append(Statement(say.let(f"zhat_next_{i + 1}", f"{zhat[i]} + {k('SAMPLE_TIME')} * "
                                                            f"({zhat[i + 1]} + {k(f'K_{i + 1}')} * e)"), "tdo",
                              f"zhat_{i + 1},k+1 = zhat_{i + 1},k + Ts (zhat_{i + 2},k + K_{i + 1} e_k)"))
    step.append(Statement(say.let(f"zhat_next_{r}", f"{zhat[r - 1]} + {k('SAMPLE_TIME')} * w"), "tdo",
                          f"zhat_{r},k+1 = zhat_{r},k + Ts w_k"))

    finite = say.all_finite([command, "w", *(f"zhat_next_{i + 1}" for i in range(r))])
    head = say.field("head")
    commit = [say.assign(f"{u_history}[{head}]", "u"), say.assign(f"{w_history}[{head}]", "w")]
    commit += [say.assign(zhat[i], f"zhat_next_{i + 1}") for i in range(r)]
    commit.append(say.advance())
    return tuple(step), finite, tuple(Statement(text, "state", "") for text in commit)


def _count(statements: list[str]) -> dict[str, int]:
    """Arithmetic operators in Python statements, by kind."""
    counts = {"additions": 0, "multiplications": 0, "divisions": 0, "comparisons": 0,
              "negations": 0}
    kinds = {ast.Add: "additions", ast.Sub: "additions", ast.Mult: "multiplications",
             ast.Div: "divisions"}
    for statement in statements:
        for node in ast.walk(ast.parse(statement)):
            if isinstance(node, ast.BinOp):
                counts[kinds[type(node.op)]] += 1
            elif isinstance(node, ast.Compare):
                counts["comparisons"] += len(node.ops)
            elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
                counts["negations"] += 1
    return counts


def _c_literal(value: float, precision: str) -> str:
    """A C floating literal: repr-exact for double; for float, the shortest decimal that the
    compiler rounds to the float nearest the double value, with the f suffix. Negative
    literals are parenthesized (they are macro bodies)."""
    value = float(value)
    if precision == "double":
        text = repr(value)
    else:
        nearest = _to_float32(value)
        digits = next(t for t in (f"{nearest:.{p}g}" for p in range(1, 10))
                      if _rounds_to_float32(t, nearest))
        text = repr(float(digits))      # the same decimal, spelled as Python spells floats
        assert _rounds_to_float32(text, nearest)
        text += "f"
    return f"({text})" if text.startswith("-") else text


def _to_float32(value: float) -> float:
    """The float nearest a double; ValueError if it overflows or flushes to 0."""
    try:
        nearest = struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        raise ValueError(f"{value!r} does not fit in a float") from None
    if nearest == 0 and value != 0:
        raise ValueError(f"{value!r} is 0 in a float")
    return nearest


def _rounds_to_float32(text: str, nearest: float) -> bool:
    """Whether the decimal `text` lies strictly inside the rounding interval of the float
    `nearest` (exact arithmetic, so no double rounding through a double)."""
    exact, centre = abs(Fraction(text)), abs(Fraction(nearest))
    if centre == 0:
        return exact == 0
    bits = struct.unpack("<I", struct.pack("<f", abs(nearest)))[0]
    below = Fraction(struct.unpack("<f", struct.pack("<I", bits - 1))[0])
    above_bits = struct.unpack("<f", struct.pack("<I", bits + 1))[0]
    above = Fraction(above_bits) if math.isfinite(above_bits) else 2 * centre - below
    return (centre + below) / 2 < exact < (centre + above) / 2
