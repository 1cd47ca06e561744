"""Property-based: no plant text and no expression crashes the reader or the analysis with anything but
the tool's own located error."""
from __future__ import annotations

import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from toolchain.analysis import analyze
from toolchain.errors import PlantError
from toolchain.spec import parse_plant

from conftest import MINIMAL

NAMES = st.sampled_from(["x1", "x2", "u", "y", "m", "I", "lambda", "sin", "pi", "q", "_x", "1x", "E"])
ATOMS = st.one_of(NAMES, st.integers(-10**6, 10**6).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.sampled_from(["0", "0.0", "1e308", "1e-320", "pi"]))


@st.composite
def expressions(draw, depth=0):
    if depth > 3 or draw(st.booleans()):
        return draw(ATOMS)
    kind = draw(st.sampled_from(["bin", "call", "unary", "junk"]))
    if kind == "bin":
        op = draw(st.sampled_from(["+", "-", "*", "/", "**", "//", "%", "@", "<", "and", "."]))
        return f"({draw(expressions(depth + 1))}){op}({draw(expressions(depth + 1))})"
    if kind == "call":
        fn = draw(st.sampled_from(["sin", "cos", "atan2", "sqrt", "log", "abs", "sign", "exp", "eval", "open", "x1"]))
        args = draw(st.lists(expressions(depth + 1), max_size=3))
        return f"{fn}({', '.join(args)})"
    if kind == "unary":
        return f"-{draw(expressions(depth + 1))}"
    return draw(st.text(max_size=12))


YAML_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8)),
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(st.text(max_size=6), children, max_size=4)),
    max_leaves=12)

KEYS = ["name", "states", "inputs", "outputs", "parameters", "f", "g", "h", "operating_point",
        "internal_coordinates", "design", "simulation", "extra"]


def check(text: str, analyse: bool = False) -> None:
    try:
        plant = parse_plant(text, "fuzz.yaml")
        if analyse:
            analyze(plant)
    except PlantError as err:
        assert err.file == "fuzz.yaml"
        assert str(err).startswith("fuzz.yaml")


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(KEYS), YAML_VALUES, max_size=8))
def test_yaml_shapes(data):
    check(yaml.safe_dump(data))


@settings(max_examples=600, deadline=None)
@given(st.text(max_size=200))
def test_arbitrary_text(text):
    check(text)


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(expressions(), expressions(), expressions())
def test_expressions_through_analysis(f2, g2, h):
    text = (MINIMAL.replace("f: [x2, -x1]", f"f: [x2, {yaml.safe_dump(f2).strip().removesuffix('...').strip()}]")
            .replace("g: [0, 1]", f"g: [0, {yaml.safe_dump(g2).strip().removesuffix('...').strip()}]")
            .replace("h: [x1]", f"h: [{yaml.safe_dump(h).strip().removesuffix('...').strip()}]")
            + "parameters: {m: 2.0, I: 1, E: 3}\n")
    check(text, analyse=True)
