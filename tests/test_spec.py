"""The plant reader: every user error is one located PlantError; valid files give the documented defaults."""
from __future__ import annotations

import math

import pytest
import sympy as sp

from toolchain.errors import PlantError
from toolchain.spec import load_plant, parse_plant

from conftest import MINIMAL, PLANTS


def error_of(text: str) -> PlantError:
    with pytest.raises(PlantError) as info:
        parse_plant(text, "p.yaml")
    return info.value


def test_minimal_plant_defaults():
    plant = parse_plant(MINIMAL, "p.yaml")
    assert plant.name == "demo"
    assert [str(s) for s in plant.states] == ["x1", "x2"]
    assert plant.operating_point == {plant.states[0]: 0.0, plant.states[1]: 0.0}
    assert plant.parameters == {}
    assert plant.design is None and plant.simulation is None and plant.internal_coordinates is None


def test_every_shipped_plant_reads():
    for path in sorted(PLANTS.glob("*.yaml")):
        assert load_plant(path).name == path.stem


def test_sympy_builtin_names_are_user_symbols():
    text = MINIMAL.replace("f: [x2, -x1]", "f: [x2, -I*x1 + E*S*N*Q + beta*gamma]") + \
        "parameters: {I: 2, E: 3, S: 1, N: 1, Q: 1, beta: 1, gamma: 1}\n"
    plant = parse_plant(text, "p.yaml")
    expr = plant.f[1]
    names = {str(s) for s in expr.free_symbols}
    assert names == {"I", "E", "S", "N", "Q", "beta", "gamma", "x1"}
    assert not expr.has(sp.I) and not expr.has(sp.E)


def test_decimals_are_exact():
    plant = parse_plant(MINIMAL.replace("f: [x2, -x1]", "f: [x2, -0.1*x1]"), "p.yaml")
    assert plant.f[1] == -sp.Rational(1, 10) * plant.states[0]


# (text, key, line, fragment of the message)
BAD = [
    ("states: [x1\n", "", 2, "YAML syntax error"),
    ("", "", 1, "empty"),
    ("- 1\n- 2\n", "", 1, "mapping"),
    (MINIMAL.replace("name: demo", "name: Demo"), "name", 1, "[a-z]"),
    (MINIMAL.replace("name: demo\n", ""), "", 1, "missing required key 'name'"),
    (MINIMAL + "colour: red\n", "colour", 8, "unknown key"),
    (MINIMAL + "operating_piont: {x1: 0}\n", "operating_piont", 8, "did you mean 'operating_point'"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2]"), "f", 5, "must have 2 entries"),
    (MINIMAL.replace("g: [0, 1]", "g: 1"), "g", 6, "list"),
    (MINIMAL.replace("states: [x1, x2]", "states: [x1, x1]"), "states[1]", 2, "duplicate name"),
    (MINIMAL.replace("outputs: [y]", "outputs: [x1]"), "outputs[0]", 4, "duplicate name"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, -x3]"), "f[1]", 5, "unknown name 'x3'"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, -x1 + u]"), "f[1]", 5, "input 'u' may not appear"),
    (MINIMAL.replace("h: [x1]", "h: [u]"), "h[0]", 7, "input 'u' may not appear"),
    (MINIMAL + "parameters: {m: heavy}\n", "parameters.m", 8, "must be a number"),
    (MINIMAL + "parameters: {m: .nan}\n", "parameters.m", 8, "finite"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, x1.real]"), "f[1]", 5, "attribute access"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'x1[0]']"), "f[1]", 5, "subscripting"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '(lambda: 1)()']"), "f[1]", 5, "call of"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'lambda: 1']"), "f[1]", 5, "lambda"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '__import__(\"os\").system(\"true\")']"), "f[1]", 5, "not allowed"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, open(x1)]"), "f[1]", 5, "call of 'open'"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'x1 if x2 else 0']"), "f[1]", 5, "conditional"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'x1 +']"), "f[1]", 5, "cannot parse"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'sin(x1, x2)']"), "f[1]", 5, "takes 1 argument"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '1/0']"), "f[1]", 5, "division by zero"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'x1**100000']"), "f[1]", 5, "exponent"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '2**2**2**2**2']"), "f[1]", 5, "exponent"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '(x1**64)**64']"), "f[1]", 5, "beyond the limit"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, " + "'" + "+".join(["x1"] * 3000) + "']"), "f[1]", 5, "limit"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, " + "'" + "-(" * 120 + "x1" + ")" * 120 + "']"), "f[1]", 5, "nested"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, 'sqrt(-1)*x1']"), "f[1]", 5, "not real"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, '7e14**(-1/" + "9" * 400 + ")']"), "f[1]", 5, "digits"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, null]"), "f[1]", 5, "expected an expression"),
    (MINIMAL.replace("f: [x2, -x1]", "f: [x2, true]"), "f[1]", 5, "expected an expression"),
    (MINIMAL.replace("states: [x1, x2]", "states: [x1, lambda]").replace("x2", "lambda"), "states[1]", 2, "keyword"),
    (MINIMAL.replace("states: [x1, x2]", "states: [x1, sin]").replace("f: [x2, -x1]", "f: [x1, -x1]"), "states[1]", 2,
     "built-in"),
    (MINIMAL.replace("states: [x1, x2]", "states: [x1, 2x]"), "states[1]", 2, "identifier"),
    (MINIMAL + "operating_point: {x9: 1}\n", "operating_point.x9", 8, "unknown key"),
    (MINIMAL + "operating_point: {x1: one}\n", "operating_point.x1", 8, "must be a number"),
    (MINIMAL + "internal_coordinates: []\n", "internal_coordinates", 8, "n - r"),
    (MINIMAL.replace("inputs: [u]", "inputs: [u, v]"), "outputs", 4, "a square plant: 2 inputs need 2 outputs, got 1"),
    ("name: demo\nname: other\n", "name", 2, "duplicate key"),
    ("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
     "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
     "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: [*e, *e, *e, *e, *e, *e, *e, *e, *e, *e]\n", None, None, "alias bomb"),
]


@pytest.mark.parametrize("text, key, line, fragment", BAD, ids=[b[3] for b in BAD])
def test_bad_plant_file_is_located(text, key, line, fragment):
    err = error_of(text)
    assert fragment in err.message
    assert err.file == "p.yaml"
    if key is not None:
        assert err.key == key
        assert err.line == line
    assert str(err).startswith("p.yaml")


DESIGN = MINIMAL + """\
design:
  sample_time: 0.001
  reference_model: {coefficients: [-4, -2]}
  tdc: {b_hat: 4, delay: 0.01}
  tdo: {gains: [-100, -1000], alpha: 0.8, delay: 0.001}
"""

BAD_DESIGN = [
    (DESIGN.replace("sample_time: 0.001", "sample_time: -1"), "design.sample_time", "positive"),
    (DESIGN.replace("{coefficients: [-4, -2]}", "{coefficients: [-4, -2], poles: [-1, -2]}"),
     "design.reference_model", "either coefficients or poles"),
    (DESIGN.replace("{coefficients: [-4, -2]}", "{poles: [-1, 'x+2j']}"), "design.reference_model.poles[1]",
     "not a number"),
    (DESIGN.replace("alpha: 0.8, ", ""), "design.tdo", "missing required key 'alpha'"),
    (DESIGN.replace("delay: 0.01}", "delay: 0.01, gain: 1}"), "design.tdc.gain", "unknown key"),
    (DESIGN + "  precision: quad\n", "design.precision", "double or float"),
    (DESIGN + "  input_limits: [1, -1]\n", "design.input_limits", "low < high"),
    (DESIGN + "  check_region: {x7: [0, 1]}\n", "design.check_region.x7", "unknown key"),
]


@pytest.mark.parametrize("text, key, fragment", BAD_DESIGN, ids=[b[2] for b in BAD_DESIGN])
def test_bad_design_block_is_located(text, key, fragment):
    err = error_of(text)
    assert fragment in err.message
    assert err.key == key
    assert err.line is not None and err.line >= 8


def test_design_and_simulation_defaults():
    plant = parse_plant(DESIGN + "simulation: {duration: 2}\n", "p.yaml")
    assert plant.design.precision == "double"
    assert plant.design.input_limits is None
    assert plant.design.numdiff_cutoff == 100.0
    assert plant.simulation.reference_kind == "step" and plant.simulation.reference_value == 1.0
    assert plant.simulation.noise_amplitude == 0.0 and plant.simulation.noise_kind == "uniform"


def test_complex_poles_parse():
    plant = parse_plant(DESIGN.replace("{coefficients: [-4, -2]}", "{poles: ['-1+2j', '-1-2j']}"), "p.yaml")
    assert plant.design.reference_model.poles == (complex(-1, 2), complex(-1, -2))


def test_unreadable_file(tmp_path):
    with pytest.raises(PlantError, match="cannot read"):
        load_plant(tmp_path / "missing.yaml")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(PlantError, match="UTF-8"):
        load_plant(binary)


TRUE_PLANT = DESIGN + """\
simulation:
  duration: 1
  plant:
    parameters: {c: 2.5}
    f: [x2, -c*x1 + abs(u)*u]
    input_limits: [-1, 1]
    end_stops: [{state: x1, rate: x2, limits: [0, 1]}]
    quantization: 1e-3
"""


def test_true_plant_block():
    plant = parse_plant(TRUE_PLANT, "p.yaml")
    true = plant.simulation.plant
    u = plant.inputs[0]
    assert true.f[1].has(u)                                  # non-affine in the input is allowed here
    assert {str(p): v for p, v in true.parameters.items()} == {"c": 2.5}
    assert true.input_limits == (-1.0, 1.0)
    assert true.end_stops[0].state == plant.states[0] and true.end_stops[0].rate == plant.states[1]
    assert true.quantization == 1e-3                          # "1e-3" is text to YAML 1.1: read as a number


BAD_TRUE_PLANT = [
    (TRUE_PLANT.replace("f: [x2, -c*x1 + abs(u)*u]", "f: [x2]"), "simulation.plant.f", "2 expressions"),
    (TRUE_PLANT.replace("-c*x1", "-d*x1"), "simulation.plant.f[1]", "unknown name 'd'"),
    (TRUE_PLANT.replace("{state: x1,", "{state: x9,"), "simulation.plant.end_stops[0].state", "one of the states"),
    (TRUE_PLANT.replace("quantization: 1e-3", "quantization: -1"), "simulation.plant.quantization", "positive"),
    (TRUE_PLANT.replace("{c: 2.5}", "{x1: 2.5}"), "simulation.plant.parameters.x1", "already declared"),
    (TRUE_PLANT.replace("    quantization", "    colour: red\n    quantization"), "simulation.plant.colour", "unknown"),
]


@pytest.mark.parametrize("text, key, fragment", BAD_TRUE_PLANT, ids=[b[2] for b in BAD_TRUE_PLANT])
def test_bad_true_plant_is_located(text, key, fragment):
    err = error_of(text)
    assert fragment in err.message and err.key == key and err.line is not None and err.line > 12


# ---------------------------------------------------------------- constant expressions in number fields

CONSTANTS = [                        # (text, the double nearest its value, computed here by other means)
    ("pi/4", math.pi / 4),           # scaling by a power of 2 keeps the nearest double
    ("2*pi", 2 * math.pi),
    ("sqrt(2)/2", math.sqrt(2) / 2),  # sqrt is correctly rounded; /2 exact
    ("1e-3*5", 0.005),
    ("0.1*3", 0.3),                  # exact, rounded once: not 0.1*3 in floats (0.30000000000000004)
    ("27**(1/3)", 3.0),
    ("atan2(1, 1)", math.pi / 4),
]

# (a file with the field given as T (-T: the field holds minus the text), how to read the field's value)
FIELDS = [
    (MINIMAL + "parameters: {m: T}\n", lambda p: p.parameters[sp.Symbol("m", real=True)]),
    (MINIMAL + "operating_point: {x1: T}\n", lambda p: p.operating_point[p.states[0]]),
    (DESIGN.replace("b_hat: 4", "b_hat: T"), lambda p: p.design.tdc.b_hat),
    (DESIGN.replace("{coefficients: [-4, -2]}", "{poles: [-4, -T]}"), lambda p: -p.design.reference_model.poles[1].real),
    (DESIGN + "  check_region: {x1: [-1, T]}\n", lambda p: p.design.check_region["x1"][1]),
    (DESIGN + "  input_limits: [-T, 10]\n", lambda p: -p.design.input_limits[0]),
    (DESIGN + "simulation: {duration: 1, initial_state: {x2: T}}\n", lambda p: p.simulation.initial_state["x2"]),
    (DESIGN + "simulation: {duration: 1, reference: {kind: step, value: T}}\n", lambda p: p.simulation.reference_value),
    (DESIGN + "simulation: {duration: 1, noise: {amplitude: T}}\n", lambda p: p.simulation.noise_amplitude),
    (TRUE_PLANT.replace("{c: 2.5}", "{c: T}"), lambda p: next(iter(p.simulation.plant.parameters.values()))),
]


@pytest.mark.parametrize("text, value", CONSTANTS, ids=[c[0] for c in CONSTANTS])
@pytest.mark.parametrize("template, read", FIELDS, ids=["parameters", "operating_point", "b_hat", "pole",
                                                        "check_region", "input_limits", "initial_state",
                                                        "reference", "noise", "simulated_parameter"])
def test_number_fields_take_constant_expressions(template, read, text, value):
    plant = parse_plant(template.replace("-T", f"'-({text})'").replace("T", f"'{text}'"), "p.yaml")
    assert read(plant) == value


REFUSED = [                          # (text, fragment of the message)
    ("x1", "'x1' is a name"),
    ("2*m", "'m' is a name"),
    ("asin(2)", "asin(2) is not real"),
    ("exp(800)", "outside the range of a double"),
    ("1/(cos(6)**2 + sin(6)**2 - 1)", "cannot be told from 0"),
    ("cos(6)**2 + sin(6)**2 - 1", "cannot be told from 0"),
    ("open(1)", "call of 'open'"),
    ("pi +", "cannot parse"),
]


@pytest.mark.parametrize("text, fragment", REFUSED, ids=[r[0] for r in REFUSED])
def test_number_fields_refuse_what_is_not_a_constant_at_the_key_and_line(text, fragment):
    err = error_of(MINIMAL + f"parameters:\n  m: 1\n  n: '{text}'\n")
    assert err.key == "parameters.n" and err.line == 10
    assert err.message.startswith(f"must be a number, got '{text}': ") and fragment in err.message
    err = error_of(DESIGN + f"simulation:\n  duration: 1\n  reference: {{kind: step, value: '{text}'}}\n")
    assert err.key == "simulation.reference.value" and err.line == 15 and fragment in err.message


@pytest.mark.parametrize("text, fragment", [("1e400", "beyond the range of a double"),
                                            ("'1e400*1'", "1e400 is not a finite number"),
                                            ("1e-400", "below the range of a double"),
                                            ("'1e-200*1e-200'", "outside the range of a double"),
                                            ("'exp(-745)'", "outside the range of a double")])
def test_number_fields_keep_the_range_of_a_double(text, fragment):
    err = error_of(DESIGN.replace("b_hat: 4", f"b_hat: {text}"))
    assert err.key == "design.tdc.b_hat" and err.line == 11 and fragment in err.message


def test_a_constant_expression_is_checked_like_a_number_after_it_is_evaluated():
    err = error_of(DESIGN.replace("sample_time: 0.001", "sample_time: '-pi/1000'"))
    assert err.key == "design.sample_time" and "must be positive" in err.message
    err = error_of(DESIGN.replace("{coefficients: [-4, -2]}", "{poles: [-1, 'x+2j']}"))
    assert err.key == "design.reference_model.poles[1]" and "not a number" in err.message and "'x' is a name" in err.message
