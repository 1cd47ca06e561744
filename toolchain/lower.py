"""Lower a Design or a MimoDesign to a CodegenSpec: dimensions, folded constants, the printed step (stage 4).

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

One lowering serves both: a SISO Design is the law with m = 1 and scalar arguments, a MimoDesign
the law with m outputs and inputs and array arguments (`Law`). For m > 1, output i has its own
observer and reference model, and with delta_i = -w_i,k-d + v_i,k (v_i the reference model's part):
  u_j = u_j,k-d + sum_i INV_B_HAT_j_i delta_i                  B_hat^-1 folded; zero entries skipped
  w_i = Yi_ALPHA w_i,k-ds_i + sum_j Yi_ALPHA_B_HAT_j (u_j,k - u_j,k-ds_i) + Yi_K_r e_i
delta_i is inlined where one input uses it (always for m = 1, and for a diagonal B_hat), else a
local. The names of m = 1 carry no output or input index, so SISO code prints as it always has.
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

import numpy as np

from .design import Design
from .mimo.design import Channel, MimoDesign

PRECISIONS = {"double": 8, "float": 4}       # sizeof(NAME_real_t) [bytes]
INDEX_BYTES = 4                              # sizeof(uint32_t), the ring index
INVERSE_TOLERANCE = 1e-9                     # |B_hat B_hat^-1 - I| allowed, relative to max|B_hat_ij| max|B_hat^-1_ij|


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
    columns: int = 1         # entries per element: NUM_OUTPUTS for a ring of vectors (MIMO), else 1
    columns_name: str = ""   # the constant holding `columns`; "" when 1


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
    last_input: str                          # expression: the last applied input (MIMO C: the row
                                             # s->u_history[last], after `hold`)
    hold: tuple[Statement, ...] = ()         # MIMO C: write the last applied input to u[] (dropped sample)
    output: tuple[Statement, ...] = ()       # MIMO: write u_k to the caller (C: u[]; Python: the list u)


@dataclass(frozen=True)
class CodegenSpec:
    """Everything the templates lay out; all of it already printed."""
    name: str                                # plant name, prefix of every C symbol
    macro_prefix: str                        # NAME in upper case, prefix of every C macro
    plant_file: str                          # the plant file's name (no folder), percent-encoded
    plant_sha256: str | None                 # of the plant file's bytes; None: not read from a file
    source: str                              # both, as the generated files print them
    precision: str                           # "double" | "float"
    relative_degree: int | tuple[int, ...]   # r; MIMO: (r_1 ... r_m)
    tdc_delay_samples: int                   # d = L / Ts
    tdo_delay_samples: int | tuple[int, ...]  # ds = L* / Ts; MIMO: (ds_1 ... ds_m)
    history_length: int                      # max(d, ds): entries of each ring buffer
    summary: tuple[str, ...]                 # the design's numbers, one line each, for comments
    state_fields: tuple[StateField, ...]
    result: str                              # variable holding u_k (the same name in every target)
    code: Mapping[str, TargetCode]           # target name ("c", "python") -> its printed pieces
    num_outputs: int = 1                     # m
    vector: bool = False                     # the MIMO API: arrays y[m], r[m], u[m]; else scalars
    outputs: tuple[str, ...] = ()            # MIMO: the plant's output names, in order
    inputs: tuple[str, ...] = ()             # MIMO: the plant's input names, in order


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
    def fill(self, field: StateField, values: Sequence[str]) -> str: ...   # every element of a real field
                                                                  # to values (one per column); C: a
                                                                  # loop, one line per statement
    def last_input(self) -> str: ...                              # expression: the last applied input
    def hold(self, m: int) -> tuple[tuple[str, ...], str]: ...    # MIMO: (statements, last applied input)
    def output(self, values: Sequence[str]) -> tuple[str, ...]: ...   # MIMO: u_k to the caller


class CSpelling:
    """C99: macros and symbols prefixed with the plant name, the state behind `s->`, literals in
    the design's precision, the finiteness test without <math.h>."""

    def __init__(self, design: Law):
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
        columns = f"[{self.constant(field.columns_name)}]" if field.columns > 1 else ""
        return f"{self.real_type} {field.name}[{self.constant(field.length_name)}]{columns};"

    def opaque_zero(self, name: str) -> tuple[str, ...]:
        # read through a volatile: no loop that stores it can become a call to memset
        return (f"volatile {self.real_type} {name}_source = {self.real(0.0)};",
                f"const {self.real_type} {name} = {name}_source;")

    def fill(self, field: StateField, values: Sequence[str]) -> str:
        if field.columns == 1:
            stores = [f"s->{field.name}[i] = {values[0]};"]
        else:
            stores = [f"s->{field.name}[i][{j}] = {value};" for j, value in enumerate(values)]
        return "\n".join([f"for (uint32_t i = 0u; i < {self.constant(field.length_name)}; ++i) {{",
                          *(f"    {store}" for store in stores), "}"])

    def last_input(self) -> str:
        return f"s->u_history[{self._previous_slot()}]"

    def hold(self, m: int) -> tuple[tuple[str, ...], str]:
        return ((f"const uint32_t last = {self._previous_slot()};",
                 *(f"u[{j}] = s->u_history[last][{j}];" for j in range(m))), "s->u_history[last]")

    def output(self, values: Sequence[str]) -> tuple[str, ...]:
        return tuple(f"u[{j}] = {value};" for j, value in enumerate(values))

    def _previous_slot(self) -> str:
        return f"(s->head == 0u) ? {self.constant('HISTORY_LENGTH')} - 1u : s->head - 1u"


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

    def fill(self, field: StateField, values: Sequence[str]) -> str:
        if field.columns == 1:
            return f"self._{field.name} = [{values[0]}] * {field.length_name}"
        return f"self._{field.name} = [[{', '.join(values)}] for _ in range({field.length_name})]"

    def last_input(self) -> str:
        return "u_history[head - 1]"

    def hold(self, m: int) -> tuple[tuple[str, ...], str]:
        return (), "list(u_history[head - 1])"     # a copy: the caller cannot change the state

    def output(self, values: Sequence[str]) -> tuple[str, ...]:
        return (f"u = [{', '.join(values)}]",)


@dataclass(frozen=True)
class Target:
    """One output language: its spelling, and its templates (templates/NAME/) with the file each
    renders to (NAME in a file name is the plant name)."""
    name: str
    spelling: Callable[[Law], Spelling]
    outputs: Mapping[str, str]


TARGETS = (
    Target("c", CSpelling, {"controller.h.jinja": "NAME.h", "controller.c.jinja": "NAME.c"}),
    Target("python", lambda design: PythonSpelling(), {"controller.py.jinja": "NAME.py"}),
)


@dataclass(frozen=True)
class Law:
    """The discrete law the generated code computes, for m outputs and m inputs: a SISO Design is
    m = 1 with scalar arguments, a MimoDesign m >= 2 with arrays (`vector`)."""
    name: str
    plant_file: str
    sample_time: float
    channels: tuple[Channel, ...]                          # one per output
    b_hat: tuple[tuple[float, ...], ...]                   # m x m
    b_hat_inverse: tuple[tuple[float, ...], ...]           # m x m, folded into the code
    tdc_delay_samples: int                                 # d, shared
    input_limits: tuple[tuple[float, float], ...] | None   # one [low, high] per input
    precision: str
    vector: bool                                           # the MIMO API (arrays in and out)
    outputs: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()

    @property
    def m(self) -> int:
        return len(self.channels)

    @property
    def history_length(self) -> int:
        """max(d, ds_1 ... ds_m): entries of each ring buffer."""
        return max(self.tdc_delay_samples, *(c.tdo_delay_samples for c in self.channels))

    def offset(self, i: int) -> int:
        """Index of zhat_i,1 in the observer state (the outputs' observers one after the other)."""
        return sum(c.relative_degree for c in self.channels[:i])


def law_of(design: Design | MimoDesign) -> Law:
    """The law of a design: a MimoDesign as it is, a SISO Design as its m = 1 case."""
    if isinstance(design, MimoDesign):
        return Law(design.name, design.plant_file, design.sample_time, tuple(design.channels),
                   tuple(map(tuple, design.b_hat)), tuple(map(tuple, design.b_hat_inverse)),
                   design.tdc_delay_samples, design.input_limits, design.precision, vector=True,
                   outputs=tuple(design.outputs), inputs=tuple(design.inputs))
    channel = Channel("y", design.relative_degree, tuple(design.reference_coefficients), design.reference_gain,
                      tuple(design.tdo_gains), design.alpha, design.tdo_delay_samples)
    inverse = 1.0 / design.b_hat if design.b_hat != 0 else math.nan      # refused by _check
    limits = None if design.input_limits is None else (tuple(design.input_limits),)
    return Law(design.name, design.plant_file, design.sample_time, (channel,), ((design.b_hat,),), ((inverse,),),
               design.tdc_delay_samples, limits, design.precision, vector=False)


class Names:
    """Names of the law's constants and locals, and indices in its comments: by output i and input j
    (counted from 1) when m > 1, bare for m = 1, so that a SISO design prints as it always has."""

    def __init__(self, law: Law):
        self.vector = law.vector

    def indexed(self, name: str, i: int) -> str:          # a local or a dimension: e_2, TDO_DELAY_2
        return f"{name}_{i + 1}" if self.vector else name

    def element(self, name: str, i: int) -> str:          # an argument: y[1]
        return f"{name}[{i}]" if self.vector else name

    def channel(self, i: int, name: str) -> str:          # output i's constant: Y2_A_M1
        return f"Y{i + 1}_{name}" if self.vector else name

    def inverse(self, j: int, i: int) -> str:             # (B_hat^-1)_j,i: INV_B_HAT_1_2
        return f"INV_B_HAT_{j + 1}_{i + 1}" if self.vector else "INV_B_HAT"

    def alpha_b_hat(self, i: int, j: int) -> str:         # alpha_i B_hat_i,j: Y1_ALPHA_B_HAT_2
        return self.channel(i, f"ALPHA_B_HAT_{j + 1}" if self.vector else "ALPHA_B_HAT")

    def limit(self, j: int, end: str) -> str:             # input j's limit: U2_MIN
        return f"U{j + 1}_{end}" if self.vector else f"U_{end}"

    def sub(self, i: int) -> str:                         # the output's index in a comment: "2," in e_2,k
        return f"{i + 1}," if self.vector else ""


def lower(design: Design | MimoDesign, plant_sha256: str | None = None) -> CodegenSpec:
    """The CodegenSpec of a validated design (SISO or MIMO), in every target's spelling.

    `plant_sha256` is the SHA-256 of the plant file the design was read from (PlantSpec.sha256);
    the generated files print it beside the file's name.
    """
    law = law_of(design)
    _check(law)
    plant_file = printable_file_name(law.plant_file)
    if plant_sha256 is None:
        source = "not read from a file (no SHA-256)"
    else:
        source = f"{plant_file}, SHA-256 {plant_sha256}"
    degrees = tuple(c.relative_degree for c in law.channels)
    tdo_delays = tuple(c.tdo_delay_samples for c in law.channels)
    return CodegenSpec(
        name=law.name, macro_prefix=law.name.upper(),
        plant_file=plant_file, plant_sha256=plant_sha256, source=source,
        precision=law.precision, relative_degree=degrees if law.vector else degrees[0],
        tdc_delay_samples=law.tdc_delay_samples, tdo_delay_samples=tdo_delays if law.vector else tdo_delays[0],
        history_length=law.history_length, summary=_summary(law), state_fields=_state_fields(law), result="u",
        code={target.name: _target_code(law, target.spelling(law)) for target in TARGETS},
        num_outputs=law.m, vector=law.vector, outputs=law.outputs, inputs=law.inputs,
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
    returned beside the observer's own count (MIMO: summed over the outputs' observers).
    """
    code = spec.code["python"]
    parts = {"tdo": _count([s.text for s in code.step if s.part == "tdo"]),
             "tdc": _count([s.text for s in code.step if s.part == "tdc"])}
    total = _count([s.text for s in code.step])
    guard = ast.parse(code.finite_check.text, mode="eval")
    degrees = spec.relative_degree if isinstance(spec.relative_degree, tuple) else (spec.relative_degree,)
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
        "paper_tdo_additions": sum(3 * r + 2 for r in degrees),
        "paper_tdo_multiplications": sum(2 * r + 3 for r in degrees),
    }


def state_bytes(spec: CodegenSpec) -> int:
    """sizeof(NAME_state_t), for an ABI that aligns float, double and uint32_t to their size."""
    real = PRECISIONS[spec.precision]
    offset = 0
    alignment = 1
    for field in spec.state_fields:
        size = real if field.kind == "real" else INDEX_BYTES
        offset = -(-offset // size) * size + size * field.length * field.columns
        alignment = max(alignment, size)
    return -(-offset // alignment) * alignment


def _check(law: Law) -> None:
    """Refuse a design the generated code could not implement (the design stage validates)."""
    m = law.m
    for c in law.channels:
        r = c.relative_degree
        if r < 1 or len(c.reference_coefficients) != r or len(c.tdo_gains) != r:
            where = f"output {c.output}: " if law.vector else ""
            raise ValueError(f"{law.name}: {where}relative degree {r} does not match "
                             f"{len(c.reference_coefficients)} reference coefficients "
                             f"and {len(c.tdo_gains)} observer gains")
    delays = (law.tdc_delay_samples, *(c.tdo_delay_samples for c in law.channels))
    if min(delays) < 1:
        raise ValueError(f"{law.name}: delays must be at least one sample")
    if max(delays) >= 2 ** 32:
        raise ValueError(f"{law.name}: a ring buffer that long does not fit a uint32_t index")
    if law.precision not in PRECISIONS:
        raise ValueError(f"{law.name}: precision must be one of {sorted(PRECISIONS)}")
    if not law.vector and law.b_hat[0][0] == 0:
        raise ValueError(f"{law.name}: b_hat must not be 0")
    if not all(len(matrix) == m and all(len(row) == m for row in matrix)
               for matrix in (law.b_hat, law.b_hat_inverse)):
        raise ValueError(f"{law.name}: b_hat and its inverse must be {m} x {m}")
    if law.input_limits is not None and len(law.input_limits) != m:
        raise ValueError(f"{law.name}: input_limits must have one [min, max] per input ({m})")
    numbers = (law.sample_time, *(v for row in law.b_hat + law.b_hat_inverse for v in row),
               *(v for c in law.channels for v in (c.reference_gain, c.alpha, *c.reference_coefficients,
                                                   *c.tdo_gains)),
               *(v for pair in law.input_limits or () for v in pair))
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"{law.name}: every design number must be finite")
    if law.input_limits is not None and not all(low < high for low, high in law.input_limits):
        raise ValueError(f"{law.name}: input_limits must be [min, max] with min < max")
    if law.vector:
        b_hat, inverse = np.array(law.b_hat), np.array(law.b_hat_inverse)
        residual = float(np.abs(b_hat @ inverse - np.eye(m)).max())
        if not residual <= INVERSE_TOLERANCE * np.abs(b_hat).max() * np.abs(inverse).max():   # norms would overflow
            raise ValueError(f"{law.name}: b_hat_inverse is not the inverse of b_hat "
                             f"(|B_hat B_hat^-1 - I| = {residual:.3g})")


def _summary(law: Law) -> tuple[str, ...]:
    def limits_text(pairs) -> str:
        return " ".join(f"[{float(low)!r}, {float(high)!r}]" for low, high in pairs)
    limits = "none" if law.input_limits is None else \
        f"{limits_text(law.input_limits)} (the clipped input is stored)"
    if not law.vector:
        c = law.channels[0]
        return (
            f"relative degree r = {c.relative_degree}, sample time Ts = {float(law.sample_time)!r} s",
            f"reference model a_m = {[float(a) for a in c.reference_coefficients]!r}, "
            f"b_m = {float(c.reference_gain)!r}",
            f"TDC: b_hat = {float(law.b_hat[0][0])!r}, L = d Ts, d = {law.tdc_delay_samples}",
            f"TDO: K = {[float(k) for k in c.tdo_gains]!r}, alpha = {float(c.alpha)!r}, "
            f"L* = ds Ts, ds = {c.tdo_delay_samples}",
            f"input limits: {limits}",
            f"precision: {law.precision}",
        )
    lines = [f"outputs y = ({', '.join(law.outputs)}), inputs u = ({', '.join(law.inputs)}), m = {law.m}",
             f"relative degrees r = ({', '.join(str(c.relative_degree) for c in law.channels)}), "
             f"sample time Ts = {float(law.sample_time)!r} s"]
    for i, c in enumerate(law.channels, 1):
        lines += [f"output {i} ({c.output}): reference model a_m{i} = "
                  f"{[float(a) for a in c.reference_coefficients]!r}, b_m{i} = {float(c.reference_gain)!r}",
                  f"output {i} ({c.output}): TDO: K_{i} = {[float(k) for k in c.tdo_gains]!r}, "
                  f"alpha_{i} = {float(c.alpha)!r}, L*_{i} = ds_{i} Ts, ds_{i} = {c.tdo_delay_samples}"]
    lines += [f"TDC: B_hat = {[[float(v) for v in row] for row in law.b_hat]!r} (rows; its inverse folded), "
              f"L = d Ts, d = {law.tdc_delay_samples}",
              f"input limits: {limits}",
              f"precision: {law.precision}"]
    return tuple(lines)


def _constants(law: Law, names: Names) -> list[tuple[str, str, float]]:
    """The step's coefficients (name, meaning, value), folded at generation time; the entries of
    B_hat^-1 and B_hat that are 0 multiply nothing and are left out."""
    vector = law.vector
    constants = [(names.inverse(j, i), f"(B_hat^-1)_{j + 1},{i + 1}" if vector else "1 / b_hat", value)
                 for j, row in enumerate(law.b_hat_inverse) for i, value in enumerate(row) if value != 0]
    for i, c in enumerate(law.channels):
        of = f"{i + 1}" if vector else ""
        constants += [(names.channel(i, f"A_M{j}"), f"a_m{names.sub(i)}{j}", a)
                      for j, a in enumerate(c.reference_coefficients, 1)]
        constants += [(names.channel(i, "B_M"), f"b_m{of}", c.reference_gain),
                      (names.channel(i, "ALPHA"), f"alpha_{of}" if vector else "alpha", c.alpha)]
        constants += [(names.alpha_b_hat(i, j), f"alpha_{of} * B_hat_{of},{j + 1}" if vector else "alpha * b_hat",
                       c.alpha * b) for j, b in enumerate(law.b_hat[i]) if b != 0]
        constants += [(names.channel(i, f"K_{j}"), f"K_{names.sub(i)}{j}", k) for j, k in enumerate(c.tdo_gains, 1)]
    for j, (low, high) in enumerate(law.input_limits or ()):
        constants += [(names.limit(j, "MIN"), f"lower limit of u_{j + 1}" if vector else "lower input limit", low),
                      (names.limit(j, "MAX"), f"upper limit of u_{j + 1}" if vector else "upper input limit", high)]
    return constants


def _public_constants(law: Law, names: Names, say: Spelling) -> tuple[Constant, ...]:
    """The dimensions and the sample time (the C header's macros)."""
    vector = law.vector
    public = [Constant("NUM_OUTPUTS", "m: outputs y, commands r and inputs u per sample", say.integer(law.m))] \
        if vector else []
    public += [Constant(names.indexed("RELATIVE_DEGREE", i),
                        f"r_{i + 1}: observer states zhat_{i + 1},1 ... zhat_{i + 1},r_{i + 1} of output {c.output}"
                        if vector else "r: observer states zhat_1 ... zhat_r", say.integer(c.relative_degree))
               for i, c in enumerate(law.channels)]
    if vector:
        public.append(Constant("OBSERVER_STATES", "r_1 + ... + r_m: entries of zhat, output by output",
                               say.integer(law.offset(law.m))))
    public.append(Constant("TDC_DELAY", "d = L / Ts: delay of the control law [samples]",
                           say.integer(law.tdc_delay_samples)))
    public += [Constant(names.indexed("TDO_DELAY", i),
                        f"ds_{i + 1} = L*_{i + 1} / Ts: delay of the observer of output {c.output} [samples]"
                        if vector else "ds = L* / Ts: delay of the observer [samples]", say.integer(c.tdo_delay_samples))
               for i, c in enumerate(law.channels)]
    public += [Constant("HISTORY_LENGTH", "max(d, ds_1 ... ds_m): entries of each ring buffer" if vector
                        else "max(d, ds): entries of each ring buffer", say.integer(law.history_length)),
               Constant("SAMPLE_TIME", "Ts [s]", say.real(law.sample_time))]
    return tuple(public)


def _target_code(law: Law, say: Spelling) -> TargetCode:
    """The printed pieces of one target."""
    names = Names(law)
    fields = _state_fields(law)
    step, finite, commit, output = _step(law, names, say)
    hold, last_input = say.hold(law.m) if law.vector else ((), say.last_input())
    guarded = ("y_k reaches w_k through K_r e_k, K_r != 0, and r_k reaches u_k through b_m r_k" if not law.vector
               else "y_i,k reaches w_i,k through K_i,r_i e_i,k, K_i,r_i != 0, and r_i,k reaches u_k through "
                    "b_mi r_i,k and the invertible B_hat^-1")
    return TargetCode(
        public_constants=_public_constants(law, names, say),
        constants=tuple(Constant(name, meaning, say.real(value)) for name, meaning, value in _constants(law, names)),
        zero=say.real(0.0),
        state_fields=tuple(FieldCode(f.name, f.meaning, say.declaration(f)) for f in fields),
        start=_start(law, names, say, fields),
        slots=_slots(law, names, say),
        step=step,
        finite_check=Statement(finite, "state", f"every new value finite, else the sample is dropped ({guarded})"),
        commit=commit,
        last_input=last_input,
        hold=tuple(Statement(text, "state", "") for text in hold),
        output=output,
    )


def _state_fields(law: Law) -> tuple[StateField, ...]:
    n = law.history_length
    if not law.vector:
        zhat = StateField("zhat", "real", law.offset(1), "RELATIVE_DEGREE", "observer state zhat_1,k ... zhat_r,k")
        columns: tuple[int, str] = (1, "")
        vectors = ""
    else:
        zhat = StateField("zhat", "real", law.offset(law.m), "OBSERVER_STATES",
                          "observer states zhat_1,1,k ... zhat_1,r_1,k, zhat_2,1,k ... (output by output)")
        columns = (law.m, "NUM_OUTPUTS")
        vectors = " vectors"
    return (
        zhat,
        StateField("u_history", "real", n, "HISTORY_LENGTH", f"ring: applied input{vectors or 's'} u_{{k-1}} ... u_{{k-N}}",
                   *columns),
        StateField("w_history", "real", n, "HISTORY_LENGTH",
                   f"ring: observer estimate{vectors or 's'} w_{{k-1}} ... w_{{k-N}}", *columns),
        StateField("head", "index", 1, "", "ring slot of u_{k-N}, w_{k-N}; written next"),
    )


def _start(law: Law, names: Names, say: Spelling, fields: Sequence[StateField]) -> tuple[Statement, ...]:
    """NAME_init_at(s, y0, u0): the law at rest at the output y0 with the input u0 held, so that a
    step with r_k = y0 and y_k = y0 returns u0 and changes nothing. A y0 or u0 (MIMO: an entry) that
    is not finite is taken as 0 (the state stays finite, as the step keeps it); u0 is clipped to
    input_limits (the delay line holds inputs that were applied)."""
    zhat, u_history, w_history, head = fields
    k = say.constant
    m, vector = law.m, law.vector
    clipped = law.input_limits is not None
    zero = say.opaque_zero("zero")
    start = [Statement(zero[0], "state", "0 that the compiler cannot fold (C reads it through a volatile, so no "
                                         "loop below becomes a call to memset, which a bare-metal build may not link)")]
    start += [Statement(text, "state", "") for text in zero[1:]]
    y_start = [names.indexed("y_start", i) for i in range(m)]
    u_start = [names.indexed("u_start", j) for j in range(m)]
    u_finite = [names.indexed("u_finite", j) for j in range(m)] if clipped else u_start
    y0 = [names.element("y0", i) for i in range(m)]
    u0 = [names.element("u0", j) for j in range(m)]
    finite = ("an entry of y0 or u0 that is not finite starts from 0: the state stays finite" if vector
              else "a y0 or u0 that is not finite starts from 0: the state stays finite")
    start += [Statement(say.let(y_start[i], say.select(say.all_finite([y0[i]]), y0[i], "zero")), "state",
                        finite if i == 0 else "") for i in range(m)]
    start += [Statement(say.let(u_finite[j], say.select(say.all_finite([u0[j]]), u0[j], "zero")), "state", "")
              for j in range(m)]
    if clipped:
        clip = ("u0 clipped to input_limits, input by input: the delay line holds inputs that were applied" if vector
                else "u0 clipped to input_limits: the delay line holds inputs that were applied")
        start += [Statement(say.let(u_start[j], say.clip(u_finite[j], k(names.limit(j, "MIN")),
                                                         k(names.limit(j, "MAX")))), "state", clip if j == 0 else "")
                  for j in range(m)]
    rest = ("observers at rest at y0: zhat_i,1 = y0[i-1], its derivatives zhat_i,2 ... zhat_i,r_i = 0" if vector
            else "observer at rest at y0: zhat_1 = y0, its derivatives zhat_2 ... zhat_r = 0")
    start.append(Statement(say.fill(zhat, ["zero"]), "tdo", rest))
    start += [Statement(say.assign(f"{say.member(zhat.name)}[{law.offset(i)}]", y_start[i]), "tdo", "")
              for i in range(m)]
    start += [
        Statement(say.fill(u_history, u_start), "tdc", "u_{k-1} ... u_{k-N}: u0 held"),
        Statement(say.fill(w_history, ["zero"] * u_history.columns), "tdo",
                  "w_{k-1} ... w_{k-N}, the estimates of y_i^(r_i): 0 at rest" if vector
                  else "w_{k-1} ... w_{k-N}, the estimates of y^(r): 0 at rest"),
        Statement(say.assign(say.member(head.name), say.integer(0)), "index", "ring index to the first slot"),
    ]
    return tuple(start)


def _slots(law: Law, names: Names, say: Spelling) -> tuple[Statement, ...]:
    """Ring slots of the samples d and ds_i steps back: head - delay, wrapped."""
    n = law.history_length

    def slot(name: str, delay_name: str, delay: int, symbol: str) -> Statement:
        return Statement(say.slot(name, say.constant(delay_name), delay == n), "index",
                         f"ring slot of u_{{k-{symbol}}} and w_{{k-{symbol}}}")
    return (slot("slot_d", "TDC_DELAY", law.tdc_delay_samples, "d"),
            *(slot(names.indexed("slot_ds", i), names.indexed("TDO_DELAY", i), c.tdo_delay_samples,
                   names.indexed("ds", i)) for i, c in enumerate(law.channels)))


def _step(law: Law, names: Names, say: Spelling
          ) -> tuple[tuple[Statement, ...], str, tuple[Statement, ...], tuple[Statement, ...]]:
    """One sample in one target: the arithmetic, the finiteness condition on its results, the
    statements that commit them to the state, and (MIMO) those that hand u_k to the caller."""
    m, vector = law.m, law.vector
    clipped = law.input_limits is not None
    k = say.constant
    observer = say.field("zhat")
    u_history, w_history = say.field("u_history"), say.field("w_history")

    def zhat(i: int, j: int) -> str:
        return f"{observer}[{law.offset(i) + j}]"

    def past(history: str, slot: str, j: int) -> str:          # entry j of the vector in a ring slot
        return f"{history}[{slot}][{j}]" if vector else f"{history}[{slot}]"

    y = [names.element("y", i) for i in range(m)]
    r = [names.element("r", i) for i in range(m)]
    e = [names.indexed("e", i) for i in range(m)]
    step = [Statement(say.let(e[i], f"{zhat(i, 0)} - {y[i]}"), "tdo",
                      f"e_{names.sub(i)}k = zhat_{names.sub(i)}1,k - y_{names.sub(i)}k") for i in range(m)]

    deltas = []                       # -w_i,k-d + v_i,k: a local where more than one input uses it
    for i, c in enumerate(law.channels):
        terms = [f"{k(names.channel(i, 'A_M1'))} * {zhat(i, 0)} - {past(w_history, 'slot_d', i)}"]
        terms += [f"{k(names.channel(i, f'A_M{j + 1}'))} * {zhat(i, j)}" for j in range(1, c.relative_degree)]
        terms.append(f"{k(names.channel(i, 'B_M'))} * {r[i]}")
        if sum(row[i] != 0 for row in law.b_hat_inverse) > 1:
            deltas.append(names.indexed("delta", i))
            step.append(Statement(say.let(deltas[-1], " + ".join(terms)), "tdc",
                                  f"delta_{i + 1},k = -w_{i + 1},k-d + sum_j a_m{i + 1},j zhat_{i + 1},j,k "
                                  f"+ b_m{i + 1} r_{i + 1},k"))
        else:
            deltas.append(f"({' + '.join(terms)})")
    commands = [names.indexed("u_unclipped" if clipped else "u", j) for j in range(m)]
    applied = [names.indexed("u", j) for j in range(m)]
    for j in range(m):
        terms = [f"{k(names.inverse(j, i))} * {deltas[i]}" for i in range(m) if law.b_hat_inverse[j][i] != 0]
        step.append(Statement(say.let(commands[j], f"{past(u_history, 'slot_d', j)} + {' + '.join(terms)}"), "tdc",
                              f"(30) u_{j + 1},k = u_{j + 1},k-d + sum_i (B_hat^-1)_{j + 1},i delta_i,k, "
                              f"delta_i,k = -w_i,k-d + sum_l a_mi,l zhat_i,l,k + b_mi r_i,k" if vector else
                              "(30) u_k = u_{k-d} + (1/b_hat) (-w_{k-d} + sum_i a_mi zhat_i,k + b_m r_k)"))
    if clipped:
        step += [Statement(say.let(applied[j], say.clip(commands[j], k(names.limit(j, "MIN")),
                                                        k(names.limit(j, "MAX")))), "tdc",
                           f"u_{j + 1},k clipped to its input limits: the applied input is what is stored" if vector
                           else "u_k clipped to input_limits: the applied input is what is stored") for j in range(m)]

    w = [names.indexed("w", i) for i in range(m)]
    for i, c in enumerate(law.channels):
        slot, r_i, o = names.indexed("slot_ds", i), c.relative_degree, i + 1
        terms = [f"{k(names.channel(i, 'ALPHA'))} * {past(w_history, slot, i)}"]
        terms += [f"{k(names.alpha_b_hat(i, j))} * ({applied[j]} - {past(u_history, slot, j)})"
                  for j in range(m) if law.b_hat[i][j] != 0]
        terms.append(f"{k(names.channel(i, f'K_{r_i}'))} * {e[i]}")
        step.append(Statement(say.let(w[i], " + ".join(terms)), "tdo",
                              f"(29) w_{o},k = alpha_{o} (w_{o},k-ds_{o} - (B_hat u_k-ds_{o})_{o} + (B_hat u_k)_{o}) "
                              f"+ K_{o},r_{o} e_{o},k, as alpha_{o} w_{o},k-ds_{o} + sum_j (alpha_{o} B_hat_{o},j) "
                              f"(u_j,k - u_j,k-ds_{o}) + K_{o},r_{o} e_{o},k" if vector else
                              "(29) w_k = alpha (w_{k-ds} - b_hat u_{k-ds} + b_hat u_k) + K_r e_k, "
                              "as alpha w_{k-ds} + (alpha b_hat) (u_k - u_{k-ds}) + K_r e_k"))

    nexts = []
    for i, c in enumerate(law.channels):
        s = names.sub(i)
        for j in range(c.relative_degree - 1):
            nexts.append(f"{names.indexed('zhat_next', i)}_{j + 1}")
            step.append(Statement(say.let(nexts[-1], f"{zhat(i, j)} + {k('SAMPLE_TIME')} * ({zhat(i, j + 1)} + "
                                                     f"{k(names.channel(i, f'K_{j + 1}'))} * {e[i]})"), "tdo",
                                  f"zhat_{s}{j + 1},k+1 = zhat_{s}{j + 1},k + Ts (zhat_{s}{j + 2},k + K_{s}{j + 1} "
                                  f"e_{s}k)"))
        r_i = c.relative_degree
        nexts.append(f"{names.indexed('zhat_next', i)}_{r_i}")
        step.append(Statement(say.let(nexts[-1], f"{zhat(i, r_i - 1)} + {k('SAMPLE_TIME')} * {w[i]}"), "tdo",
                              f"zhat_{s}{r_i},k+1 = zhat_{s}{r_i},k + Ts w_{s}k"))

    finite = say.all_finite([*commands, *w, *nexts])
    head = say.field("head")
    commit = [say.assign(past(u_history, head, j), applied[j]) for j in range(m)]
    commit += [say.assign(past(w_history, head, i), w[i]) for i in range(m)]
    commit += [say.assign(f"{observer}[{index}]", value) for index, value in enumerate(nexts)]
    commit.append(say.advance())
    output = say.output(applied) if vector else ()
    return (tuple(step), finite, tuple(Statement(text, "state", "") for text in commit),
            tuple(Statement(text, "state", "") for text in output))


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
