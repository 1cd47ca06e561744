"""Presentation MathML for the design report: plant names written as a reader expects them (x1 with a
subscript, theta as a Greek letter, any other name as spelt), SymPy expressions, aligned equations broken
after WRAP_CHARS, matrices and numbers for people (docs/report.md, how names are written).
"""
from __future__ import annotations

import html.entities
import math
import re
from typing import Iterable, Sequence

import numpy as np
import sympy as sp
from markupsafe import Markup, escape
from sympy.printing.mathml import MathMLPresentationPrinter

WRAP_CHARS = 72                # a sum longer than this (in SymPy text) is written over several rows
XML_ENTITIES = {"amp", "lt", "gt", "quot", "apos"}
# the names written as Greek letters (SymPy's spelling: lamda); omicron and the capitals that look like Latin ones
# (Alpha, Beta, ..., Upsilon) are written as spelt, so that no two names look alike
GREEK = dict(zip("alpha beta gamma delta epsilon zeta eta theta iota kappa lamda mu nu xi pi rho sigma varsigma tau "
                 "upsilon phi chi psi omega Gamma Delta Theta Lambda Xi Pi Sigma Phi Psi Omega".split(),
                 "αβγδεζηθικλμνξπρσςτυφχψωΓΔΘΛΞΠΣΦΨΩ"))
# the names typeset with a subscript or as a Greek letter: letters, then digits or _letters (x1, th_m, theta);
# every other name (x_1, u__2, x_a_b, b_) is written as spelt (docs/report.md, how names are written)
TYPESET_NAME = re.compile(r"(?P<base>[A-Za-z]+)(?:(?P<digits>[0-9]+)|_(?P<letters>[A-Za-z]+))?\Z")


def math_markup(expr: sp.Expr) -> str:
    """An expression in presentation MathML (without the <math> element), named entities as numbers."""
    return _numeric_entities(_NamePrinter().doprint(expr))


def symbol_parts(name: str) -> tuple[str, str | None]:
    """(what is written, its subscript or None) of a plant name: x1 -> (x, 1), th_m -> (th, m), theta -> (θ, None),
    and a name of any other form as spelt, x_1 -> (x_1, None): no two names are written alike."""
    match = TYPESET_NAME.match(name)
    if match is None:
        return name, None
    base, digits, letters = match.group("base", "digits", "letters")
    return GREEK.get(base, base), digits or (GREEK.get(letters, letters) if letters else None)


class _NamePrinter(MathMLPresentationPrinter):
    """SymPy's presentation MathML, each symbol written by symbol_parts (SymPy's own writes x_1 as x1 and u__2 as
    u squared)."""

    def _print_Symbol(self, sym, style="plain"):
        base, subscript = symbol_parts(sym.name)
        element = self._identifier(base)
        if subscript is None:
            return element
        pair = self.dom.createElement("msub")
        pair.appendChild(element)
        pair.appendChild(self._identifier(subscript))
        return pair

    def _identifier(self, text: str):
        element = self.dom.createElement("mi")
        element.appendChild(self.dom.createTextNode(text))
        return element


def _numeric_entities(text: str) -> str:
    def number(match: re.Match) -> str:
        name = match.group(1)
        if name in XML_ENTITIES:
            return match.group(0)
        return "".join(f"&#x{ord(c):X};" for c in html.entities.html5[f"{name};"])
    return re.sub(r"&([A-Za-z][A-Za-z0-9]*);", number, text)


def mi(name: str) -> str:
    return f"<mi>{escape(name)}</mi>"


def mtext(text: str) -> str:
    return f"<mtext>{escape(text)}</mtext>"


def mo(symbol: str) -> str:
    return f"<mo>{escape(symbol)}</mo>"


def mn(value: float | int | str) -> str:
    return f"<mn>{escape(value if isinstance(value, str) else number_text(value))}</mn>"


def mrow(*parts: str) -> str:
    return "<mrow>" + "".join(parts) + "</mrow>"


def msub(base: str, sub: str) -> str:
    return f"<msub>{base}{sub}</msub>"


def mfrac(top: str, bottom: str) -> str:
    return f"<mfrac>{top}{bottom}</mfrac>"


TIMES = mo("\u2062")          # the invisible times between factors
SAMPLE_TIME = msub(mi("T"), mi("s"))


def over_dot(base: str) -> str:
    """The time derivative of the MathML `base`: a dot over it."""
    return f'<mover accent="true">{base}<mo>&#x2D9;</mo></mover>'


def hat(name: str) -> str:
    """An estimate: `name` with a hat (b_hat, B_hat, z_hat)."""
    return f'<mover accent="true">{mi(name)}<mo>^</mo></mover>'


def dotted(symbol: sp.Symbol) -> str:
    """x' written with a dot over it."""
    return over_dot(math_markup(symbol))


def derivative(base: str, order: int) -> str:
    """y, y', y'', y^(3) ... of the MathML `base`."""
    if order == 0:
        return base
    if order <= 3:
        return f"<msup>{base}<mo>{'′' * order}</mo></msup>"
    return f"<msup>{base}{mrow(mo('('), mn(order), mo(')'))}</msup>"


def signed(term: sp.Expr) -> tuple[bool, sp.Expr]:
    """(negative, magnitude) of a term: the sign written as a minus in front, the rest shown."""
    negative = bool(term.could_extract_minus_sign())
    return negative, -term if negative else term


def terms(expr: sp.Expr) -> list[tuple[bool, str, int]]:
    """(negative, MathML of |term|, width in characters) of each term of a sum (one term otherwise)."""
    parts = expr.as_ordered_terms() if isinstance(expr, sp.Add) else [expr]
    return [(negative, math_markup(shown), len(str(shown))) for negative, shown in map(signed, parts)]


def equation_rows(lhs: str, rhs: Sequence[tuple[bool, str, int]] | sp.Expr, label: str = "") -> list[str]:
    """The mtr rows of `lhs = rhs`, a long sum broken after WRAP_CHARS characters, the label in the last column."""
    parts = terms(rhs) if isinstance(rhs, sp.Basic) else list(rhs)
    lines: list[list[tuple[bool, str, int]]] = [[]]
    width = 0
    for part in parts:
        if lines[-1] and width + part[2] > WRAP_CHARS:
            lines.append([])
            width = 0
        lines[-1].append(part)
        width += part[2] + 3
    rows = []
    for i, line in enumerate(lines):
        text = "".join((mo("−") if negative else (mo("+") if j or i else "")) + shown
                       for j, (negative, shown, _) in enumerate(line))
        rows.append("<mtr>" + f"<mtd>{lhs if i == 0 else ''}</mtd><mtd>{mo('=') if i == 0 else ''}</mtd>"
                    f"<mtd>{mrow(text)}</mtd><mtd>{mtext(label) if i == len(lines) - 1 and label else ''}</mtd></mtr>")
    return rows


def math_block(rows: Iterable[str], label: str) -> Markup:
    """A block of aligned equations (an mtable of rows from equation_rows)."""
    return Markup(f'<math display="block" aria-label="{escape(label)}"><mtable class="equations">'
                  + "".join(rows) + "</mtable></math>")


def matrix_math(rows: Sequence[Sequence[float]]) -> Markup:
    """A matrix of numbers, in parentheses."""
    cells = "".join("<mtr>" + "".join(f"<mtd>{mn(v)}</mtd>" for v in row) + "</mtr>" for row in rows)
    return inline_math(mrow(mo("("), f"<mtable>{cells}</mtable>", mo(")")))


def inline_math(content: str) -> Markup:
    return Markup(f"<math>{content}</math>")


def number_text(value: float | int) -> str:
    """A number for people: 6 significant digits; nan and inf spelt out."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    value = float(value)
    if math.isnan(value):
        return "not defined"
    if math.isinf(value):
        return "infinite" if value > 0 else "minus infinite"
    return f"{value:.6g}"


def complex_text(value: complex) -> str:
    """A complex number for people: its real part alone where the imaginary part is round-off."""
    if abs(value.imag) <= 1e-12 * max(1.0, abs(value)):
        return number_text(value.real)
    return f"{value.real:.6g} {'+' if value.imag >= 0 else '-'} {abs(value.imag):.6g}j"
