"""Read and validate a plant file into a frozen PlantSpec (stage 1 of the pipeline).

The YAML is composed into nodes first, so every value keeps its line; every error names the
file, the key (`f[1]`, `design.tdc.delay`) and the line.
"""
from __future__ import annotations

import difflib
import hashlib
import keyword
import math
import numbers
import os
import re
import stat
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import sympy as sp
import yaml

from .dag import DOUBLE_MAX, DOUBLE_MIN
from .errors import PlantError, quoted, shown
from .expr import Limits, check_name, constant_value, parse_expression

NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]*\Z")
DECIMAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\Z")
MAX_YAML_NODES = 100_000
MAX_KEY_CHARS = 200
MAX_NESTING = 50
MAX_FILE_BYTES = 1_000_000
MAX_NOISE_AMPLITUDE = DOUBLE_MAX / 2   # uniform noise spans [-A, A]: 2 A must be a double
MAX_SUBSTEPS = 1000              # RK4 steps per sample; they are written out in one CasADi expression
MAX_REFERENCE_FILE_BYTES = 10_000_000   # the CSV of a samples reference (some 500,000 rows)
MAX_B_HAT_CONDITION = 1e12       # a MIMO b_hat less well conditioned is singular for the law's B_hat^-1
REFERENCE_KEYS = {               # simulation.reference: the keys of each kind, and those it requires
    "step": (("kind", "value", "time"), ()),
    "ramp": (("kind", "slope"), ("slope",)),
    "sine": (("kind", "amplitude", "frequency"), ("amplitude", "frequency")),
    "square": (("kind", "amplitude", "period"), ("amplitude", "period")),
    "samples": (("kind", "file"), ("file",)),
}
REFERENCE_NUMBERS = ("reference_value", "reference_time", "reference_slope", "reference_amplitude",
                     "reference_frequency", "reference_period")   # SimulationSpec's numbers of the command
MAX_YAML_INTEGER_DIGITS = 4000   # Python cannot print a whole number of more than 4300 digits
_HUGE_INTEGER = 10 ** MAX_YAML_INTEGER_DIGITS
TOP_KEYS = ("name", "description", "states", "inputs", "outputs", "parameters", "f", "g", "h",
            "operating_point", "internal_coordinates", "design", "simulation")
REQUIRED_KEYS = ("name", "states", "inputs", "outputs", "f", "g", "h")


@dataclass(frozen=True)
class ReferenceModelSpec:
    """y^(r) = sum_i a_mi y^(i-1) + b_m r, from coefficients or from poles."""
    coefficients: tuple[float, ...] | None
    poles: tuple[complex, ...] | None
    gain: float | None


@dataclass(frozen=True)
class TdcSpec:
    b_hat: float
    delay: float


@dataclass(frozen=True)
class TdoSpec:
    gains: tuple[float, ...] | None
    poles: tuple[complex, ...] | None
    alpha: float
    delay: float


@dataclass(frozen=True)
class PidSpec:
    """u = kp e + ki int(e) + kd de/dt, e = r - y; the derivative filtered at `cutoff` rad/s."""
    kp: float
    ki: float
    kd: float
    cutoff: float


@dataclass(frozen=True)
class DesignSpec:
    sample_time: float
    reference_model: ReferenceModelSpec
    tdc: TdcSpec
    tdo: TdoSpec
    input_limits: tuple[float, float] | None
    precision: str
    check_region: Mapping[str, tuple[float, float]] | None
    numdiff_cutoff: float
    pid: PidSpec | None


@dataclass(frozen=True)
class ChannelSpec:
    """One output's reference model and observer in a MIMO design (output i, in `outputs` order)."""
    reference_model: ReferenceModelSpec
    tdo: TdoSpec


@dataclass(frozen=True)
class MimoDesignSpec:
    """The design block of a square MIMO plant (m inputs, m outputs); see docs/mimo.md."""
    sample_time: float
    channels: tuple[ChannelSpec, ...]                      # one per output (a single block in the file: repeated)
    b_hat: tuple[tuple[float, ...], ...]                   # m x m, rows; a list of m numbers in the file: diagonal
    tdc_delay: float                                       # L, shared by every channel
    input_limits: tuple[tuple[float, float], ...] | None   # one [low, high] per input, in `inputs` order
    precision: str
    check_region: Mapping[str, tuple[float, float]] | None
    numdiff_cutoff: float
    pid: tuple[PidSpec, ...] | None                        # one per output i, acting on input i


@dataclass(frozen=True)
class EndStop:
    """A hard limit of one state (e.g. the stroke); on contact the state is held and its rate zeroed."""
    state: sp.Symbol
    rate: sp.Symbol | None
    low: float
    high: float


@dataclass(frozen=True)
class TruePlantSpec:
    """The plant that is simulated when it differs from the design model (`simulation.plant`)."""
    f: tuple[sp.Expr, ...]                 # x' = f(x, u), may contain the input (non-affine)
    parameters: Mapping[sp.Symbol, float]  # its own values; names not given keep the design's
    input_limits: tuple[float, float] | tuple[tuple[float, float], ...] | None   # MIMO: one pair per input
    end_stops: tuple[EndStop, ...]
    quantization: float | None             # step of the measured output (an encoder count)


@dataclass(frozen=True)
class SimulationSpec:
    duration: float
    initial_state: Mapping[str, float]
    reference_kind: str
    reference_value: float
    noise_kind: str
    noise_amplitude: float
    noise_seed: int
    integrator: str
    substeps: int
    plant: TruePlantSpec | None = None
    # the command's other numbers (simulation.reference; reference_value is the step's value):
    reference_time: float = 0.0            # step: when r steps from y(0) to the value [s]
    reference_slope: float = 0.0           # ramp: r = y(0) + slope t [unit of y / s]
    reference_amplitude: float = 0.0       # sine: y(0) + A sin(2 pi f t); square: y(0) +- A
    reference_frequency: float = 0.0       # sine [Hz]
    reference_period: float = 0.0          # square [s]: + A for the first half of each period
    reference_file: str | None = None      # samples: the CSV as the plant file names it
    reference_samples: tuple[tuple[float, float], ...] = ()   # samples: its rows (t, r), t increasing
    # A MIMO plant (m outputs): each reference number above is a tuple of m, one per output, and the rows
    # are (t, r1, ..., rm); channel_simulation(simulation, i) is output i's view with scalars.


@dataclass(frozen=True)
class PlantSpec:
    """A validated plant: names, SymPy expressions, numbers, and where each key stood."""
    file: str
    name: str
    description: str
    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    outputs: tuple[str, ...]
    parameters: Mapping[sp.Symbol, float]
    f: tuple[sp.Expr, ...]
    g: tuple[sp.Expr, ...]
    h: tuple[sp.Expr, ...]
    operating_point: Mapping[sp.Symbol, float]
    internal_coordinates: tuple[sp.Expr, ...] | None
    design: DesignSpec | MimoDesignSpec | None       # MimoDesignSpec exactly when is_mimo
    simulation: SimulationSpec | None
    lines: Mapping[str, int] = field(repr=False, compare=False)
    sha256: str | None = field(default=None, compare=False)   # of the text read; None for a mapping
    g_columns: tuple[tuple[sp.Expr, ...], ...] = ()  # g_j(x) per input, n entries each; SISO: (g,). A MIMO
                                                     # plant has g = () so that single-input code cannot use it

    def error(self, key: str, message: str) -> PlantError:
        """A PlantError at `key` of this file, with the key's line where known."""
        return PlantError(message, self.file, key, line_of(self.lines, key))

    @property
    def is_mimo(self) -> bool:
        """A square plant with more than one input (and as many outputs)."""
        return len(self.inputs) > 1

    @property
    def x0(self) -> tuple[float, ...]:
        return tuple(self.operating_point[x] for x in self.states)


def line_of(lines: Mapping[str, int], key: str) -> int | None:
    """The line of `key`, or of the nearest enclosing key that has one."""
    while True:
        if key in lines:
            return lines[key]
        if not key:
            return None
        key = re.sub(r"(\[[^\]]*\]|\.[^.\[]*|^[^.\[]*)$", "", key)


# ---------------------------------------------------------------- YAML with lines

def compose_plant(text: str, file: str) -> tuple[Any, dict[str, int]]:
    """YAML text -> (plain Python value, {key path: line}); aliases are counted as expanded."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else None
        context = ""
        if exc.context and exc.context_mark and exc.problem:
            context = f" ({exc.context}, which starts on line {exc.context_mark.line + 1})"
        raise PlantError(f"YAML syntax error: {exc.problem or exc.context}{context}", file, "", line) from None
    except yaml.YAMLError as exc:
        raise PlantError(f"YAML error: {exc}", file) from None
    except RecursionError:
        raise PlantError("YAML nested too deeply", file) from None
    if node is None:
        raise PlantError("the file is empty; a plant file is a mapping with keys "
                         + ", ".join(REQUIRED_KEYS), file, "", 1)
    lines: dict[str, int] = {}
    budget = [MAX_YAML_NODES]
    constructor = yaml.SafeLoader("")
    return _value(node, "", lines, budget, constructor, file, 0), lines


def _value(node, path, lines, budget, constructor, file, depth):
    budget[0] -= 1
    if budget[0] < 0:
        raise PlantError(f"the YAML expands to more than {MAX_YAML_NODES} values (an alias bomb?)",
                         file, path, node.start_mark.line + 1)
    if depth > MAX_NESTING:
        raise PlantError(f"YAML nested more than {MAX_NESTING} levels deep", file, path, node.start_mark.line + 1)
    lines.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        out: dict = {}
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                raise PlantError("mapping keys must be plain names", file, path, key_node.start_mark.line + 1)
            key = key_node.value           # the key as written: keys are names, never constructed as values
            if len(key) > MAX_KEY_CHARS:
                raise PlantError(f"a key of {len(key)} characters (keys are names, at most {MAX_KEY_CHARS})",
                                 file, path, key_node.start_mark.line + 1)
            sub = f"{path}.{key}" if path else key
            if key in out:
                raise PlantError(f"duplicate key {quoted(key)}", file, sub, key_node.start_mark.line + 1)
            lines[sub] = key_node.start_mark.line + 1
            out[key] = _value(value_node, sub, lines, budget, constructor, file, depth + 1)
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_value(item, f"{path}[{i}]", lines, budget, constructor, file, depth + 1)
                for i, item in enumerate(node.value)]
    try:
        value = constructor.construct_object(node)
    except (yaml.YAMLError, ValueError) as exc:   # ValueError: a date like 2001-13-01, a 5000-digit integer
        raise PlantError(f"bad value: {str(exc).split(';')[0]}", file, path, node.start_mark.line + 1) from None
    if isinstance(value, float) and underflows(node.value, value):
        raise PlantError(f"bad value: {shown(node.value)} is below the range of a double (about 2.2e-308) and would "
                         f"read as 0", file, path, node.start_mark.line + 1)
    if isinstance(value, int) and abs(value) >= _HUGE_INTEGER:     # possible in hex: 0xffff...
        raise PlantError(f"bad value: a whole number of more than {MAX_YAML_INTEGER_DIGITS} digits", file, path,
                         node.start_mark.line + 1)
    return value


def underflows(text: str, value: float) -> bool:
    """Whether a number written nonzero (1e-400) reads as 0.0."""
    return value == 0.0 and re.search(r"[1-9]", re.split(r"[eE]", text)[0]) is not None


def _plain(value: Any, path: str, file: str, budget: list[int], depth: int) -> Any:
    """A Python value (plant_from_dict) -> the plain values YAML composes to, under the same bounds:
    mappings with text keys, lists (or tuples), text, numbers (complex ones for poles), None."""
    budget[0] -= 1
    if budget[0] < 0:
        raise PlantError(f"the plant holds more than {MAX_YAML_NODES} values", file, path)
    if depth > MAX_NESTING:
        raise PlantError(f"nested more than {MAX_NESTING} levels deep", file, path)
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise PlantError(f"mapping keys must be names (text), got a {type(key).__name__}", file, path)
            if len(key) > MAX_KEY_CHARS:
                raise PlantError(f"a key of {len(key)} characters (keys are names, at most {MAX_KEY_CHARS})",
                                 file, path)
            out[key] = _plain(item, f"{path}.{key}" if path else key, file, budget, depth + 1)
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(item, f"{path}[{i}]", file, budget, depth + 1) for i, item in enumerate(value)]
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        if abs(int(value)) >= _HUGE_INTEGER:
            raise PlantError(f"bad value: a whole number of more than {MAX_YAML_INTEGER_DIGITS} digits", file, path)
        return int(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    if value is None or isinstance(value, (str, bool, complex)):
        return value
    raise PlantError(f"must be text, a number, a list or a mapping, got a {type(value).__name__}", file, path)


# ---------------------------------------------------------------- validation helpers

class _Reader:
    """Typed accessors over the composed YAML that raise located PlantErrors."""

    def __init__(self, file: str, lines: Mapping[str, int], limits: Limits = Limits()):
        self.file = file
        self.lines = lines
        self.limits = limits                            # of the constant expressions in number fields

    def error(self, key: str, message: str) -> PlantError:
        return PlantError(message, self.file, key, line_of(self.lines, key))

    def mapping(self, value: Any, key: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.error(key, f"must be a mapping with keys {', '.join(allowed)}; got {_kind(value)}")
        known = set(allowed)
        for k in value:
            if k not in known:
                near = difflib.get_close_matches(str(k), allowed, n=1)
                hint = f" (did you mean {near[0]!r}?)" if near else f" (allowed: {', '.join(allowed)})"
                raise self.error(f"{key}.{k}" if key else str(k), f"unknown key {quoted(k)}{hint}")
        for k in required:
            if k not in value:
                raise self.error(key, f"missing required key {k!r}")
        return value

    def number(self, value: Any, key: str, positive: bool = False) -> float:
        if isinstance(value, str) and DECIMAL.match(value.strip()):
            text, value = value.strip(), float(value)   # YAML 1.1 reads 1e5 and 6.013e5 as text; 1.2 as numbers
            if math.isinf(value):
                raise self.error(key, f"{shown(text)} is beyond the range of a double (about 1.8e308)")
            if underflows(text, value):
                raise self.error(key, f"{shown(text)} is below the range of a double (about 2.2e-308) and would "
                                      f"read as 0")
        elif isinstance(value, str):                    # a constant expression: pi/4, 2*pi, sqrt(2)/2
            try:
                value = constant_value(value, self.limits)
            except PlantError as exc:
                raise self.error(key, f"must be a number, got {_kind(value)}: {exc.message}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {_kind(value)}")
        if isinstance(value, int) and abs(value) > DOUBLE_MAX:
            raise self.error(key, f"a whole number of about 1e{round(math.log10(abs(value)))} is beyond "
                                  f"the range of a double (about 1.8e308)")
        number = float(value)
        if not math.isfinite(number):
            raise self.error(key, f"must be a finite number, got {value}")
        if number and abs(number) < DOUBLE_MIN:
            raise self.error(key, f"{number!r} is below the range of a double (about 2.2e-308): a subnormal number")
        if positive and number <= 0:
            raise self.error(key, f"must be positive, got {value}")
        return number

    def integer(self, value: Any, key: str, minimum: int, maximum: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise self.error(key, f"must be a whole number >= {minimum}, got {_kind(value)}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"must be a whole number from {minimum} to {maximum}, got {_kind(value)}")
        return value

    def numbers(self, value: Any, key: str) -> tuple[float, ...]:
        if not isinstance(value, list) or not value:
            raise self.error(key, f"must be a non-empty list of numbers, got {_kind(value)}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))

    def complex_numbers(self, value: Any, key: str) -> tuple[complex, ...]:
        if not isinstance(value, list) or not value:
            raise self.error(key, f"must be a non-empty list of numbers (complex as \"-1+2j\"), got {_kind(value)}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool):
                raise self.error(f"{key}[{i}]", f"must be a number, got {v!r}")
            if isinstance(v, (int, float)):
                out.append(complex(self.number(v, f"{key}[{i}]")))
                continue
            try:
                pole = complex(str(v).replace(" ", ""))
            except ValueError:                          # a real pole as a constant expression: -2*pi
                try:
                    pole = complex(constant_value(v, self.limits))
                except PlantError as exc:
                    raise self.error(f"{key}[{i}]", f"{quoted(v)} is not a number (write complex poles as \"-1+2j\"; a "
                                                    f"real one may be a constant expression): {exc.message}") from None
            for part in (pole.real, pole.imag):             # each part a number as number() takes it
                self.number(part, f"{key}[{i}]")
            if not math.hypot(pole.real, pole.imag) <= DOUBLE_MAX / 2:     # pole - conjugate stays a double
                raise self.error(f"{key}[{i}]", f"{quoted(v)} has a magnitude beyond half the range of a double "
                                                f"(about 9e307)")
            out.append(pole)
        return tuple(out)

    def names(self, value: Any, key: str, taken: Mapping[str, str]) -> tuple[str, ...]:
        """A list of names (`states`, `inputs`, `outputs`); an error names the entry, `states[1]`."""
        if not isinstance(value, list) or not value:
            raise self.error(key, f"must be a non-empty list of names, got {_kind(value)}")
        return self.declared(((f"{key}[{i}]", name) for i, name in enumerate(value)), key, taken)

    def declared(self, entries, key: str, taken: Mapping[str, str]) -> tuple[str, ...]:
        """The names of (key, name) `entries`, each usable and new: not in `taken`, nor twice in `key`."""
        out: dict[str, None] = {}       # ordered, and a name is looked up in constant time
        for sub, name in entries:
            if not isinstance(name, str):
                raise self.error(sub, f"must be a name, got {_kind(name)}")
            why = check_name(name)
            if why:
                raise self.error(sub, why)
            if name in taken or name in out:
                where = taken.get(name, key)
                raise self.error(sub, f"duplicate name {quoted(name)} (already declared in {where})")
            out[name] = None
        return tuple(out)


def _count(n: int, noun: str) -> str:
    """`1 input`, `2 inputs`."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, (bool, int, float, str)):
        return quoted(value)
    return {dict: "a mapping", list: "a list"}.get(type(value), type(value).__name__)


# ---------------------------------------------------------------- the plant

def load_plant(path: str | Path, limits: Limits = Limits()) -> PlantSpec:
    """Read, parse and validate a plant file."""
    file = str(path)
    return parse_plant(decode_plant(read_bounded(path, MAX_FILE_BYTES, file), file), file, limits)


def input_files(plant: PlantSpec) -> tuple[Path, ...]:
    """The files reading the plant file of `plant` read: that file and its samples reference's CSV."""
    name = plant.simulation.reference_file if plant.simulation is not None else None
    return (Path(plant.file),) if name is None else (Path(plant.file), reference_path(plant.file, name))


def reference_path(file: str, name: str) -> Path:
    """Where the samples reference `name` of the plant file `file` is: relative to the file's folder."""
    return Path(file).parent / name


def decode_plant(raw: bytes, file: str) -> str:
    """The text of a plant file's bytes (UTF-8), or a PlantError naming the first byte that is not."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PlantError(f"the file is not UTF-8 text (byte {exc.start})", file) from None


def read_bounded(path: str | Path, limit: int, file: str, what: str = "a plant file",
                 error: type[PlantError] = PlantError) -> bytes:
    """The bytes of the regular file at `path`, at most `limit` of them (`error` at `file` otherwise;
    `what` names the kind of file in the message about its size).

    A FIFO, a device (/dev/zero never ends) or a folder is refused before anything is read: the file
    is opened non-blocking (a FIFO without a writer would block the open), checked with fstat, and
    read for at most limit + 1 bytes, so a file that grows while it is read cannot take more.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise error(f"cannot read the file: {exc.strerror}", file) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = {stat.S_IFDIR: "a folder", stat.S_IFIFO: "a FIFO (named pipe)", stat.S_IFCHR: "a character device",
                    stat.S_IFBLK: "a block device"}.get(stat.S_IFMT(mode), "not a regular file")
            raise error(f"cannot read the file: it is {kind}; only regular files are read", file)
        with os.fdopen(fd, "rb", closefd=False) as handle:
            raw = handle.read(limit + 1)
    except OSError as exc:
        raise error(f"cannot read the file: {exc.strerror}", file) from None
    finally:
        os.close(fd)
    if len(raw) > limit:
        raise error(f"the file has more than {limit} bytes (the limit of {what})", file)
    return raw


def parse_plant(text: str, file: str = "<plant>", limits: Limits = Limits()) -> PlantSpec:
    """Parse and validate plant-file text."""
    data, lines = compose_plant(text, file)
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()   # the file's bytes, for load_plant
    return replace(validate_plant(data, lines, file, limits), sha256=digest)


def plant_from_dict(data: Mapping, file: str = "<plant>", limits: Limits = Limits()) -> PlantSpec:
    """Validate a plant given as a mapping with the keys of a plant file, as a file is validated
    (errors name the key; there is no line)."""
    return validate_plant(plain_plant(data, file), {}, file, limits)


def plain_plant(data: Mapping, file: str = "<plant>") -> Any:
    """A mapping given in Python -> the plain values a plant file composes to (compose_plant), under the
    same bounds; what validate_plant reads."""
    return _plain(data, "", file, [MAX_YAML_NODES], 0)


def validate_plant(data: Any, lines: Mapping[str, int], file: str, limits: Limits) -> PlantSpec:
    """The plain values of a plant file -> a PlantSpec; `lines` locates the keys (may be empty)."""
    rd = _Reader(file, lines, limits)
    if not isinstance(data, dict):
        raise rd.error("", f"a plant file is a mapping with keys {', '.join(REQUIRED_KEYS)}; got {_kind(data)}")
    rd.mapping(data, "", TOP_KEYS, REQUIRED_KEYS)

    name = data["name"]
    if not isinstance(name, str) or not NAME_PATTERN.match(name) or len(name) > 40:
        raise rd.error("name", f"must match [a-z][a-z0-9_]* (at most 40 characters; it prefixes every "
                               f"generated C symbol), got {quoted(name)}")
    if keyword.iskeyword(name) or name in sys.stdlib_module_names:
        kind = "a Python keyword" if keyword.iskeyword(name) else "a module of Python's standard library"
        raise rd.error("name", f"{name!r} is {kind}: the generated {name}.py could not be imported as "
                               f"{name}; rename the plant (e.g. {name}_plant)")
    description = data.get("description", "")
    if description is None:
        description = ""
    if not isinstance(description, str):
        raise rd.error("description", f"must be text, got {_kind(description)}")

    taken: dict[str, str] = {}
    states = rd.names(data["states"], "states", taken)
    taken.update({s: "states" for s in states})
    inputs = rd.names(data["inputs"], "inputs", taken)
    taken.update({s: "inputs" for s in inputs})
    outputs = rd.names(data["outputs"], "outputs", taken)
    taken.update({s: "outputs" for s in outputs})
    raw_parameters = data.get("parameters") or {}
    if not isinstance(raw_parameters, dict):
        raise rd.error("parameters", f"must be a mapping name: nominal value, got {_kind(raw_parameters)}")
    parameter_names = rd.declared(((f"parameters.{p}", p) for p in raw_parameters), "parameters", taken)
    parameter_values = {p: rd.number(raw_parameters[p], f"parameters.{p}") for p in parameter_names}

    symbol = {n: sp.Symbol(n, real=True) for n in (*states, *parameter_names)}
    input_symbols = tuple(sp.Symbol(u, real=True) for u in inputs)
    m = len(inputs)
    if len(outputs) != m:
        raise rd.error("outputs", f"a square plant: {_count(m, 'input')} need{'s' if m == 1 else ''} "
                                  f"{_count(m, 'output')}, got {len(outputs)}")

    def expressions(key: str, value: Any, length: int) -> tuple[sp.Expr, ...]:
        if not isinstance(value, list):
            raise rd.error(key, f"must be a list of {length} expressions, got {_kind(value)}")
        if len(value) != length:
            raise rd.error(key, f"must have {length} entries (one per {'state' if key != 'h' else 'output'}), "
                                f"got {len(value)}")
        return tuple(_expression(rd, f"{key}[{i}]", v, symbol, inputs, limits) for i, v in enumerate(value))

    f = expressions("f", data["f"], len(states))
    raw_g = data["g"]
    if isinstance(raw_g, dict):
        rd.mapping(raw_g, "g", inputs, inputs)
        g_columns = tuple(expressions(f"g.{u}", raw_g[u], len(states)) for u in inputs)
    elif m > 1:
        raise rd.error("g", f"must be a mapping with one column of {len(states)} expressions per input "
                            f"({', '.join(f'{u}: [...]' for u in inputs)}), got {_kind(raw_g)}")
    else:
        g_columns = (expressions("g", raw_g, len(states)),)
    g = g_columns[0] if m == 1 else ()
    h = expressions("h", data["h"], len(outputs))

    raw_op = data.get("operating_point") or {}
    rd.mapping(raw_op, "operating_point", states)
    operating_point = {symbol[s]: rd.number(raw_op.get(s, 0.0), f"operating_point.{s}") for s in states}

    internal = None
    if data.get("internal_coordinates") is not None:
        internal = expressions("internal_coordinates", data["internal_coordinates"],
                               len(data["internal_coordinates"]) if isinstance(data["internal_coordinates"], list) else 0)
        if not internal:
            raise rd.error("internal_coordinates", "must list n - r expressions; remove the key to have them found")

    design = _design(rd, data["design"], states, m) if data.get("design") is not None else None
    simulation = None
    if data.get("simulation") is not None:
        simulation = _simulation(rd, data["simulation"], states, m)
        raw_true = data["simulation"].get("plant")
        if raw_true is not None:
            true_plant = _true_plant(rd, raw_true, states, inputs, symbol, input_symbols, taken, limits)
            simulation = replace(simulation, plant=true_plant)

    return PlantSpec(
        file=file, name=name, description=description.strip(),
        states=tuple(symbol[s] for s in states), inputs=input_symbols, outputs=outputs,
        parameters={symbol[p]: v for p, v in parameter_values.items()},
        f=f, g=g, h=h, operating_point=operating_point, internal_coordinates=internal,
        design=design, simulation=simulation, lines=dict(lines), g_columns=g_columns,
    )


def _expression(rd: _Reader, key: str, value: Any, symbol: Mapping[str, sp.Symbol],
                inputs: tuple[str, ...], limits: Limits) -> sp.Expr:
    try:
        return parse_expression(value, symbol, limits)
    except PlantError as exc:
        bad = next((u for u in inputs if isinstance(value, str) and re.search(rf"\b{re.escape(u)}\b", value)), None)
        if bad and "unknown name" in exc.message:
            message = (f"the input {quoted(bad)} may not appear in {key.split('[')[0]}: the plant is "
                       f"x' = f(x) + g(x) u, so f, g and h are functions of states and parameters only")
            raise rd.error(key, message) from None
        raise rd.error(key, exc.message) from None


def _design(rd: _Reader, raw: Any, states: tuple[str, ...], m: int = 1) -> DesignSpec | MimoDesignSpec:
    """The design block; a plant of m > 1 inputs has a MimoDesignSpec (per-output blocks, B_hat m x m)."""
    keys = ("sample_time", "reference_model", "tdc", "tdo", "input_limits", "precision",
            "check_region", "numdiff", "pid")
    rd.mapping(raw, "design", keys, ("sample_time", "reference_model", "tdc", "tdo"))
    sample_time = rd.number(raw["sample_time"], "design.sample_time", positive=True)
    if m > 1:
        return _mimo_design(rd, raw, states, m, sample_time)
    reference_model = _reference_model(rd, raw["reference_model"], "design.reference_model")
    tdc_raw = rd.mapping(raw["tdc"], "design.tdc", ("b_hat", "delay"), ("b_hat", "delay"))
    tdc = TdcSpec(b_hat=rd.number(tdc_raw["b_hat"], "design.tdc.b_hat"),
                  delay=rd.number(tdc_raw["delay"], "design.tdc.delay", positive=True))
    tdo = _tdo(rd, raw["tdo"], "design.tdo")
    input_limits = None
    if raw.get("input_limits") is not None:
        input_limits = _low_high(rd, raw["input_limits"], "design.input_limits")
    return DesignSpec(sample_time=sample_time, reference_model=reference_model, tdc=tdc, tdo=tdo,
                      input_limits=input_limits, precision=_precision(rd, raw), check_region=_check_region(rd, raw, states),
                      numdiff_cutoff=_numdiff_cutoff(rd, raw),
                      pid=None if raw.get("pid") is None else _pid(rd, raw["pid"], "design.pid"))


def _mimo_design(rd: _Reader, raw: dict, states: tuple[str, ...], m: int, sample_time: float) -> MimoDesignSpec:
    """The design block of a square plant with m inputs (docs/mimo.md)."""
    models = _per_output(rd, raw["reference_model"], "design.reference_model", m, _reference_model)
    tdc_raw = rd.mapping(raw["tdc"], "design.tdc", ("b_hat", "delay"), ("b_hat", "delay"))
    b_hat = _b_hat(rd, tdc_raw["b_hat"], "design.tdc.b_hat", m)
    tdc_delay = rd.number(tdc_raw["delay"], "design.tdc.delay", positive=True)
    observers = _per_output(rd, raw["tdo"], "design.tdo", m, _tdo)
    input_limits = None
    if raw.get("input_limits") is not None:
        input_limits = _low_high_per_input(rd, raw["input_limits"], "design.input_limits", m)
    return MimoDesignSpec(sample_time=sample_time,
                          channels=tuple(ChannelSpec(model, tdo) for model, tdo in zip(models, observers)),
                          b_hat=b_hat, tdc_delay=tdc_delay, input_limits=input_limits, precision=_precision(rd, raw),
                          check_region=_check_region(rd, raw, states), numdiff_cutoff=_numdiff_cutoff(rd, raw),
                          pid=None if raw.get("pid") is None else _per_output(rd, raw["pid"], "design.pid", m, _pid))


def _per_output(rd: _Reader, value: Any, key: str, m: int, read) -> tuple:
    """One block for every output, or a list of m blocks (one per output, in `outputs` order)."""
    if not isinstance(value, list):
        return (read(rd, value, key),) * m
    if len(value) != m:
        raise rd.error(key, f"must be one block for every output or a list of {m} blocks (one per output), "
                            f"got a list of {len(value)}")
    return tuple(read(rd, block, f"{key}[{i}]") for i, block in enumerate(value))


def _reference_model(rd: _Reader, raw: Any, key: str) -> ReferenceModelSpec:
    rm = rd.mapping(raw, key, ("coefficients", "poles", "gain"))
    if ("coefficients" in rm) == ("poles" in rm):
        raise rd.error(key, "give either coefficients or poles (exactly one of them)")
    return ReferenceModelSpec(
        coefficients=rd.numbers(rm["coefficients"], f"{key}.coefficients") if "coefficients" in rm else None,
        poles=rd.complex_numbers(rm["poles"], f"{key}.poles") if "poles" in rm else None,
        gain=rd.number(rm["gain"], f"{key}.gain") if "gain" in rm else None,
    )


def _tdo(rd: _Reader, raw: Any, key: str) -> TdoSpec:
    tdo_raw = rd.mapping(raw, key, ("gains", "poles", "alpha", "delay"), ("alpha", "delay"))
    if ("gains" in tdo_raw) == ("poles" in tdo_raw):
        raise rd.error(key, "give either gains or poles (exactly one of them)")
    return TdoSpec(
        gains=rd.numbers(tdo_raw["gains"], f"{key}.gains") if "gains" in tdo_raw else None,
        poles=rd.complex_numbers(tdo_raw["poles"], f"{key}.poles") if "poles" in tdo_raw else None,
        alpha=rd.number(tdo_raw["alpha"], f"{key}.alpha"),
        delay=rd.number(tdo_raw["delay"], f"{key}.delay", positive=True),
    )


def _pid(rd: _Reader, raw: Any, key: str) -> PidSpec:
    p = rd.mapping(raw, key, ("kp", "ki", "kd", "cutoff"), ("kp",))
    return PidSpec(kp=rd.number(p["kp"], f"{key}.kp"), ki=rd.number(p.get("ki", 0.0), f"{key}.ki"),
                   kd=rd.number(p.get("kd", 0.0), f"{key}.kd"),
                   cutoff=rd.number(p.get("cutoff", 1000.0), f"{key}.cutoff", positive=True))


def _b_hat(rd: _Reader, value: Any, key: str, m: int) -> tuple[tuple[float, ...], ...]:
    """B_hat as m rows of m numbers: a list of rows, or a list of m numbers (its diagonal); it must be
    invertible in double precision, since the law applies B_hat^-1."""
    shape = f"{m} x {m}: a list of {m} rows of {m} numbers, or a list of {m} numbers (its diagonal)"
    if not isinstance(value, list) or len(value) != m:
        got = f"a list of {len(value)}" if isinstance(value, list) else _kind(value)
        raise rd.error(key, f"must be {shape}; got {got}")
    if not any(isinstance(row, list) for row in value):
        diagonal = [rd.number(v, f"{key}[{i}]") for i, v in enumerate(value)]
        rows = tuple(tuple(d if i == j else 0.0 for j in range(m)) for i, d in enumerate(diagonal))
    elif all(isinstance(row, list) for row in value):
        for i, row in enumerate(value):
            if len(row) != m:
                raise rd.error(f"{key}[{i}]", f"row {i + 1} of b_hat has {_count(len(row), 'number')}; b_hat is {m} x {m}")
        rows = tuple(tuple(rd.number(v, f"{key}[{i}][{j}]") for j, v in enumerate(row)) for i, row in enumerate(value))
    else:
        raise rd.error(key, f"must be {shape}; not a mix of rows and numbers")
    matrix = np.array(rows)
    scale = np.max(np.abs(matrix))
    condition = np.linalg.cond(matrix / scale) if scale > 0 else math.inf    # scaled: no overflow near 1e308
    if not condition <= MAX_B_HAT_CONDITION:
        how = "det = 0" if not condition < math.inf or np.linalg.det(matrix / scale) == 0 else \
            f"condition number {condition:.3g} > {MAX_B_HAT_CONDITION:.0e}: singular in double precision"
        raise rd.error(key, f"is singular ({how}); the controller needs B_hat^-1. Give b_hat near the decoupling "
                            f"matrix b(x) at the operating point (iol-gen analyze shows it)")
    with np.errstate(over="ignore"):
        finite = np.all(np.isfinite(np.linalg.inv(matrix)))
    if not finite:
        raise rd.error(key, "B_hat^-1 has entries beyond the range of a double (b_hat is too small)")
    return rows


def _low_high(rd: _Reader, value: Any, key: str) -> tuple[float, float]:
    """A [low, high] pair with low < high."""
    pair = rd.numbers(value, key)
    if len(pair) != 2 or not pair[0] < pair[1]:
        raise rd.error(key, f"must be [low, high] with low < high, got {list(pair)}")
    return pair[0], pair[1]


def _low_high_per_input(rd: _Reader, value: Any, key: str, m: int) -> tuple[tuple[float, float], ...]:
    """One [low, high] pair per input (m of them, in `inputs` order)."""
    if not isinstance(value, list) or len(value) != m or not any(isinstance(pair, list) for pair in value):
        got = f"a list of {len(value)}" if isinstance(value, list) else _kind(value)
        if isinstance(value, list) and not any(isinstance(pair, list) for pair in value):
            got += " numbers"
        raise rd.error(key, f"must be one [low, high] pair per input, {m} of them ([[low, high], ...]); got {got}")
    for i, pair in enumerate(value):
        if not isinstance(pair, list):
            raise rd.error(f"{key}[{i}]", f"must be a [low, high] pair (input {i + 1}'s limits), got {_kind(pair)}")
    return tuple(_low_high(rd, pair, f"{key}[{i}]") for i, pair in enumerate(value))


def _precision(rd: _Reader, raw: dict) -> str:
    precision = raw.get("precision", "double")
    if precision not in ("double", "float"):
        raise rd.error("design.precision", f"must be double or float, got {quoted(precision)}")
    return precision


def _check_region(rd: _Reader, raw: dict, states: tuple[str, ...]) -> dict[str, tuple[float, float]] | None:
    if raw.get("check_region") is None:
        return None
    region = rd.mapping(raw["check_region"], "design.check_region", states)
    check_region = {}
    for s, bounds in region.items():
        pair = rd.numbers(bounds, f"design.check_region.{s}")
        if len(pair) != 2 or pair[0] > pair[1]:
            raise rd.error(f"design.check_region.{s}", f"must be [low, high] with low <= high, got {list(pair)}")
        if math.isinf(pair[1] - pair[0]):
            raise rd.error(f"design.check_region.{s}", f"[{pair[0]:g}, {pair[1]:g}] is wider than the range of "
                                                      f"a double (high - low must be at most about 1.8e308)")
        check_region[s] = (pair[0], pair[1])
    return check_region


def _numdiff_cutoff(rd: _Reader, raw: dict) -> float:
    if raw.get("numdiff") is None:
        return 100.0
    nd = rd.mapping(raw["numdiff"], "design.numdiff", ("cutoff",))
    return rd.number(nd["cutoff"], "design.numdiff.cutoff", positive=True) if "cutoff" in nd else 100.0


def _simulation(rd: _Reader, raw: Any, states: tuple[str, ...], m: int = 1) -> SimulationSpec:
    keys = ("duration", "initial_state", "reference", "noise", "integrator", "substeps", "plant")
    rd.mapping(raw, "simulation", keys, ("duration",))
    duration = rd.number(raw["duration"], "simulation.duration", positive=True)
    initial = rd.mapping(raw.get("initial_state") or {}, "simulation.initial_state", states)
    initial_state = {s: rd.number(v, f"simulation.initial_state.{s}") for s, v in initial.items()}
    reference = _reference(rd, raw.get("reference") or {"kind": "step", "value": 1.0}, m)
    noise = rd.mapping(raw.get("noise") or {}, "simulation.noise", ("kind", "amplitude", "seed"))
    noise_kind = noise.get("kind", "uniform")
    if noise_kind not in ("uniform", "gaussian"):
        raise rd.error("simulation.noise.kind", f"must be uniform or gaussian, got {quoted(noise_kind)}")
    amplitude = rd.number(noise.get("amplitude", 0.0), "simulation.noise.amplitude")
    if not 0 <= amplitude <= MAX_NOISE_AMPLITUDE:
        raise rd.error("simulation.noise.amplitude", f"must be from 0 to {MAX_NOISE_AMPLITUDE:.4g} (the noise spans "
                                                     f"[-A, A], which a double must hold), got {amplitude:g}")
    seed = rd.integer(noise.get("seed", 0), "simulation.noise.seed", 0)
    integrator = raw.get("integrator", "rk4")            # the compiled loop (toolchain/fastloop.py); cvodes: the reference
    if integrator not in ("cvodes", "rk4"):
        raise rd.error("simulation.integrator", f"must be cvodes or rk4, got {quoted(integrator)}")
    substeps = rd.integer(raw.get("substeps", 10), "simulation.substeps", 1, MAX_SUBSTEPS)
    return SimulationSpec(duration=duration, initial_state=initial_state, noise_kind=noise_kind,
                          noise_amplitude=amplitude, noise_seed=seed, integrator=integrator, substeps=substeps,
                          **reference)


def _reference(rd: _Reader, raw: Any, m: int = 1) -> dict[str, Any]:
    """simulation.reference -> the SimulationSpec fields of the command (reference_kind, ...); for m > 1
    outputs each number is a tuple of m (one number in the file applies to every output)."""
    key = "simulation.reference"
    if not isinstance(raw, dict):
        raise rd.error(key, f"must be a mapping with keys kind, and the kind's own; got {_kind(raw)}")
    kind = raw.get("kind", "step")
    if not isinstance(kind, str) or kind not in REFERENCE_KEYS:
        raise rd.error(f"{key}.kind", f"must be one of {', '.join(REFERENCE_KEYS)}, got {_kind(kind)}")
    allowed, required = REFERENCE_KEYS[kind]
    for name in raw:
        if name not in allowed:
            owners = [other for other, (keys, _) in REFERENCE_KEYS.items() if name in keys]
            hint = f" (a key of {' and '.join(owners)})" if owners else ""
            raise rd.error(f"{key}.{name}", f"unknown key {quoted(name)} for a {kind} reference{hint}; "
                                            f"a {kind} has {', '.join(allowed)}")
    for name in required:
        if name not in raw:
            raise rd.error(key, f"a {kind} reference needs {', '.join(required)}; {name!r} is missing")

    def number(name: str, default: Any = None, positive: bool = False) -> float | tuple[float, ...]:
        value, sub = raw.get(name, default), f"{key}.{name}"
        if m == 1:
            return rd.number(value, sub, positive)
        if not isinstance(value, list):
            return (rd.number(value, sub, positive),) * m
        if len(value) != m:
            raise rd.error(sub, f"must be one number for every output or a list of {m} (one per output), "
                                f"got a list of {len(value)}")
        return tuple(rd.number(v, f"{sub}[{i}]", positive) for i, v in enumerate(value))

    zero = 0.0 if m == 1 else (0.0,) * m
    out: dict[str, Any] = {"reference_kind": kind, **dict.fromkeys(REFERENCE_NUMBERS, zero)}
    if kind == "step":
        out["reference_value"] = number("value", 1.0)
        out["reference_time"] = number("time", 0.0)
        times = out["reference_time"] if m > 1 else (out["reference_time"],)
        if min(times) < 0:
            raise rd.error(f"{key}.time", f"must be >= 0 (the run starts at t = 0), got "
                                          f"{', '.join(f'{t:g}' for t in times)}")
    elif kind == "ramp":
        out["reference_slope"] = number("slope")
    elif kind == "sine":
        out["reference_amplitude"] = number("amplitude")
        out["reference_frequency"] = number("frequency", positive=True)
    elif kind == "square":
        out["reference_amplitude"] = number("amplitude")
        out["reference_period"] = number("period", positive=True)
    else:
        out["reference_file"] = raw["file"]
        out["reference_samples"] = _reference_samples(rd, raw["file"], f"{key}.file", m)
    return out


def _encodable_path(name: str) -> bool:
    """Whether `name` can be a path here: the file system's encoding holds it (a lone surrogate it cannot)."""
    try:
        os.fsencode(name)
    except UnicodeEncodeError:
        return False
    return True


def _reference_samples(rd: _Reader, name: Any, key: str, m: int = 1) -> tuple[tuple[float, ...], ...]:
    """The rows (t, r) of the CSV `name` (relative to the plant file's folder): a regular file of at most
    MAX_REFERENCE_FILE_BYTES, UTF-8, one `t, r` pair a line (`t, r1, ..., rm` for m outputs), optionally a
    header line first; every number finite, t increasing, the first t at most 0. Errors are at `key`,
    naming the CSV's own line."""
    labels = ("t", "r") if m == 1 else ("t", *(f"r{i + 1}" for i in range(m)))
    columns = ", ".join(labels)
    if not isinstance(name, str) or not name.strip():
        raise rd.error(key, f"must be the name of a CSV file of {columns} rows, got {_kind(name)}")
    if "\0" in name or not _encodable_path(name):
        raise rd.error(key, f"{quoted(name)} cannot name a file: it holds a NUL character or a lone surrogate, "
                            "which no path can hold")
    path = reference_path(rd.file, name)
    try:
        raw = read_bounded(path, MAX_REFERENCE_FILE_BYTES, name, "a reference file")
        text = raw.decode("utf-8")
    except PlantError as exc:
        raise rd.error(key, f"{shown(name)}: {exc.message}") from None
    except UnicodeDecodeError as exc:
        raise rd.error(key, f"{shown(name)}: not UTF-8 text (byte {exc.start})") from None
    rows: list[tuple[float, ...]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = [part.strip() for part in line.split(",")]
        if fields == [""]:
            continue
        where = f"{shown(name)} line {number}"
        if len(fields) != len(labels):
            raise rd.error(key, f"{where}: {len(fields)} fields; each line is {columns}")
        if not rows and not any(DECIMAL.match(part) for part in fields):
            continue                                                # a header: t, r
        t, *r = (_csv_number(rd, key, where, label, part) for label, part in zip(labels, fields))
        if rows and not t > rows[-1][0]:
            raise rd.error(key, f"{where}: t = {t:g} does not come after the line before (t = {rows[-1][0]:g}); "
                                f"t must increase")
        rows.append((t, *r))
    if not rows:
        raise rd.error(key, f"{shown(name)}: no {columns} rows")
    if rows[0][0] > 0:
        raise rd.error(key, f"{shown(name)}: the first t is {rows[0][0]:g}; the command must be given from t = 0 on "
                            f"(a first row at t <= 0)")
    return tuple(rows)


def _csv_number(rd: _Reader, key: str, where: str, label: str, text: str) -> float:
    """One number of the reference CSV, finite and a double."""
    if not DECIMAL.match(text):
        raise rd.error(key, f"{where}: {label} = {quoted(text)} is not a number")
    value = float(text)
    if math.isinf(value):
        raise rd.error(key, f"{where}: {label} = {shown(text)} is beyond the range of a double (about 1.8e308)")
    if underflows(text, value) or (value and abs(value) < DOUBLE_MIN):
        raise rd.error(key, f"{where}: {label} = {shown(text)} is below the range of a double (about 2.2e-308)")
    return value


def _true_plant(rd: _Reader, raw: Any, states: tuple[str, ...], inputs: tuple[str, ...],
                symbol: Mapping[str, sp.Symbol], input_symbols: tuple[sp.Symbol, ...], taken: Mapping[str, str],
                limits: Limits) -> TruePlantSpec:
    key = "simulation.plant"
    rd.mapping(raw, key, ("f", "parameters", "input_limits", "end_stops", "quantization"))
    raw_parameters = raw.get("parameters") or {}
    if not isinstance(raw_parameters, dict):
        raise rd.error(f"{key}.parameters", f"must be a mapping name: value, got {_kind(raw_parameters)}")
    local = dict(symbol)
    parameters: dict[sp.Symbol, float] = {}
    for name, value in raw_parameters.items():
        sub = f"{key}.parameters.{name}"
        why = check_name(name) if isinstance(name, str) else f"{quoted(name)} is not a name"
        if why:
            raise rd.error(sub, why)
        if taken.get(name) in ("states", "inputs", "outputs"):
            raise rd.error(sub, f"{quoted(name)} is already declared in {taken[name]}")
        local.setdefault(name, sp.Symbol(name, real=True))
        parameters[local[name]] = rd.number(value, sub)
    local.update(zip(inputs, input_symbols))           # f may use every input (non-affine)
    if "f" in raw:
        value = raw["f"]
        if not isinstance(value, list) or len(value) != len(states):
            raise rd.error(f"{key}.f", f"must be a list of {len(states)} expressions (one per state), "
                                       f"got {_kind(value)}")
        f = []
        for i, text in enumerate(value):
            try:
                f.append(parse_expression(text, local, limits))
            except PlantError as exc:
                raise rd.error(f"{key}.f[{i}]", exc.message) from None
        f = tuple(f)
    else:
        f = ()
    input_limits = None
    if raw.get("input_limits") is not None and len(inputs) > 1:
        input_limits = _low_high_per_input(rd, raw["input_limits"], f"{key}.input_limits", len(inputs))
    elif raw.get("input_limits") is not None:
        input_limits = _low_high(rd, raw["input_limits"], f"{key}.input_limits")
    stops = []
    state_names = set(states)
    for i, stop in enumerate(raw.get("end_stops") or []):
        sub = f"{key}.end_stops[{i}]"
        rd.mapping(stop, sub, ("state", "rate", "limits"), ("state", "limits"))
        for part in ("state", "rate"):
            if part in stop and not (isinstance(stop[part], str) and stop[part] in state_names):
                raise rd.error(f"{sub}.{part}", f"must be one of the states {', '.join(states)}, got {quoted(stop[part])}")
        pair = rd.numbers(stop["limits"], f"{sub}.limits")
        if len(pair) != 2 or not pair[0] < pair[1]:
            raise rd.error(f"{sub}.limits", f"must be [low, high] with low < high, got {list(pair)}")
        stops.append(EndStop(symbol[stop["state"]], symbol[stop["rate"]] if "rate" in stop else None,
                             pair[0], pair[1]))
    quantization = None
    if raw.get("quantization") is not None:
        quantization = rd.number(raw["quantization"], f"{key}.quantization", positive=True)
    return TruePlantSpec(f=f, parameters=parameters, input_limits=input_limits, end_stops=tuple(stops),
                         quantization=quantization)


# ---------------------------------------------------------------- blocks as a plant file writes them

def design_block(design: DesignSpec | MimoDesignSpec) -> dict:
    """The design block in the plant file's form (reading it back gives `design`). A MIMO design writes one
    reference_model, tdo and pid block where every output has the same, else a list of them."""
    if isinstance(design, MimoDesignSpec):
        block = {
            "sample_time": design.sample_time,
            "reference_model": _one_or_list([_reference_model_block(c.reference_model) for c in design.channels]),
            "tdc": {"b_hat": [list(row) for row in design.b_hat], "delay": design.tdc_delay},
            "tdo": _one_or_list([_tdo_block(c.tdo) for c in design.channels]),
            "input_limits": None if design.input_limits is None else [list(pair) for pair in design.input_limits],
            **_shared_design_block(design),
            "pid": None if design.pid is None else _one_or_list([_pid_block(pid) for pid in design.pid]),
        }
        return _given(**block)
    block = {
        "sample_time": design.sample_time,
        "reference_model": _reference_model_block(design.reference_model),
        "tdc": {"b_hat": design.tdc.b_hat, "delay": design.tdc.delay},
        "tdo": _tdo_block(design.tdo),
        "input_limits": _listed(design.input_limits),
        **_shared_design_block(design),
        "pid": None if design.pid is None else _pid_block(design.pid),
    }
    return _given(**block)


def _shared_design_block(design: DesignSpec | MimoDesignSpec) -> dict:
    """precision, check_region and numdiff, the same for a SISO and a MIMO design."""
    return {"precision": design.precision,
            "check_region": None if design.check_region is None else
            {state: list(bounds) for state, bounds in design.check_region.items()},
            "numdiff": {"cutoff": design.numdiff_cutoff}}


def _reference_model_block(model: ReferenceModelSpec) -> dict:
    return _given(coefficients=_listed(model.coefficients), poles=_pole_texts(model.poles), gain=model.gain)


def _tdo_block(tdo: TdoSpec) -> dict:
    return _given(gains=_listed(tdo.gains), poles=_pole_texts(tdo.poles), alpha=tdo.alpha, delay=tdo.delay)


def _pid_block(pid: PidSpec) -> dict:
    return {"kp": pid.kp, "ki": pid.ki, "kd": pid.kd, "cutoff": pid.cutoff}


def _one_or_list(blocks: list[dict]) -> dict | list[dict]:
    """One block when every output has the same, else the list (one per output)."""
    return blocks[0] if all(block == blocks[0] for block in blocks) else blocks


def simulation_block(simulation: SimulationSpec) -> dict:
    """The simulation block in the plant file's form, without `plant` (the simulated plant's own model)."""
    return {
        "duration": simulation.duration,
        "initial_state": dict(simulation.initial_state),
        "reference": reference_block(simulation),
        "noise": {"kind": simulation.noise_kind, "amplitude": simulation.noise_amplitude,
                  "seed": simulation.noise_seed},
        "integrator": simulation.integrator,
        "substeps": simulation.substeps,
    }


def reference_block(simulation: SimulationSpec) -> dict:
    """simulation.reference in the plant file's form: the kind and its own keys (a step's time when not 0);
    a MIMO command's numbers as lists, one per output."""
    kind = simulation.reference_kind
    value = {name: list(v) if isinstance(v, tuple) else v
             for name in REFERENCE_NUMBERS for v in [getattr(simulation, name)]}
    keys = {"step": {"value": value["reference_value"],
                     "time": value["reference_time"] if np.any(simulation.reference_time) else None},
            "ramp": {"slope": value["reference_slope"]},
            "sine": {"amplitude": value["reference_amplitude"], "frequency": value["reference_frequency"]},
            "square": {"amplitude": value["reference_amplitude"], "period": value["reference_period"]},
            "samples": {"file": simulation.reference_file}}[kind]
    return _given(kind=kind, **keys)


def channel_simulation(simulation: SimulationSpec, i: int) -> SimulationSpec:
    """Output i's command as a SISO-shaped SimulationSpec: each reference number its i-th entry, the
    samples' rows (t, r_i). The rest (duration, noise, simulation.plant) is the whole plant's, unchanged.
    A SISO simulation is its own view of output 0."""
    if not isinstance(simulation.reference_value, tuple):
        if i != 0:
            raise IndexError(f"a single-output simulation has output 0 only, not {i}")
        return simulation
    return replace(simulation, **{name: getattr(simulation, name)[i] for name in REFERENCE_NUMBERS},
                   reference_samples=tuple((row[0], row[1 + i]) for row in simulation.reference_samples))


def with_blocks(plant: PlantSpec, design: Mapping | None, simulation: Mapping | None,
                changed: tuple[str, ...] = ()) -> PlantSpec:
    """`plant` with new design and simulation blocks (plant-file mappings, None for none), validated as
    a file's are; `simulation.plant` is kept. The keys in `changed` (`design.tdc.b_hat`) no longer come
    from the file: their errors carry no line, and the plant no longer has the text's sha256."""
    def moved(key: str) -> bool:
        return any(key == path or key.startswith((f"{path}.", f"{path}[")) for path in changed)
    lines = {key: None if moved(key) else line for key, line in plant.lines.items()}
    lines.update(dict.fromkeys(changed))
    rd = _Reader(plant.file, lines)
    names, m = tuple(s.name for s in plant.states), len(plant.inputs)
    budget = [MAX_YAML_NODES]
    new_design = None if design is None else _design(rd, _plain(design, "design", plant.file, budget, 1), names, m)
    new_simulation = None
    if simulation is not None:
        new_simulation = _simulation(rd, _plain(simulation, "simulation", plant.file, budget, 1), names, m)
        new_simulation = replace(new_simulation, plant=plant.simulation.plant if plant.simulation else None)
    return replace(plant, design=new_design, simulation=new_simulation, lines=lines,
                   sha256=None if changed else plant.sha256)     # changed: no longer the text read


def _given(**values: Any) -> dict:
    return {key: value for key, value in values.items() if value is not None}


def _listed(values: tuple | None) -> list | None:
    return None if values is None else list(values)


def _pole_texts(poles: tuple[complex, ...] | None) -> list | None:
    """Real poles as numbers, complex ones as "-1.0+2.0j" (exact: repr of each part)."""
    if poles is None:
        return None
    return [p.real if p.imag == 0 else f"{p.real!r}{'+' if p.imag > 0 else '-'}{abs(p.imag)!r}j" for p in poles]
