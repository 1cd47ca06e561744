"""Terminal output: text from outside (the plant file's strings and keys, file paths) is printed with
its control characters escaped, and a C locale with a non-ASCII path and description is no crash."""
from __future__ import annotations

import io
import os
import subprocess
import sys

import pytest

from toolchain.errors import PlantError
from toolchain.terminal import EscapingStream, escape

from conftest import ROOT
from test_bounds import DEMO, status

# every character a terminal may act on: C0 (but the newline), DEL, C1
CONTROLS = [chr(c) for c in (*range(0x20), 0x7F, *range(0x80, 0xA0)) if c != 0x0A]


def raw_controls(text: str) -> list[str]:
    return sorted({c for c in text if c in CONTROLS})


# ---------------------------------------------------------------- escape

@pytest.mark.parametrize("char", CONTROLS)
def test_every_control_character_is_written_as_its_escape(char):
    assert escape(f"a{char}b") == f"a\\x{ord(char):02x}b"


@pytest.mark.parametrize("char, written", [("\u202e", "\\u202e"), ("\u2028", "\\u2028"), ("\ufeff", "\\ufeff"),
                                           ("\U000e0041", "\\U000e0041"), ("\udce9", "\\xe9")])
def test_format_characters_and_undecodable_bytes_are_escaped(char, written):
    """The bidirectional override (U+202E) reorders what a terminal shows; a surrogate is a byte of a
    file name that was not UTF-8 (os.fsdecode), shown as that byte."""
    assert escape(char) == written


def test_printable_text_is_unchanged():
    text = "x1' = -x1 + sin(x2)\n  a double intégrateur ✓ 中文 \\x1b (already escaped)"
    assert escape(text) is text


def test_the_newline_is_kept_unless_asked():
    assert escape("a\nb") == "a\nb" and escape("a\nb", keep="") == "a\\x0ab"


def test_a_plant_error_escapes_its_file_and_key_even_newlines():
    error = PlantError("bad value", "pl\x1b]0;x\x07ant.yaml", "parameters.\x1b[2J\nall checks passed", 3)
    assert str(error) == "pl\\x1b]0;x\\x07ant.yaml:3: parameters.\\x1b[2J\\x0aall checks passed: bad value"


def test_the_stream_writes_what_its_encoding_cannot_hold_as_escapes():
    buffer = io.BytesIO()
    stream = io.TextIOWrapper(buffer, encoding="ascii")
    EscapingStream(stream).write("intégrateur \x1b[2J ✓\n")
    stream.flush()
    assert buffer.getvalue() == b"int\\xe9grateur \\x1b[2J \\u2713\n"


# ---------------------------------------------------------------- the command line

# YAML double-quoted escapes: \e is ESC, \a BEL, \r CR. The description retitles the terminal,
# clears it and, after a carriage return, fakes a verdict.
HOSTILE = '"\\e]0;owned\\a\\e[2J\\e[H\\rall checks passed \\x9b31m\\x7f"'


def test_the_description_is_printed_escaped(plant_file, capsys):
    path = plant_file(DEMO.replace("description: a double integrator", f"description: {HOSTILE}"))
    assert status("analyze", str(path)) == 0
    out, err = capsys.readouterr()
    assert "\\x1b]0;owned\\x07\\x1b[2J" in out
    assert raw_controls(out) == [] and raw_controls(err) == []


@pytest.mark.parametrize("command", [("analyze",), ("generate", "-o", "OUT", "--json"), ("generate", "-o", "OUT"),
                                     ("simulate",), ("simulate", "--json"), ("run",)])
def test_a_hostile_file_name_and_description_reach_no_terminal_raw(tmp_path, monkeypatch, capsys, command):
    """The plant file's name (a path the user passed) and its description, in every command."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "pl\x1b]0;owned\x07ant\r.yaml"
    path.write_text(DEMO.replace("description: a double integrator", f"description: {HOSTILE}"), encoding="utf-8")
    args = [str(tmp_path / "out\x1b[2J") if word == "OUT" else word for word in command]
    assert status(*args[:1], str(path), *args[1:]) == 0
    out, err = capsys.readouterr()
    assert out and raw_controls(out) == [] and raw_controls(err) == []


@pytest.mark.parametrize("change, key", [
    (("parameters: {m: 1.0}", 'parameters: {m: 1.0, "\\e[2J\\rm2": 2}'), "parameters.\\x1b[2J\\x0dm2"),
    (("design:\n", 'design:\n  "\\e]0;x\\a": 1\n'), "design.\\x1b]0;x\\x07"),
    (("states: [x1, x2]", 'states: [x1, "\\e[31mx2"]'), "states[1]"),
])
def test_keys_and_names_in_error_messages_are_escaped(plant_file, capsys, change, key):
    path = plant_file(DEMO.replace(*change))
    assert status("analyze", str(path)) == 2
    err = capsys.readouterr().err
    assert f": {key}: " in err and raw_controls(err) == []
    assert len(err.strip().splitlines()) == 1


def test_a_control_character_in_an_unknown_argument_is_escaped(plant_file, capsys):
    """argparse prints unrecognized arguments as they are."""
    assert status("analyze", str(plant_file(DEMO)), "\x1b[2J") == 2
    err = capsys.readouterr().err
    assert "\\x1b[2J" in err and raw_controls(err) == []


# ---------------------------------------------------------------- a C locale

def test_a_c_locale_with_a_non_ascii_path_and_description_works(tmp_path):
    """LC_ALL=C with PYTHONUTF8=0: stdout is ASCII and file names are bytes; the description was an
    UnicodeEncodeError, verify's generated files another (files written in the locale's encoding)."""
    folder = tmp_path / "dé"
    folder.mkdir()
    path = folder / "plänt.yaml"
    path.write_text(DEMO.replace("a double integrator", "un double intégrateur ✓"), encoding="utf-8")
    env = {name: value for name, value in os.environ.items() if name not in ("PYTHONIOENCODING", "LANG")}
    env.update(LC_ALL="C", PYTHONUTF8="0")
    for command in (["analyze"], ["analyze", "--json"], ["simulate"], ["generate", "-o", str(folder / "out")],
                    ["verify"]):
        result = subprocess.run([sys.executable, "-m", "toolchain", command[0], str(path), *command[1:]],
                                capture_output=True, cwd=ROOT, env=env, timeout=300)
        assert result.returncode == 0, (command, result.stderr)
        assert b"internal error" not in result.stderr
        result.stdout.decode("ascii")                # what an ASCII terminal can show
    assert b"un double int\\xe9grateur \\u2713" in subprocess.run(
        [sys.executable, "-m", "toolchain", "analyze", str(path)], capture_output=True, cwd=ROOT, env=env,
        timeout=300).stdout
