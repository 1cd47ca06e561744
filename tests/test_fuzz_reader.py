"""Property-based and adversarial tests of the plant reader: no plant text crashes it, hangs it or exhausts
memory; the only failure allowed is the tool's own PlantError, naming the file and, where the key stands in
the file, that key and its line. Budgets: tests/conftest.py (IOL_GEN_FUZZ=1 for many more examples)."""
from __future__ import annotations

import json
import signal
from contextlib import contextmanager
from typing import Iterator

import pytest
import yaml
from hypothesis import given, settings, strategies as st

from toolchain.analysis import analyze
from toolchain.errors import PlantError
from toolchain.expr import Limits
from toolchain.spec import MAX_FILE_BYTES, load_plant, parse_plant, plant_from_dict

from conftest import MINIMAL, PLANTS

FILE = "fuzz.yaml"
BUDGET = settings().max_examples          # from the loaded profile: 200 in make test, 5000 in make fuzz
READ_SECONDS = 2.0                        # CPU seconds one plant text may take to read


# ----------------------------------------------------------------------------- the checks

class _Hang(BaseException):
    """Raised by the watchdog inside the code under test (a BaseException: no `except Exception` eats it)."""


@contextmanager
def cpu_time_bound(seconds: float, on_expiry: Exception | None = None) -> Iterator[None]:
    """Fail when the body uses more than `seconds` of CPU time: a hang (or raise `on_expiry` instead).
    The timer is ITIMER_VIRTUAL (SIGVTALRM), so it does not disturb the analysis's own SIGALRM limit. It
    fires again every 0.1 s and a flag remembers that it fired: SymPy has bare `except:` clauses that
    swallow one exception, and a body that ends late still fails."""
    expired = []

    def expire(signum, frame):
        expired.append(True)
        raise _Hang()

    previous = signal.signal(signal.SIGVTALRM, expire)
    signal.setitimer(signal.ITIMER_VIRTUAL, seconds, 0.1)
    try:
        yield
    except _Hang:
        pass
    finally:
        signal.setitimer(signal.ITIMER_VIRTUAL, 0)
        signal.signal(signal.SIGVTALRM, previous)
    if expired:
        if on_expiry is not None:
            raise on_expiry
        raise AssertionError(f"still running after {seconds} s of CPU time: a hang")


def yaml_lines(text: str) -> dict[str, set[int]] | None:
    """Key path ('design.tdc.delay', 'f[1]') -> the lines where the key or its value stands, read with
    PyYAML's composer on its own (not through the reader). None when the text is not YAML."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except (yaml.YAMLError, RecursionError):
        return None
    lines: dict[str, set[int]] = {}
    if root is None:
        return lines
    stack = [("", root)]
    budget = 200_000                      # aliases are followed: an alias bomb stops here
    while stack and budget > 0:
        budget -= 1
        path, node = stack.pop()
        lines.setdefault(path, set()).add(node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                name = key.value if isinstance(key, yaml.ScalarNode) else "?"     # keys as written
                sub = f"{path}.{name}" if path else name
                lines.setdefault(sub, set()).update({key.start_mark.line + 1, value.start_mark.line + 1})
                stack.append((sub, value))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend((f"{path}[{i}]", item) for i, item in enumerate(node.value))
    return lines


def assert_located(err: PlantError, text: str) -> None:
    """The error names the file; a key that stands in the file comes with one of its lines."""
    assert err.file == FILE and str(err).startswith(FILE), str(err)
    assert err.message.strip(), "an empty message"
    lines = yaml_lines(text)
    if lines is None or not err.key:
        return                            # the YAML itself, or the file as a whole
    if "alias bomb" in err.message:
        return                            # the key is a path through expanded aliases
    assert err.key in lines, f"error names a key that is not in the file: {err}"
    assert err.line in lines[err.key], f"line {err.line} is not where {err.key} stands ({lines[err.key]}): {err}"


def check(text: str, analyse: bool = False) -> None:
    """Read (and analyse) `text`: success, or a located PlantError, within the time bound."""
    try:
        with cpu_time_bound(READ_SECONDS * (5 if analyse else 1)):
            plant = parse_plant(text, FILE)
            if analyse:
                analyze(plant)
    except PlantError as err:
        assert_located(err, text)


def flow(value: object) -> str:
    """One YAML value in flow style, on one line; a string double-quoted (JSON's quoting is YAML's), so that
    it stays one value inside a flow list even with a comma in it."""
    if isinstance(value, str):
        return json.dumps(value)
    return yaml.safe_dump(value, default_flow_style=True, width=10**9).strip().removesuffix("...").strip()


# ----------------------------------------------------------------------------- strategies

NAMES = st.one_of(
    st.sampled_from(["x1", "x2", "u", "y", "m", "I", "E", "S", "N", "Q", "beta", "gamma", "lambda", "sin",
                     "pi", "oo", "zoo", "nan", "q", "_x", "x_", "1x", "E1", "if", "match", "None", "True",
                     "__import__", "ö", "x\u00b2", "ｘ", "a" * 200, ""]),
    st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True),
    st.text(max_size=6))
NUMBER_TEXT = st.one_of(
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["0", "0.0", "-0.0", "1e308", "1.8e308", "1e-320", "4.9e-324", "1e-400", "1_000", "0x1f",
                     "0o17", "0b101", "1j", "2.5e+3", ".5", "5.", "1" + "0" * 300, "9" * 4000]))
ATOMS = st.one_of(NAMES, NUMBER_TEXT, st.just("pi"))


@st.composite
def expressions(draw, depth=0):
    """Text that is, or is close to, a plant expression: any operator, any name, any call."""
    if depth > 3 or draw(st.booleans()):
        return draw(ATOMS)
    kind = draw(st.sampled_from(["bin", "bin", "call", "unary", "junk", "power"]))
    if kind == "bin":
        op = draw(st.sampled_from(["+", "-", "*", "/", "**", "//", "%", "@", "<", "and", ".", "if 1 else"]))
        return f"({draw(expressions(depth + 1))}){op}({draw(expressions(depth + 1))})"
    if kind == "power":
        exponent = draw(st.sampled_from(["2", "64", "65", "-64", "-65", "0.5", "1/3", "-1", "0", "x1",
                                         "10**10", "1e300", "2**6"]))
        return f"({draw(expressions(depth + 1))})**{exponent}"
    if kind == "call":
        fn = draw(st.sampled_from(["sin", "cos", "atan2", "sqrt", "log", "abs", "sign", "exp", "tanh", "eval",
                                   "open", "x1", "sin.__class__", "(lambda: 1)"]))
        args = draw(st.lists(expressions(depth + 1), max_size=3))
        keyword = draw(st.sampled_from(["", "", "", "x=1", "*x1", "**x1"]))
        return f"{fn}({', '.join([*args, keyword] if keyword else args)})"
    if kind == "unary":
        return f"{draw(st.sampled_from(['-', '+', '~', 'not ']))}{draw(expressions(depth + 1))}"
    return draw(st.text(max_size=12))


YAML_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8), NUMBER_TEXT,
              st.integers(-10**400, 10**400)),
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(st.text(max_size=6), children, max_size=4)),
    max_leaves=12)

KEYS = ["name", "states", "inputs", "outputs", "parameters", "f", "g", "h", "operating_point",
        "internal_coordinates", "design", "simulation", "extra"]

FULL_PLANT = (PLANTS / "third_order.yaml").read_text() + """\
parameters: {m: 0.5, I: 2}
operating_point: {x1: 0, x2: 0}
"""


def _paths(value: object, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a nested YAML value (dict keys and list indices)."""
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutated_plants(draw):
    """A full, valid plant file with one to three values replaced, keys deleted or unknown keys added,
    written block-style so that every key has a line of its own."""
    data = yaml.safe_load(FULL_PLANT)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        path = draw(st.sampled_from(paths))
        parent = data
        for step in path[:-1]:
            parent = parent[step]
        action = draw(st.sampled_from(["replace", "replace", "expression", "delete", "add"]))
        if action == "replace":
            parent[path[-1]] = draw(YAML_VALUES)
        elif action == "expression":
            parent[path[-1]] = draw(expressions())
        elif action == "delete":
            if isinstance(parent, dict):
                del parent[path[-1]]
            else:
                parent.pop(path[-1])
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["colour", "sample_tiem", "gains", "delay", "x1", "kind"]))] = draw(YAML_VALUES)
    return yaml.safe_dump(data, sort_keys=False, width=10**9)


# ----------------------------------------------------------------------------- fuzzing

@settings(max_examples=3 * BUDGET)
@given(st.dictionaries(st.sampled_from(KEYS), YAML_VALUES, max_size=8))
def test_yaml_shapes(data):
    check(yaml.safe_dump(data))


@settings(max_examples=2 * BUDGET)
@given(st.text(max_size=200))
def test_arbitrary_text(text):
    check(text)


@settings(max_examples=3 * BUDGET)
@given(mutated_plants())
def test_mutated_plant_files(text):
    check(text)


@settings(max_examples=2 * BUDGET)
@given(st.lists(NAMES, min_size=1, max_size=4), st.lists(NAMES, max_size=2), st.lists(NAMES, max_size=3))
def test_names(states, inputs, parameters):
    text = (f"name: demo\nstates: {flow(states)}\ninputs: {flow(inputs)}\noutputs: [y]\n"
            f"parameters: {flow({p: 1 for p in parameters})}\n"
            f"f: {flow(states)}\ng: {flow([1] * len(states))}\nh: {flow(states[:1])}\n")
    check(text)


@settings(max_examples=2 * BUDGET)
@given(st.one_of(NUMBER_TEXT, st.integers(-10**400, 10**400), st.floats(), YAML_VALUES), st.sampled_from(
    ["parameters.m", "operating_point.x1", "design.sample_time", "design.tdc.b_hat", "design.tdc.delay",
     "design.tdo.alpha", "design.tdo.gains", "design.input_limits", "design.reference_model.coefficients",
     "simulation.duration", "simulation.noise.seed", "simulation.substeps", "f[0]", "g[1]"]))
def test_numbers(value, where):
    data = yaml.safe_load(FULL_PLANT)
    *parents, last = where.replace("[", ".").replace("]", "").split(".")
    node = data
    for step in parents:
        node = node[step]
    node[int(last) if last.isdigit() else last] = value
    check(yaml.safe_dump(data, sort_keys=False, width=10**9))


@settings(max_examples=3 * BUDGET)
@given(expressions(), expressions(), expressions())
def test_expressions_through_analysis(f2, g2, h):
    text = (MINIMAL.replace("f: [x2, -x1]", f"f: [x2, {flow(f2)}]")
            .replace("g: [0, 1]", f"g: [0, {flow(g2)}]")
            .replace("h: [x1]", f"h: [{flow(h)}]")
            + "parameters: {m: 2.0, I: 1, E: 3}\n")
    check(text, analyse=True)


@settings(max_examples=BUDGET)
@given(st.integers(1, 400), st.sampled_from(["[", "{a: ", "- "]))
def test_nesting(depth, opener):
    closer = {"[": "]", "{a: ": "}", "- ": ""}[opener]
    if opener == "- ":
        text = MINIMAL + "design:\n" + "".join("  " * i + "-\n" for i in range(1, depth + 1)) + "  " * (depth + 1) + "1\n"
    else:
        text = MINIMAL + "design: " + opener * depth + "1" + closer * depth + "\n"
    check(text)


# ----------------------------------------------------------------------------- the bounds on the work

def error_of(text: str, limits: Limits = Limits()) -> PlantError:
    with cpu_time_bound(READ_SECONDS), pytest.raises(PlantError) as info:
        parse_plant(text, FILE, limits)
    assert_located(info.value, text)
    return info.value


def with_h(expression: str) -> str:
    return MINIMAL.replace("h: [x1]", f"h: [{flow(expression)}]")


@pytest.mark.parametrize("exponent", ["65", "-65", "10**10", "2**64", "1e300", "64.5", "(2**3)**3"])
def test_exponent_beyond_the_limit(exponent):
    err = error_of(with_h(f"x1**{exponent}"))
    assert err.key == "h[0]" and err.line == 7 and "--max-exponent" in err.message


def test_exponent_limit_can_be_raised():
    plant = parse_plant(with_h("x1**65"), FILE, Limits(max_exponent=65))
    assert plant.h[0] == plant.states[0] ** 65


@pytest.mark.parametrize("expression, option", [
    ("+".join(["x1"] * 2501), "--max-expression-nodes"),
    ("*".join(["x1"] * 2501), "--max-expression-nodes"),
    ("x1 + " * 4000 + "x1", "--max-expression-chars"),
    (" " * 20_000 + "x1", "--max-expression-chars"),
], ids=["sum", "product", "characters", "spaces"])
def test_long_expressions_beyond_the_limits(expression, option):
    err = error_of(with_h(expression))
    assert err.key == "h[0]" and err.line == 7 and option in err.message


def test_long_sum_within_raised_limits_reads_quickly():
    text = with_h("+".join(f"x1**{i % 60}*x2" for i in range(2000)))
    with cpu_time_bound(READ_SECONDS):
        plant = parse_plant(text, FILE, Limits(max_nodes=50_000))
    assert len(plant.h[0].args) == 60     # 2000 terms collect into x2*x1**k, k = 0 ... 59


@pytest.mark.parametrize("depth, accepted", [(99, True), (101, False), (1000, False)])
def test_nested_calls(depth, accepted):
    text = with_h("sin(" * depth + "x1" + ")" * depth)
    if accepted:
        with cpu_time_bound(READ_SECONDS):
            parse_plant(text, FILE)
    else:
        err = error_of(text)
        assert err.key == "h[0]" and "nested" in err.message


@pytest.mark.parametrize("expression", ["-" * 3000 + "x1", "(" * 3000 + "x1" + ")" * 3000, "x1**" * 3000 + "1"],
                         ids=["minus", "parentheses", "powers"])
def test_deep_syntax(expression):
    err = error_of(with_h(expression))
    assert err.key == "h[0]" and err.line == 7


def test_alias_bomb():
    bomb = "a: &a [x1, x1, x1, x1, x1, x1, x1, x1, x1, x1]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))
    err = error_of(MINIMAL + bomb)
    assert "alias" in err.message and err.line is not None


def test_file_size(tmp_path):
    path = tmp_path / FILE
    path.write_text(MINIMAL + "description: '" + "a" * (MAX_FILE_BYTES - len(MINIMAL) - 16) + "'\n")
    assert path.stat().st_size == MAX_FILE_BYTES
    with cpu_time_bound(READ_SECONDS):
        assert load_plant(path).name == "demo"
    path.write_text(MINIMAL + "# " + "a" * MAX_FILE_BYTES + "\n")
    with cpu_time_bound(READ_SECONDS), pytest.raises(PlantError, match=f"has more than {MAX_FILE_BYTES} bytes"):
        load_plant(path)


# ----------------------------------------------------------------------------- found by these tests

OUTSIDE = "outside the range of a double (about 2.2e-308 to 1.8e308)"


def test_tower_of_powers_is_bounded():
    """Found here (fixed): (((((2**64)**64)**64)**64)**64) was folded into 2**(2**30), 134 MB, in 4.6 s."""
    err = error_of(MINIMAL.replace("f: [x2, -x1]", f"f: [x2, {flow('(((((2**64)**64)**64)**64)**64)*x1')}]"))
    assert err.key == "f[1]" and err.line == 5 and err.message == f"(2**64)**64 is {OUTSIDE}"


@pytest.mark.parametrize("expression", ["sqrt((10**64)**64 + 1)", "sqrt(((10**64)**64)**2+1)"], ids=["4097", "8193"])
def test_root_of_a_huge_integer_is_bounded(expression):
    """Found here (fixed): SymPy's perfect-power search in the square root of a 4097-digit integer took
    3.7 s, of an 8193-digit one 74 s; the power under the root is beyond a double and refused first."""
    err = error_of(MINIMAL.replace("g: [0, 1]", f"g: [0, {flow(expression)}]"))
    assert err.key == "g[1]" and err.line == 6 and err.message == f"(10**64)**64 is {OUTSIDE}"


class CountedName(str):
    """A name that counts how often it is compared: a list membership test compares it with every entry."""
    comparisons = 0

    def __eq__(self, other):
        CountedName.comparisons += 1
        return str.__eq__(self, other)

    __hash__ = str.__hash__


def test_many_names_are_read_in_linear_work(monkeypatch):
    """Found here (fixed): a list membership test per declared name; 20,000 parameters took 3.8 s (n**2 / 2
    comparisons). Declared names are looked up by hash: at most one comparison per name. (A plant given as a
    mapping keeps these names; a file's are plain text. The time of 68,000 read from a file: make bench.)"""
    count = 3000
    data = yaml.safe_load(MINIMAL)
    data["parameters"] = {CountedName(f"p{i}"): i for i in range(count)}
    monkeypatch.setattr(CountedName, "comparisons", 0)
    with cpu_time_bound(READ_SECONDS):
        assert len(plant_from_dict(data, FILE).parameters) == count
    assert CountedName.comparisons <= count


@pytest.mark.parametrize("where", ["design.sample_time", "parameters.m", "operating_point.x1"])
def test_integer_beyond_double_range_is_rejected(where):
    """Found here (fixed): 10**400 written out in a number field raised OverflowError in float()."""
    data = yaml.safe_load(FULL_PLANT)
    section, key = where.split(".")
    data[section][key] = 10**400
    text = yaml.safe_dump(data, sort_keys=False, width=10**9)
    err = error_of(text)
    assert err.key == where and "about 1e400 is beyond the range of a double" in err.message


def test_parameter_name_error_names_the_parameter():
    """Found here (fixed): reported at parameters[1] (the mapping read as a list) on the line of `parameters:`."""
    err = error_of(MINIMAL + "parameters:\n  m: 1\n  x1: 2\n")
    assert err.key == "parameters.x1" and err.line == 10 and "duplicate name 'x1'" in err.message


@pytest.mark.parametrize("expression, message", [
    ("(-8)**(1/3)*x1", "(-8)**(1/3) is not real: the principal root of a negative number is complex; "
                       "for the real root write -(8**(1/3))"),
    ("acos(1e3)*x1", "acos(1e3) is not real"),
    ("x1*asin(2)", "asin(2) is not real"),
], ids=["cube_root", "acos", "asin"])
def test_complex_constant_is_rejected(expression, message):
    """Found here (fixed): accepted as real, since (-8)**(1/3) is 2*(-1)**(1/3) and acos(1e3) is i*acosh(1000)."""
    err = error_of(with_h(expression))
    assert err.key == "h[0]" and err.line == 7 and err.message == message


@pytest.mark.parametrize("expression, message", [
    ("atan2(acos(1e3), 0)*x1", "acos(1e3) is not real"), ("tan(atan2(acos(2), 0))*x1", "acos(2) is not real"),
], ids=["atan2", "tan"])
def test_atan2_of_a_complex_constant_is_quick(expression, message):
    """Found here (fixed): SymPy's atan2 and tan took 44 s and 48 s in evalf of the complex argument."""
    err = error_of(with_h(expression))
    assert err.key == "h[0]" and err.message == message


@pytest.mark.parametrize("text, key", [
    ("description: 0x" + "f" * 5000, "description"), ("description: " + "9" * 5000, "description"),
    ("description: 2001-13-01", "description"),
], ids=["hex", "decimal", "date"])
def test_values_python_cannot_convert(text, key):
    """Found while fixing the above: a whole number too long to print, or a date that does not exist."""
    err = error_of(MINIMAL + text + "\n")
    assert err.key == key and err.line == 8 and err.message.startswith("bad value: ")


@pytest.mark.parametrize("text, key, line, message", [
    ("2001-13-01: 1", "2001-13-01", 8, "unknown key '2001-13-01'"),
    ("parameters: {2001-13-01: 1}", "parameters.2001-13-01", 8, "is not an identifier"),
    ("? 0x" + "f" * 5000 + "\n: 1", "", 8, "a key of 5002 characters"),
    ("parameters:\n  ? " + "9" * 5000 + "\n  : 1", "parameters", 9, "a key of 5000 characters"),
], ids=["date", "date_parameter", "hex", "decimal"])
def test_keys_are_read_as_written(text, key, line, message):
    """Found by review (fixed): keys were constructed as YAML values, so a date key that does not exist or
    a 5000-digit key raised ValueError; keys are now taken as written (names), at most 200 characters."""
    err = error_of(MINIMAL + text + "\n")
    assert err.key == key and err.line == line and message in err.message, err


@pytest.mark.parametrize("value, message", [
    ("1e-400", "1e-400 is below the range of a double (about 2.2e-308) and would read as 0"),
    ("1.5e-400", "bad value: 1.5e-400 is below the range of a double (about 2.2e-308) and would read as 0"),
    ("1e-310", "1e-310 is below the range of a double (about 2.2e-308): a subnormal number"),
], ids=["yaml11_text", "float", "subnormal"])
def test_number_below_double_range_is_rejected(value, message):
    """Found by review (fixed): 1e-400 read silently as 0 and 1e-310 as a subnormal; number fields now
    hold normal doubles, as expression constants do."""
    err = error_of(MINIMAL + f"parameters: {{m: {value}}}\n")
    assert err.key == "parameters.m" and err.line == 8 and err.message == message


def test_pole_beyond_double_range_is_rejected():
    data = yaml.safe_load(FULL_PLANT)
    data["design"]["reference_model"] = {"poles": [-1, -(10**400)]}
    err = error_of(yaml.safe_dump(data, sort_keys=False, width=10**9))
    assert err.key == "design.reference_model.poles[1]" and "beyond the range of a double" in err.message
