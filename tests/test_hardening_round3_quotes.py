"""Issue 21, the third hardening round, Low 12: errors quoted the offending text whole (a 3 MB field of a
reference CSV gave a 3 MB error line). errors.quoted and errors.shown cut a text of more than QUOTE_CHARS
characters short, with its length; the plant reader, the expression reader and the CSV reader quote through them.
"""
from __future__ import annotations

import pytest
import yaml

from toolchain.api import EXAMPLE_PLANT
from toolchain.cli import main
from toolchain.errors import PATH_CHARS, QUOTE_CHARS, PlantError, quoted, shown


def test_quoted_cuts_a_long_text_and_gives_its_length():
    assert quoted("x" * QUOTE_CHARS) == repr("x" * QUOTE_CHARS)
    assert quoted("a'b") == repr("a'b") and quoted(1.5) == "1.5"
    assert quoted("x" * 3_000_000) == f"'{'x' * QUOTE_CHARS}'… (3000000 characters)"
    assert quoted("\x1b" * 100).startswith("'\\x1b") and quoted("\x1b" * 100).endswith("… (100 characters)")
    assert quoted(10 ** 1000) == f"{'1' + '0' * (QUOTE_CHARS - 1)}… (1001 characters)"
    assert shown("9" * 200) == "9" * QUOTE_CHARS + "… (200 characters)" and shown("1e999") == "1e999"


def _one_short_line(error: str, *parts: str, limit: int = 600) -> None:
    assert error.startswith("iol-gen: error: ") and error.count("\n") == 1, error[:500]
    assert len(error) < limit, error[:700]
    for part in parts:
        assert part in error, error[:700]


def test_a_3_mb_field_of_the_reference_csv_gives_a_short_error(tmp_path, capsys):
    data = {**EXAMPLE_PLANT, "simulation": {"duration": 0.2, "reference": {"kind": "samples", "file": "ref.csv"}}}
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(data), encoding="utf-8")
    (tmp_path / "ref.csv").write_text("t, r\n0, 1\n0.1, " + "x" * 3_000_000 + "\n", encoding="utf-8")
    assert main(["simulate", str(tmp_path / "plant.yaml")]) == 2
    _one_short_line(capsys.readouterr().err, "simulation.reference.file", "ref.csv line 3", "r = 'xxx",
                    "(3000000 characters) is not a number")
    (tmp_path / "ref.csv").write_text("t, r\n0, 1\n0.1, 1" + "0" * 3_000_000 + "\n", encoding="utf-8")
    assert main(["simulate", str(tmp_path / "plant.yaml")]) == 2
    _one_short_line(capsys.readouterr().err, "(3000001 characters) is beyond the range of a double")


LONG = 500_000


@pytest.mark.parametrize("change, parts", [
    ({"name": "a" * LONG}, ["name: must match", f"({LONG} characters)"]),
    ({"design": {**EXAMPLE_PLANT["design"], "precision": "q" * LONG}},
     ["design.precision: must be double or float", f"({LONG} characters)"]),
    ({"parameters": {"m": "1" * LONG + "e999", "k": 1.0}}, ["parameters.m:", "characters) is beyond the range"]),
    ({"f": ["v +* " + "p" * LONG, "-k/m*p"]}, ["f[0]: cannot parse 'v +* ppp", f"({LONG + 5} characters)"]),
    ({"f": ["v + " + "q" * LONG, "-k/m*p"]}, ["f[0]: unknown name 'qqq", f"({LONG} characters)"]),
    ({"states": ["p", "v" * (LONG // 2), "v" * (LONG // 2)]},          # the file holds at most 1 MB
     ["states[2]: duplicate name 'vvv", f"({LONG // 2} characters)"]),
    ({"design": {**EXAMPLE_PLANT["design"], "reference_model": {"poles": ["-4" + "j" * LONG, -5]}}},
     ["design.reference_model.poles[0]: '-4jjj", f"({LONG + 2} characters) is not a number"]),
])
def test_errors_quote_a_long_text_of_the_plant_file_short(tmp_path, capsys, change, parts):
    data = {**EXAMPLE_PLANT, **change}
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(data, width=10 ** 7), encoding="utf-8")
    limits = ["--max-expression-chars", str(2 * LONG), "--max-expression-nodes", str(2 * LONG)]
    assert main(["analyze", str(tmp_path / "plant.yaml"), *limits]) == 2
    _one_short_line(capsys.readouterr().err, *parts)


ARGUMENT = 100_000                  # a command-line argument holds up to 128 KiB (Linux's MAX_ARG_STRLEN)


@pytest.mark.parametrize("options, parts", [
    (["--duration", "x" + "9" * ARGUMENT], ["--duration: not a number: 'x999", f"({ARGUMENT + 1} characters)"]),
    (["--noise", "9" * ARGUMENT], ["--noise: must be a finite number, got '999", f"({ARGUMENT} characters)"]),
    (["--noise", "-1." + "0" * 400], ["--noise: must be a number from 0", "(403 characters)"]),
    (["--plant-param", "m" * ARGUMENT], ["argument --plant-param: expected NAME=VALUE", f"({ARGUMENT} characters)"]),
    # argparse's own errors
    (["--controller", "x" * ARGUMENT], ["argument --controller: invalid choice: 'xxx",
                                        f"({ARGUMENT} characters) (choose from 'tdo', 'numdiff', 'pid')"]),
    (["--controller=" + "x" * ARGUMENT], ["invalid choice: 'xxx", f"({ARGUMENT} characters) (choose from"]),
    (["--controller", "a b " * (ARGUMENT // 4)], ["invalid choice: 'a b a b", f"({ARGUMENT} characters) (choose"]),
    (["y" * ARGUMENT], [f"iol-gen: error: unrecognized arguments: {'y' * QUOTE_CHARS}… ({ARGUMENT} characters)"]),
])
def test_usage_errors_quote_a_long_argument_short(capsys, options, parts):
    with pytest.raises(SystemExit) as info:
        main(["simulate", "plant.yaml", *options])
    error = capsys.readouterr().err.splitlines()[-1]
    assert info.value.code == 2 and len(error) < 300, error[:500]
    for part in parts:
        assert part in error, error


def test_an_unknown_plant_param_is_quoted_short(tmp_path, capsys):
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(EXAMPLE_PLANT), encoding="utf-8")
    assert main(["simulate", str(tmp_path / "plant.yaml"), "--plant-param", "q" * ARGUMENT + "=1"]) == 2
    _one_short_line(capsys.readouterr().err, "parameters: cannot override unknown parameter 'qqq",
                    f"({ARGUMENT} characters) (parameters: k, m)")


def test_a_plant_error_cuts_a_long_file_and_key_short():
    assert str(PlantError("bad", "plant.yaml", "design.tdc", 3)) == "plant.yaml:3: design.tdc: bad"
    error = str(PlantError("bad", "d/" + "f" * 2000, "k" * 100))
    assert error == f"d/{'f' * (PATH_CHARS - 2)}… (2002 characters): {'k' * 80}… (100 characters): bad"
    # a deep path (a project's, a temporary folder's) is shown whole: a cut one cannot be opened or pasted
    deep = "/tmp/pytest-of-root/pytest-476/test_a_failing_template_is_exi0/ours/controller.py.jinja"
    assert str(PlantError("bad", deep, "", 2)) == f"{deep}:2: bad" and len(deep) > QUOTE_CHARS


def test_argparses_short_errors_are_unchanged(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "plant.yaml", "--controller", "bogus", "extra"])
    assert capsys.readouterr().err.splitlines()[-1] == ("iol-gen simulate: error: argument --controller: invalid "
                                                        "choice: 'bogus' (choose from 'tdo', 'numdiff', 'pid')")
    with pytest.raises(SystemExit):
        main(["simulate", "plant.yaml", "extra"])
    assert capsys.readouterr().err.splitlines()[-1] == "iol-gen: error: unrecognized arguments: extra"


def test_an_unknown_free_key_is_quoted_short(tmp_path, capsys):
    (tmp_path / "plant.yaml").write_text(yaml.safe_dump(EXAMPLE_PLANT), encoding="utf-8")
    assert main(["tune", str(tmp_path / "plant.yaml"), "--free", "x" * ARGUMENT]) == 2
    _one_short_line(capsys.readouterr().err, "--free: unknown key 'xxx",
                    f"({ARGUMENT} characters); the keys tune can search: tdc, tdo, pid")


@pytest.mark.parametrize("command, parts", [
    (["simulate", "{long}"], [f"({ARGUMENT} characters): cannot read the file"]),
    (["simulate", "{plant}", "--csv", "{long}"], [f"({ARGUMENT} characters): --csv: cannot write"]),
    (["generate", "{plant}", "-o", "{long}"], [f"({ARGUMENT} characters): --output: cannot write"]),
    (["generate", "{plant}", "-o", "{out}", "--templates", "{long}"], [f"({ARGUMENT} characters): "]),
    (["firmware", "{out}", "--plants", "{long}"], [f"({ARGUMENT} characters): cannot read the file"]),
    (["firmware", "{long}", "--plants", "{plant}"],           # OUTDIR/NAME, and OUTDIR (made absolute) as the cause
     ["characters): cannot write", "characters))"]),
])
def test_a_long_path_argument_is_shown_short(tmp_path, capsys, command, parts):
    """The path is in the error once or twice, each cut short (it was 100 KB, 200 KB for firmware's folder)."""
    plant = tmp_path / "plant.yaml"
    plant.write_text(yaml.safe_dump(EXAMPLE_PLANT), encoding="utf-8")
    names = {"long": "x" * ARGUMENT, "plant": str(plant), "out": str(tmp_path / "out")}
    assert main([word.format(**names) for word in command]) == 2
    _one_short_line(capsys.readouterr().err, *parts, limit=600 + 2 * PATH_CHARS)     # a path is cut at PATH_CHARS
