"""The layout of the generated files (docs/generated-code.md#layout): every line of every generated C,
header and Python file at most 100 characters, no trailing whitespace, no tab, a newline at the end,
for every plant in plants/, a float MIMO build and plants with long names; and the layout is only
layout: the C has the same tokens, the Python the same syntax tree, and the comments the same words,
as a rendering of the same templates in which no line is broken."""
from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

from toolchain import api, render as render_module
from toolchain.firmware import render_example
from toolchain.lower import lower
from toolchain.render import WIDTH, c_code, c_trailing_comments, python_code, render
from toolchain.spec import load_plant

from conftest import PLANTS

DESIGNED = sorted(p for p in PLANTS.glob("*.yaml") if "\ndesign:" in p.read_text() and p.stem != "unicycle")
LONG_NAME = "the_plant_name_25_letters"      # the longest for which the rule holds (docs/generated-code.md)

# ----------------------------------------------------------------------------------------
# The token streams the layout must leave as they were.

C_TOKEN = re.compile(r"""/\*.*?\*/|"[^"\n]*"|[A-Za-z_]\w*|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?[A-Za-z]*"""
                     r"""|->|\+\+|&&|\|\||[<>=!]=|\S""", re.S)


def c_tokens(text: str) -> tuple[list[str], list[str]]:
    """(the C tokens outside comments, the words of the comments), both in order."""
    code, words = [], []
    for token in C_TOKEN.findall(text):
        if token.startswith("/*"):
            words += [w for w in token[2:-2].split() if w != "*"]
        else:
            code.append(token)
    return code, words


def python_tree(text: str) -> tuple[str, list[str]]:
    """(the syntax tree, with the whitespace of every string normalized; the words of the comments)."""
    tree = ast.parse(text)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            node.value = " ".join(node.value.split())
    words = [w for token in tokenize.generate_tokens(io.StringIO(text).readline)
             if token.type == tokenize.COMMENT for w in token.string[1:].split()]
    return ast.dump(tree), words


def same_tokens(name: str, laid_out: str, unbroken: str) -> None:
    if name.endswith(".py"):
        assert python_tree(laid_out) == python_tree(unbroken), name
    elif name.endswith((".c", ".h")):
        assert c_tokens(laid_out) == c_tokens(unbroken), name


UNBROKEN_FILTERS = {          # the layout filters with no line broken: the statements as lowered
    "c_code": lambda text, indent=0: text,
    "python_code": lambda text, indent=0: text,
    "c_parameters": lambda text, indent=0: text,
    "c_comment": lambda text, indent=0: f"/* {text} */",
    "python_comment": lambda text, indent=0: f"# {text}",
    "c_trailing_comments": lambda block: block,
    "python_trailing_comments": lambda block: block,
    "reflow": lambda block, prefix="", following=None: block,
}


# ----------------------------------------------------------------------------------------
# The generations checked: every plant, a float MIMO build, long names.

def _renamed(path: Path, folder: Path) -> Path:
    text = re.sub(r"^name: *\S+", f"name: {LONG_NAME}", path.read_text(), count=1, flags=re.M)
    copy = folder / path.name
    copy.write_text(text)
    return copy


@pytest.fixture(scope="module")
def generations(tmp_path_factory):
    folder = tmp_path_factory.mktemp("long_names")
    cases = {p.stem: api.generate(load_plant(p), force=True) for p in DESIGNED}
    cases["two_link_arm_float"] = api.generate(load_plant(PLANTS / "two_link_arm.yaml"), force=True,
                                               precision="float")
    for stem in ("pneumatic_servo", "two_link_arm"):
        cases[f"{stem}_long_name"] = api.generate(load_plant(_renamed(PLANTS / f"{stem}.yaml", folder)), force=True)
    return cases


def test_the_cases_cover_float_mimo_and_every_plant(generations):
    precisions = {(g.plant.is_mimo, g.design.precision) for g in generations.values()}
    assert precisions == {(False, "double"), (False, "float"), (True, "double"), (True, "float")}
    assert len(DESIGNED) >= 10 and len(LONG_NAME) == 25


def files_of(generation) -> dict[str, str]:
    return {**generation.files, "main.c": render_example(generation)}


def test_every_line_fits_in_100_characters(generations):
    too_long = []
    for case, generation in generations.items():
        for name, text in files_of(generation).items():
            assert text.endswith("\n") and not text.endswith("\n\n"), (case, name)
            for number, line in enumerate(text.split("\n")[:-1], 1):
                assert "\t" not in line and line == line.rstrip(), (case, name, number, line)
                if name != "summary.json" and len(line) > WIDTH:
                    too_long.append(f"{case}/{name}:{number}: {len(line)} characters")
    assert not too_long, "\n".join(too_long)


def test_the_layout_changes_no_token(generations, monkeypatch):
    unbroken = {}
    with monkeypatch.context() as patch:
        patch.setattr(render_module, "LAYOUT_FILTERS", UNBROKEN_FILTERS)
        for case, generation in generations.items():
            spec = lower(generation.design, generation.plant.sha256)
            unbroken[case] = {**render(spec), "main.c": render_example(generation)}
    for case, generation in generations.items():
        laid_out = files_of(generation)
        assert laid_out.keys() - {"summary.json"} == unbroken[case].keys()
        assert any(len(line) > WIDTH for text in unbroken[case].values() for line in text.split("\n"))
        for name, text in unbroken[case].items():
            same_tokens(f"{case}/{name}", laid_out[name], text)


def test_the_token_check_sees_a_changed_token():
    code, _ = c_tokens("const float u = a * b + c; /* u */")
    assert code != c_tokens("const float u = a * (b + c); /* u */")[0]
    assert c_tokens("x = 1.5e-05f; /* one */")[0] == ["x", "=", "1.5e-05f", ";"]
    assert python_tree("u = (a +\n     b)  # u\n") == python_tree("u = a + b  # u\n")
    assert python_tree("u = a + b\n") != python_tree("u = a - b\n")


# ----------------------------------------------------------------------------------------
# The line breaker itself.

STATEMENT = ("const servo_real_t w = SERVO_ALPHA * s->w_history[slot_ds] + SERVO_ALPHA_B_HAT * (u - "
             "s->u_history[slot_ds]) + SERVO_K_3 * e + 1.2269938650306748e-05 * (s->zhat[0] - y) + "
             "(-3.5e+12) * (s->zhat[1] - s->zhat[2] * SERVO_SAMPLE_TIME);")


@pytest.mark.parametrize("indent", [0, 4, 8, 40])
def test_a_broken_statement_joins_back_to_itself(indent):
    lines = c_code(STATEMENT, indent).split("\n")
    assert len(lines) > 1 and indent + len(lines[0]) <= WIDTH
    assert all(len(line) <= WIDTH for line in lines[1:])
    assert " ".join(line.strip() for line in lines) == STATEMENT
    # every line but the last ends with an operator or a comma: no number or name is cut
    assert all(re.search(r"(?:[-+*/?:,=<>]|&&|\|\|)$", line) for line in lines[:-1])


def test_python_is_broken_inside_brackets_only():
    statement = "w = " + " + ".join(f"K_{i} * (u_{i} - u_history[slot_ds][{i}])" for i in range(6))
    text = python_code(statement, 8)
    assert len(text.split("\n")) > 1 and all(len(line) <= WIDTH for line in (" " * 8 + text).split("\n"))
    assert text.startswith("w = (") and ast.dump(ast.parse(text)) == ast.dump(ast.parse(statement))


def test_a_line_that_fits_is_left_alone():
    assert c_code("const float e = s->zhat[0] - y;", 4) == "const float e = s->zhat[0] - y;"
    assert python_code("e = zhat[0] - y", 8) == "e = zhat[0] - y"



LITERAL = '"y, r + u, (w, v), x"'      # commas, an operator and brackets inside a string


@pytest.mark.parametrize("layout, statement", [
    (c_code, "log_values(s, " + ", ".join(f"value_{i}" for i in range(8)) + f", {LITERAL}, "
     "(u_history[0] + u_history[1]) * gain);"),
    (python_code, "note = describe(" + ", ".join(f"value_{i}" for i in range(7)) + f", {LITERAL}, (u_0 + u_1) * gain)"),
])
def test_a_string_literal_is_never_broken_and_its_brackets_do_not_count(layout, statement):
    """The literal straddles column 100: a break after its first comma would split it (C: an unterminated
    string; Python: a syntax error); the breaker split this very literal before it skipped literals."""
    text = layout(statement, 4)
    lines = text.split("\n")
    assert len(lines) == 2 and 4 + len(lines[0]) <= WIDTH and len(lines[1]) <= WIDTH
    assert lines[1].lstrip().startswith(LITERAL)
    if layout is python_code:
        assert ast.dump(ast.parse(text)) == ast.dump(ast.parse(statement))
    else:
        assert " ".join(line.strip() for line in lines) == statement and c_tokens(text) == c_tokens(statement)


def test_a_bracket_in_a_string_literal_does_not_count():
    """A ")" in a literal closed describe's bracket for the breaker: the lines after it were aligned one past
    the outer parenthesis (column 12) instead of one past describe's (column 21)."""
    statement = 'note = describe(")", ' + ", ".join(f"value_{i}" for i in range(14)) + ")"
    lines = python_code(statement, 4).split("\n")
    assert len(lines) == 2 and lines[0].startswith('note = (describe(")", ')
    assert len(lines[1]) - len(lines[1].lstrip()) == 4 + len("note = (describe(")


def test_a_preprocessor_line_is_never_broken():
    """A macro ends at its line's end: c_code broke a long #define inside its brackets, and so did
    c_trailing_comments' layout of the code once it moved the comment above (the macro cut short, the rest
    of its body stray code)."""
    define = "#define DEMO_GAIN (" + " + ".join(f"DEMO_K_{i} * DEMO_X_{i}" for i in range(8)) + ")"
    assert len(define) > WIDTH and c_code(define) == define
    block = define + "  /* the gain */\n#define DEMO_ONE 1.0  /* one */"
    assert c_trailing_comments(block).split("\n") == ["/* the gain */", define, "/* one */", "#define DEMO_ONE 1.0"]
