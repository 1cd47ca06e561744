"""Lower a Design to a CodegenSpec: dimensions, folded constants, the printed step (stage 4).

Every number is decided and printed here, once for C and once for Python, from one description
of the step, so both languages perform the same operations in the same order. Render only lays
out the strings. No SymPy past this point.

The step is the discrete algorithm of ERRATA.md. Constants are folded at generation time where
that saves an operation, and nowhere else (a fold that saves nothing only moves a rounding):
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
import struct
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable

from .design import Design, code_constants

PRECISIONS = {"double": 8, "float": 4}       # sizeof(NAME_real_t) [bytes]
INDEX_BYTES = 4                              # sizeof(uint32_t), the ring index


@dataclass(frozen=True)
class Constant:
    """A named number, printed for both languages."""
    name: str        # upper case, without the plant prefix: INV_B_HAT
    meaning: str     # what it is, for the comment next to it: "1 / b_hat"
    c: str           # C literal in the design's precision: "0.25", "0.25f", "10u"
    python: str      # Python literal, repr-exact: "0.25", "10"


@dataclass(frozen=True)
class StateField:
    """One field of the controller state (the C struct, the Python instance)."""
    name: str            # zhat, u_history, w_history, head
    kind: str            # "real" | "index"
    length: int          # number of elements; 1 for a scalar
    meaning: str
    c_declaration: str   # "third_order_real_t zhat[THIRD_ORDER_RELATIVE_DEGREE];"
    c_init: str          # the C statement that zeroes it (inside NAME_init)
    python_init: str     # the Python initial value: "[0.0] * RELATIVE_DEGREE"


@dataclass(frozen=True)
class Statement:
    """One statement of the step, printed for both languages."""
    c: str
    python: str
    part: str            # "tdo" (observer), "tdc" (control law), "index" (ring slots), "state"
    equation: str        # what it implements, for the comment above it; "" for none


_Line = tuple[str, str, str]     # (text, part, equation) of a statement in one language


@dataclass(frozen=True)
class CodegenSpec:
    """Everything the templates lay out; all of it already printed."""
    name: str                                # plant name, prefix of every C symbol
    macro_prefix: str                        # NAME in upper case, prefix of every C macro
    plant_file: str
    precision: str                           # "double" | "float"
    relative_degree: int                     # r
    tdc_delay_samples: int                   # d = L / Ts
    tdo_delay_samples: int                   # ds = L* / Ts
    history_length: int                      # max(d, ds): entries of each ring buffer
    summary: tuple[str, ...]                 # the design's numbers, one line each, for comments
    public_constants: tuple[Constant, ...]   # the header's macros (dimensions, sample time)
    constants: tuple[Constant, ...]          # the step's coefficients (the .c file's macros)
    c_zero: str                              # 0 in the design's precision: "0.0" | "0.0f"
    state_fields: tuple[StateField, ...]
    slots: tuple[Statement, ...]             # ring slots of the delayed samples
    step: tuple[Statement, ...]              # the arithmetic of one sample, in order
    finite_check: Statement                  # condition: every new value is finite
    commit: tuple[Statement, ...]            # write the new state
    result: str                              # variable holding u_k (same name in C and Python)
    last_input_c: str                        # expression: last applied input, C
    last_input_python: str                   # expression: last applied input, Python


@dataclass(frozen=True)
class _Spelling:
    """How one language spells the pieces of a statement."""
    real: str                                # declaration of a real local ("" in Python)
    end: str                                 # statement terminator
    constant: Callable[[str], str]
    field: Callable[[str], str]              # state field -> its name in the step
    finite: Callable[[str], str]
    conjunction: str
    clip: Callable[[str, str, str], str]     # (value, lo, hi) -> clipped value
    advance: str                             # move the ring index on by one slot


def lower(design: Design) -> CodegenSpec:
    """The CodegenSpec of a validated design."""
    _check(design)
    prefix = design.name
    macro = design.name.upper()
    r = design.relative_degree
    d = design.tdc_delay_samples
    ds = design.tdo_delay_samples
    n = max(d, ds)
    real = f"{prefix}_real_t"

    def c_real(value: float) -> str:
        return _c_literal(value, design.precision)

    folded = {name: (meaning, value) for name, meaning, value, _ in code_constants(design)}
    ts_meaning, ts = folded.pop("SAMPLE_TIME")          # public, below; the rest are folded coefficients
    public = (
        Constant("RELATIVE_DEGREE", "r: observer states zhat_1 ... zhat_r", f"{r}u", str(r)),
        Constant("TDC_DELAY", "d = L / Ts: delay of the control law [samples]", f"{d}u", str(d)),
        Constant("TDO_DELAY", "ds = L* / Ts: delay of the observer [samples]", f"{ds}u", str(ds)),
        Constant("HISTORY_LENGTH", "max(d, ds): entries of each ring buffer", f"{n}u", str(n)),
        Constant("SAMPLE_TIME", ts_meaning, c_real(ts), repr(float(ts))),
    )
    constants = tuple(Constant(name, meaning, c_real(value), repr(float(value)))
                      for name, (meaning, value) in folded.items())

    c = _Spelling(real=f"const {real} ", end=";",
                  constant=lambda name: f"{macro}_{name}",
                  field=lambda name: f"s->{name}",
                  finite=lambda value: f"({value} - {value})",
                  conjunction=" + ",
                  clip=lambda v, lo, hi: f"({v} < {lo}) ? {lo} : (({v} > {hi}) ? {hi} : {v})",
                  advance=f"s->head = (s->head + 1u < {macro}_HISTORY_LENGTH) ? s->head + 1u : 0u;")
    python = _Spelling(real="", end="",
                       constant=lambda name: name,
                       field=lambda name: name,
                       finite=lambda value: f"isfinite({value})",
                       conjunction=" and ",
                       clip=lambda v, lo, hi: f"{lo} if {v} < {lo} else ({hi} if {v} > {hi} else {v})",
                       advance="self._head = head + 1 if head + 1 < HISTORY_LENGTH else 0")
    clipped = design.input_limits is not None
    step_c, finite_c, commit_c = _step(design, c, clipped)
    step_py, finite_py, commit_py = _step(design, python, clipped)

    def zip_statements(in_c: list[_Line], in_python: list[_Line]) -> tuple[Statement, ...]:
        return tuple(Statement(text_c, text_python, part, equation)
                     for (text_c, part, equation), (text_python, _, _) in zip(in_c, in_python))

    return CodegenSpec(
        name=prefix, macro_prefix=macro, plant_file=design.plant_file,
        precision=design.precision, relative_degree=r,
        tdc_delay_samples=d, tdo_delay_samples=ds, history_length=n,
        summary=_summary(design),
        public_constants=public, constants=constants,
        c_zero=c_real(0.0),
        state_fields=_state_fields(macro, real, r, n),
        slots=_slots(macro, d, ds, n),
        step=zip_statements(step_c, step_py),
        finite_check=Statement(finite_c, finite_py, "state",
                               "every new value finite, else the sample is dropped (y_k reaches w_k "
                               "through K_r e_k, K_r != 0, and r_k reaches u_k through b_m r_k)"),
        commit=zip_statements(commit_c, commit_py),
        result="u",
        last_input_c=f"s->u_history[(s->head == 0u) ? {macro}_HISTORY_LENGTH - 1u : s->head - 1u]",
        last_input_python="u_history[head - 1]",
    )


def operation_counts(spec: CodegenSpec) -> dict[str, int]:
    """Floating-point operations of one step, counted in the printed (Python) statements.

    Additions count + and -, comparisons the clipping to input_limits; the finiteness guard
    (in C one subtraction per checked value, their sum and one comparison) is counted apart as
    the number of values it checks. The paper's count for the observer alone (Sec. 3.1) is
    returned beside the observer's own count.
    """
    parts = {"tdo": _count([s.python for s in spec.step if s.part == "tdo"]),
             "tdc": _count([s.python for s in spec.step if s.part == "tdc"])}
    total = _count([s.python for s in spec.step])
    guard = ast.parse(spec.finite_check.python, mode="eval")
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


def _state_fields(macro: str, real: str, r: int, n: int) -> tuple[StateField, ...]:
    def array(name: str, length_macro: str, length: int, meaning: str) -> StateField:
        return StateField(
            name, "real", length, meaning,
            c_declaration=f"{real} {name}[{macro}_{length_macro}];",
            c_init=f"for (i = 0u; i < {macro}_{length_macro}; ++i) {{ s->{name}[i] = zero; }}",
            python_init=f"[0.0] * {length_macro}")
    return (
        array("zhat", "RELATIVE_DEGREE", r, "observer state zhat_1,k ... zhat_r,k"),
        array("u_history", "HISTORY_LENGTH", n, "ring: applied inputs u_{k-1} ... u_{k-N}"),
        array("w_history", "HISTORY_LENGTH", n, "ring: observer estimates w_{k-1} ... w_{k-N}"),
        StateField("head", "index", 1, "ring slot of u_{k-N}, w_{k-N}; written next",
                   c_declaration="uint32_t head;", c_init="s->head = 0u;", python_init="0"),
    )


def _slots(macro: str, d: int, ds: int, n: int) -> tuple[Statement, ...]:
    """Ring slots of the samples d and ds steps back: head - delay, wrapped."""
    def slot(name: str, delay_macro: str, delay: int, symbol: str) -> Statement:
        if delay == n:
            c = f"const uint32_t {name} = s->head;"
        else:
            delay_c = f"{macro}_{delay_macro}"
            c = (f"const uint32_t {name} = (s->head >= {delay_c}) ? s->head - {delay_c} "
                 f": s->head + ({macro}_HISTORY_LENGTH - {delay_c});")
        return Statement(c, f"{name} = head - {delay_macro}", "index",
                         f"ring slot of u_{{k-{symbol}}} and w_{{k-{symbol}}}")
    return (slot("slot_d", "TDC_DELAY", d, "d"), slot("slot_ds", "TDO_DELAY", ds, "ds"))


def _step(design: Design, say: _Spelling, clipped: bool) -> tuple[list[_Line], str, list[_Line]]:
    """One sample in one language: the arithmetic, the finiteness condition on its results,
    and the statements that commit them to the state."""
    r = design.relative_degree
    k = say.constant
    zhat = [f"{say.field('zhat')}[{i}]" for i in range(r)]
    u_history, w_history = say.field("u_history"), say.field("w_history")

    def let(name: str, value: str) -> str:
        return f"{say.real}{name} = {value}{say.end}"

    law = [f"{k('A_M1')} * {zhat[0]} - {w_history}[slot_d]"]
    law += [f"{k(f'A_M{i + 1}')} * {zhat[i]}" for i in range(1, r)]
    law += [f"{k('B_M')} * r"]
    command = "u_unclipped" if clipped else "u"
    step = [
        (let("e", f"{zhat[0]} - y"), "tdo", "e_k = zhat_1,k - y_k"),
        (let(command, f"{u_history}[slot_d] + {k('INV_B_HAT')} * ({' + '.join(law)})"), "tdc",
         "(30) u_k = u_{k-d} + (1/b_hat) (-w_{k-d} + sum_i a_mi zhat_i,k + b_m r_k)"),
    ]
    if clipped:
        step.append((let("u", say.clip(command, k("U_MIN"), k("U_MAX"))), "tdc",
                     "u_k clipped to input_limits: the applied input is what is stored"))
    step.append((let("w", f"{k('ALPHA')} * {w_history}[slot_ds] + {k('ALPHA_B_HAT')} * "
                          f"(u - {u_history}[slot_ds]) + {k(f'K_{r}')} * e"), "tdo",
                 "(29) w_k = alpha (w_{k-ds} - b_hat u_{k-ds} + b_hat u_k) + K_r e_k, "
                 "as alpha w_{k-ds} + (alpha b_hat) (u_k - u_{k-ds}) + K_r e_k"))
    for i in range(r - 1):
        step.append((let(f"zhat_next_{i + 1}", f"{zhat[i]} + {k('SAMPLE_TIME')} * "
                                               f"({zhat[i + 1]} + {k(f'K_{i + 1}')} * e)"), "tdo",
                     f"zhat_{i + 1},k+1 = zhat_{i + 1},k + Ts (zhat_{i + 2},k + K_{i + 1} e_k)"))
    step.append((let(f"zhat_next_{r}", f"{zhat[r - 1]} + {k('SAMPLE_TIME')} * w"), "tdo",
                 f"zhat_{r},k+1 = zhat_{r},k + Ts w_k"))

    new_values = [command, "w", *(f"zhat_next_{i + 1}" for i in range(r))]
    finite = say.conjunction.join(say.finite(v) for v in new_values)
    if say.end:        # C: one test of the sum of (v - v), which is NaN unless every v is finite
        finite = f"{design.name}_is_number({finite})"
    commit = [(f"{u_history}[{say.field('head')}] = u{say.end}", "state", ""),
              (f"{w_history}[{say.field('head')}] = w{say.end}", "state", "")]
    commit += [(f"{zhat[i]} = zhat_next_{i + 1}{say.end}", "state", "") for i in range(r)]
    commit.append((say.advance, "state", ""))
    return step, finite, commit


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
