"""Issue 21, the third hardening round: the report's names and the text that UTF-8 cannot hold.

- Medium 6: the report's MathML wrote `x1` and `x_1` alike and `u__2` as u squared (SymPy's convention); each
  name is now written as itself (mathml.symbol_parts, docs/report.md#how-names-are-written).
- Low 10: `report` of a plant whose path is not UTF-8, or whose description holds a lone surrogate, was an
  internal error (exit 3): the page now shows such a character as the terminal does (`\\xff`, `\\ud800`).
"""
from __future__ import annotations

import itertools
import os
import re

import pytest
import sympy as sp
import yaml
from sympy.printing.mathml import mathml

import toolchain
from toolchain.api import EXAMPLE_PLANT
from toolchain.cli import main
from toolchain.expr import check_name
from toolchain.mathml import GREEK, math_markup

from conftest import PLANTS

# Greek letters a reader cannot tell from a Latin one
LATIN_LOOKING = set("ΑΒΕΖΗΙΚΜΝΟΡΤΥΧο")


def written(name: str) -> str:
    """The MathML of the plant name `name` in the report's equations."""
    return math_markup(sp.Symbol(name))


# ---------------------------------------------------------------- Medium 6: every name written as itself

NAMES = ["x1", "x_1", "x__1", "x1_", "x_1_", "x01", "x10", "x_10", "x1_0", "x_a", "xa", "x_a_b", "x_ab", "xa_b",
         "x1_a", "x1a", "x_", "x", "u__2", "u2", "u_2", "u_2_", "u", "th_m", "thm", "t_hm", "th_m1", "th_m_1",
         "theta", "theta1", "theta_1", "alpha", "Alpha", "A", "Lamda", "Lambda", "lamda", "omicron", "o", "O",
         "Omicron", "x_alpha", "x_Alpha", "x_A", "b_hat", "bhat", "b_hat_", "tau1", "tau_1", "Tau1", "T1"]


def test_distinct_names_are_written_distinctly():
    for name in NAMES:
        assert check_name(name) is None, name
    markup = {name: written(name) for name in NAMES}
    for a, b in itertools.combinations(NAMES, 2):
        assert markup[a] != markup[b], (a, b, markup[a])
    assert markup["x1"] == "<msub><mi>x</mi><mi>1</mi></msub>" and markup["x_1"] == "<mi>x_1</mi>"
    assert markup["u2"] == "<msub><mi>u</mi><mi>2</mi></msub>" and markup["u_2"] == "<mi>u_2</mi>"
    assert markup["u__2"] == "<mi>u__2</mi>"


def test_every_short_name_of_digits_and_underscores_is_written_apart():
    """Every name of up to 5 characters from x, u, 1, 2 and _ that a plant may declare: no two alike."""
    seen: dict[str, str] = {}
    for length in range(1, 6):
        for letters in itertools.product("xu12_", repeat=length):
            name = "".join(letters)
            if check_name(name) is None:
                shown_as = written(name)
                assert shown_as not in seen, (name, seen.get(shown_as), shown_as)
                seen[shown_as] = name
    assert len(seen) > 1000


def test_no_name_is_written_as_a_power_or_a_latin_looking_greek_letter():
    power = math_markup(sp.Symbol("u") ** 2)
    for name in [*NAMES, *(f"{g}{end}" for g in GREEK for end in ("", "1", "_x", "_1"))]:
        if check_name(name) is None:
            assert "<msup>" not in written(name) and written(name) != power, name
    greek = {name: written(name) for name in GREEK if check_name(name) is None}
    assert not any(c in LATIN_LOOKING for text in greek.values() for c in text)
    assert len(set(greek.values())) == len(greek)
    for name in ("Alpha", "Beta", "Eta", "Rho", "Tau", "Chi", "omicron", "Omicron", "Lamda"):
        assert written(name) == f"<mi>{name}</mi>"


def test_the_names_of_the_plants_in_plants_are_written_as_sympy_wrote_them():
    """None of them was ambiguous: their reports stay byte for byte what they were."""
    count = 0
    for path in sorted(PLANTS.glob("*.yaml")):
        plant = toolchain.load_plant(path)
        symbols = {*plant.states, *plant.inputs, *plant.parameters}
        if plant.simulation is not None and plant.simulation.plant is not None:
            symbols |= set(plant.simulation.plant.parameters)
        for symbol in symbols:
            assert math_markup(symbol) == mathml(symbol, printer="presentation"), (path.name, symbol)
            count += 1
    assert count > 100


def test_the_report_writes_x1_and_x_1_and_u__2_apart():
    data = {"name": "names", "states": ["x1", "x_1"], "inputs": ["u__2"], "outputs": ["y"],
            "parameters": {"u2": 2.0, "u_2": 3.0},
            "f": ["x_1", "-u2*x1 - u_2*x_1"], "g": [0, 1], "h": ["x1"]}
    page = toolchain.report(toolchain.plant_from_dict(data)).html
    plant = page[page.index('id="plant"'):page.index('id="analysis"')]
    for name in ("x1", "x_1", "u__2", "u2", "u_2"):
        assert written(name) in plant, name
    assert "<msup><mi>u</mi>" not in plant
    rows = re.findall(r"<tr><td><math>(.*?)</math></td><td class=\"num\">([^<]*)</td></tr>", plant)
    assert ("<msub><mi>u</mi><mi>2</mi></msub>", "2") in rows and ("<mi>u_2</mi>", "3") in rows


# ---------------------------------------------------------------- Low 10: text that UTF-8 cannot hold

def _plant_text(description: str = "a spring") -> str:
    data = {**EXAMPLE_PLANT, "description": description,
            "simulation": {"duration": 0.2, "reference": {"kind": "step", "value": 1.0}}}
    return yaml.safe_dump(data, allow_unicode=False)


def test_report_of_a_plant_whose_path_is_not_utf8(tmp_path, capsys):
    plant = tmp_path / os.fsdecode(b"spring\xff.yaml")
    plant.write_text(_plant_text(), encoding="utf-8")
    out = tmp_path / os.fsdecode(b"page\xfe.html")
    assert main(["report", str(plant), "-o", str(out)]) == 0
    page = out.read_bytes().decode("utf-8")
    assert "spring\\xff.yaml" in page and "page\\xfe.html" in page
    assert re.search("[\ud800-\udfff]", page) is None
    assert "internal error" not in capsys.readouterr().err


def test_report_of_a_description_with_a_lone_surrogate(tmp_path, capsys):
    plant = tmp_path / "spring.yaml"
    plant.write_text(_plant_text().replace("description: a spring", 'description: "a \\ud800 spring"'),
                     encoding="utf-8")
    assert toolchain.load_plant(plant).description == "a \ud800 spring"
    out = tmp_path / "page.html"
    assert main(["report", str(plant), "-o", str(out)]) == 0
    assert "a \\ud800 spring" in out.read_bytes().decode("utf-8")
    assert "internal error" not in capsys.readouterr().err


@pytest.mark.parametrize("arguments", [["analyze"], ["analyze", "--json"], ["generate", "-o", "GEN"],
                                       ["generate", "--json", "-o", "GEN"], ["simulate", "--json"],
                                       ["simulate", "--csv", "run.csv"]])
def test_the_other_commands_take_a_plant_path_that_is_not_utf8(tmp_path, monkeypatch, capsys, arguments):
    monkeypatch.chdir(tmp_path)
    plant = tmp_path / os.fsdecode(b"spring\xff.yaml")
    plant.write_text(_plant_text(), encoding="utf-8")
    command, *options = arguments
    assert main([command, str(plant), *options]) == 0
    assert "internal error" not in capsys.readouterr().err
