"""Safe expression parser: Python syntax -> SymPy, by walking `ast` with a whitelist.

Nothing the user wrote is evaluated: no `eval`, `sympify` or `parse_expr` on user text.
Decimal literals become exact rationals (`0.1` is 1/10), so the analysis stays exact.

Constants (subexpressions without a declared name) must be real numbers in the normal range of a
double. The builder carries the value of every constant to 50 digits (mpmath, node by node from the
values of its operands) and checks it before SymPy sees it, so SymPy never folds a complex or an
astronomically large constant. The numbers SymPy folds into symbolic results obey the same range,
and an exact fraction of more than MAX_EXACT_DIGITS digits becomes a 30-digit Float.
"""
from __future__ import annotations

import ast
import keyword
import re
from dataclasses import dataclass
from typing import Iterable, Iterator, Mapping

import mpmath
import sympy as sp

from .dag import DOUBLE_MAX, DOUBLE_MIN, DOUBLE_RANGE, mp_namespace, propagated
from .errors import PlantError, quoted, shown

FUNCTIONS: Mapping[str, tuple[int, object]] = {
    "sin": (1, sp.sin), "cos": (1, sp.cos), "tan": (1, sp.tan),
    "asin": (1, sp.asin), "acos": (1, sp.acos), "atan": (1, sp.atan),
    "atan2": (2, sp.atan2), "sinh": (1, sp.sinh), "cosh": (1, sp.cosh),
    "tanh": (1, sp.tanh), "exp": (1, sp.exp), "log": (1, sp.log),
    "sqrt": (1, sp.sqrt), "abs": (1, sp.Abs), "sign": (1, sp.sign),
}
CONSTANTS: Mapping[str, sp.Expr] = {"pi": sp.pi}
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)
MAX_INTEGER_DIGITS = 30
MAX_EXACT_DIGITS = 300            # an exact fraction with a longer numerator or denominator is rounded
_TOKEN = re.compile(r"[A-Za-z_]\w*|\d[\d_]*\.?[\d_]*(?:[eE][-+]?\d+)?|\.\d+|\*\*|[-+*/%@&|^~<>=!]=?")

# The values of constants, for the checks only: a context of our own, so SymPy's mpmath.mp is untouched.
_MP = mpmath.MPContext()
_MP.dps = 50
_MP_NAMESPACE = mp_namespace(_MP)
_MP_FUNCTIONS: Mapping[str, object] = {
    "sin": _MP.sin, "cos": _MP.cos, "tan": _MP.tan, "asin": _MP.asin, "acos": _MP.acos,
    "atan": _MP.atan, "atan2": _MP.atan2, "sinh": _MP.sinh, "cosh": _MP.cosh, "tanh": _MP.tanh,
    "exp": _MP.exp, "log": _MP.log, "sqrt": _MP.sqrt, "abs": _MP.fabs, "sign": _MP.sign,
}
_SIGN_MATTERS = ("asin", "acos", "log", "sqrt", "sign", "atan2")   # an argument near 0 (or 1) decides them
RESOLVED = _MP.mpf("1e-40")   # a 50-digit value above this times its rounding magnitude is known, not noise
FAR_LOG = 1000        # |ln x| beyond this (ln 1.8e308 is 709.8): far outside the range, not even computed
_LONG = 10 ** MAX_EXACT_DIGITS


@dataclass(frozen=True)
class _Known:
    """A constant's value to 50 digits and the magnitude bounding its rounding (the rules of toolchain.dag:
    the value is known to within about 1e-50 of the magnitude)."""
    value: object
    magnitude: object

    @property
    def resolved(self) -> bool:
        """Exactly 0, or clearly apart from 0: a sum that cancels below its rounding is neither."""
        return self.magnitude == 0 or abs(self.value) > RESOLVED * self.magnitude


def _exact(number: sp.Rational) -> _Known:
    value = _MP.mpf(number.p) / number.q
    return _Known(value, abs(value))


@dataclass(frozen=True)
class Limits:
    """Bounds on the work one expression may cause; raise them with the CLI's --max-* options."""
    max_chars: int = 20_000
    max_nodes: int = 5_000
    max_depth: int = 100
    max_exponent: int = 64


def check_name(name: str) -> str | None:
    """Why `name` cannot be a declared symbol, or None when it can."""
    if not isinstance(name, str) or not name.isidentifier() or not name.isascii():
        return f"{quoted(name)} is not an identifier (letters, digits and _, not starting with a digit)"
    if keyword.iskeyword(name) or keyword.issoftkeyword(name):
        return f"{quoted(name)} is a Python keyword and cannot be a name here; rename it (e.g. {name}_)"
    if name in RESERVED:
        return f"{quoted(name)} is a built-in function or constant of plant expressions; rename it"
    if name.startswith("_"):
        return f"{quoted(name)} starts with '_', which is reserved for the tool's own names"
    return None


def parse_expression(text: object, symbols: Mapping[str, sp.Symbol], limits: Limits = Limits()) -> sp.Expr:
    """Parse one expression (a string or a number) into SymPy; raises PlantError without a location."""
    source, tree = _syntax_tree(text, limits)
    builder = _Builder(symbols, limits, source)
    result, _ = builder.build(tree.body, 0)
    result = builder.checked_numbers(result, result.atoms(sp.Number))
    if result.has(sp.Heaviside):
        # SymPy writes atan2(0, x) as pi*Heaviside(-x) where it knows x is real and nonzero; the analysis
        # has no step function, but has sign: H(a) = (1 + sign(a))/2, with SymPy's H(0) = 1/2
        result = result.replace(sp.Heaviside, lambda argument, *_: (1 + sp.sign(argument)) / 2)
    return result


def constant_value(text: object, limits: Limits = Limits()) -> float:
    """The double nearest the value of a constant expression (`pi/4`, `2*pi`, `sqrt(2)/2`: numbers, pi,
    + - * / ** and the functions, no names), under the rules of every constant (real, within the range of
    a double, told apart from 0); raises PlantError without a location."""
    source, tree = _syntax_tree(text, limits)
    called = {id(node.func) for node in ast.walk(tree) if isinstance(node, ast.Call)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and node.id not in CONSTANTS and id(node) not in called:
            raise PlantError(f"{quoted(node.id)} is a name; a number field takes a number or a constant expression "
                             f"such as pi/4 or sqrt(2)/2, without states or parameters")
    builder = _Builder({}, limits, source)
    _, known = builder.build(tree.body, 0)
    if not known.resolved:
        raise builder._unresolved(tree.body)
    return float(known.value)


def _syntax_tree(text: object, limits: Limits) -> tuple[str, ast.Expression]:
    """The stripped source and syntax tree of an expression, within the limits on its size."""
    if isinstance(text, bool) or text is None:
        raise PlantError(f"expected an expression, got {text!r}")
    if isinstance(text, (int, float)):
        text = repr(text)
    if not isinstance(text, str):
        raise PlantError(f"expected an expression (a string or a number), got a {type(text).__name__}")
    if not text.strip():
        raise PlantError("empty expression")
    if len(text) > limits.max_chars:
        raise PlantError(f"expression has {len(text)} characters, more than the limit {limits.max_chars} "
                         f"(raise it with --max-expression-chars)")
    tokens = len(_TOKEN.findall(text))
    if tokens > limits.max_nodes:
        raise PlantError(f"expression has {tokens} names, numbers and operators, more than the limit "
                         f"{limits.max_nodes} (raise it with --max-expression-nodes)")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise PlantError(f"cannot parse {quoted(text.strip())}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise PlantError("cannot parse expression: nested too deeply") from None
    count = sum(1 for _ in ast.walk(tree))
    if count > limits.max_nodes:
        raise PlantError(f"expression has {count} syntax nodes, more than the limit {limits.max_nodes} "
                         f"(raise it with --max-expression-nodes)")
    return text.strip(), tree


class _Builder:
    """SymPy from the syntax tree. Each node gives (expression, known): for a constant, its _Known value
    (checked real and within the range of a double), None where a name occurs."""

    def __init__(self, symbols: Mapping[str, sp.Symbol], limits: Limits, source: str):
        self.symbols = symbols
        self.limits = limits
        self.source = source
        self.lines = source.encode().splitlines(keepends=True)

    def build(self, node: ast.AST, depth: int) -> tuple[sp.Expr, _Known | None]:
        if depth > self.limits.max_depth:
            raise PlantError(f"expression nested more than {self.limits.max_depth} levels deep")
        method = getattr(self, "_" + type(node).__name__, None)
        if method is None:
            raise PlantError(f"{_describe(node)} is not allowed in a plant expression "
                             f"(allowed: numbers, declared names, + - * / **, pi and "
                             f"{', '.join(sorted(FUNCTIONS))})")
        result, known = method(node, depth + 1)
        if result.has(sp.I):
            raise PlantError(f"{shown(self._text(node))} is not real")
        if result.has(sp.nan, sp.zoo, sp.oo, -sp.oo):
            raise PlantError(f"{shown(self._text(node))} is undefined (division by zero or an infinite value)")
        result = self.checked_numbers(result, _top_numbers(result), node)
        if result.is_Rational:
            known = _exact(result)      # SymPy folded it exactly: carry no rounding on
        return result, known

    def _text(self, node: ast.AST | None = None) -> str:
        """The source text of `node`, or the whole expression (ast.get_source_segment without splitting
        the source into lines on every call)."""
        if node is None:
            return self.source
        first, last = node.lineno - 1, node.end_lineno - 1
        if first == last:
            return self.lines[first][node.col_offset:node.end_col_offset].decode()
        return (self.lines[first][node.col_offset:] + b"".join(self.lines[first + 1:last])
                + self.lines[last][:node.end_col_offset]).decode()

    def checked_numbers(self, expr: sp.Expr, numbers: Iterable[sp.Number], node: ast.AST | None = None) -> sp.Expr:
        """`expr` (built from `node`) with its `numbers` checked to lie within the range of a double, and
        exact fractions of more than MAX_EXACT_DIGITS digits replaced by 30-digit Floats of the same value."""
        long = {}
        for number in numbers:
            value = _MP.mpf(number.p) / number.q if number.is_Rational else _MP.mpf(number)
            if value and not DOUBLE_MIN <= abs(value) <= DOUBLE_MAX:
                raise PlantError(f"{shown(self._text(node))} contains the number {_MP.nstr(value, 5)}, {DOUBLE_RANGE}")
            if number.is_Rational and max(abs(number.p), number.q) >= _LONG:
                long[number] = sp.Float(number, 30)
        return expr.xreplace(long) if long else expr

    def _function(self, node: ast.AST, kind: str, args: list, value, mags: list) -> _Known:
        """The known value of a function node (`kind` as in toolchain.dag) of value `value`, made sure to
        be real, with the rounding of its arguments carried through its slope."""
        if isinstance(value, _MP.mpc):
            if value.imag:
                raise PlantError(f"{shown(self._text(node))} is not real")
            value = value.real
        return self._checked(node, value, abs(value) + propagated(kind, args, value, mags, _MP_NAMESPACE, RESOLVED))

    def _checked(self, node: ast.AST, value, magnitude) -> _Known:
        """The known value of a real constant, made sure to be finite and within the range of a double."""
        if not _MP.isfinite(value):
            raise PlantError(f"{shown(self._text(node))} is undefined (division by zero or an infinite value)")
        known = _Known(value, magnitude)
        if value and not DOUBLE_MIN <= abs(value) <= DOUBLE_MAX:
            raise self._unresolved(node) if not known.resolved else self._outside(node, value)
        return known

    def _outside(self, node: ast.AST, value: object = None) -> PlantError:
        equals = "" if value is None else f" = {_MP.nstr(value, 5)}"
        return PlantError(f"{shown(self._text(node))}{equals} is {DOUBLE_RANGE}")

    def _unresolved(self, node: ast.AST) -> PlantError:
        return PlantError(f"{shown(self._text(node))} cannot be told from 0 in 50-digit arithmetic (its terms cancel); "
                          f"write its value, or 0")

    def _Constant(self, node: ast.Constant, depth: int) -> tuple[sp.Expr, _Known]:
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PlantError(f"{quoted(value)} is not a number")
        if isinstance(value, int):
            if abs(value) >= 10 ** MAX_INTEGER_DIGITS:
                raise PlantError(f"integer literal with more than {MAX_INTEGER_DIGITS} digits; "
                                 f"write it in floating-point notation (1e40)")
            number = sp.Integer(value)
        else:
            literal = self._text(node).replace("_", "")
            if value != value or value in (float("inf"), float("-inf")):
                raise PlantError(f"{shown(literal)} is not a finite number")
            number = sp.Rational(literal)
        known = _exact(number)
        return number, self._checked(node, known.value, known.magnitude)

    def _Name(self, node: ast.Name, depth: int) -> tuple[sp.Expr, _Known | None]:
        if node.id in self.symbols:
            return self.symbols[node.id], None
        if node.id in CONSTANTS:
            return CONSTANTS[node.id], _Known(_MP.pi, _MP.pi)
        if node.id in FUNCTIONS:
            raise PlantError(f"{quoted(node.id)} is a function: call it, as in {node.id}(x)")
        raise PlantError(f"unknown name {quoted(node.id)} (declare it in states or parameters)")

    def _UnaryOp(self, node: ast.UnaryOp, depth: int) -> tuple[sp.Expr, _Known | None]:
        operand, known = self.build(node.operand, depth)
        if isinstance(node.op, ast.USub):
            return -operand, None if known is None else _Known(-known.value, known.magnitude)
        if isinstance(node.op, ast.UAdd):
            return operand, known
        raise PlantError(f"operator {_describe(node.op)} is not allowed (allowed: + - * / **)")

    def _BinOp(self, node: ast.BinOp, depth: int) -> tuple[sp.Expr, _Known | None]:
        op = type(node.op)
        if op not in (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow):
            raise PlantError(f"operator {_describe(node.op)} is not allowed (allowed: + - * / **)")
        if op is ast.Pow:
            return self._power(node, depth)
        # a + b - c + ... is a left-deep chain: walk it without recursion, so long sums are not "deep";
        # SymPy combines the terms once, and the value of each constant partial sum is checked on the way
        family = (ast.Add, ast.Sub) if op in (ast.Add, ast.Sub) else (ast.Mult, ast.Div)
        chain: list[ast.BinOp] = []
        head: ast.AST = node
        while isinstance(head, ast.BinOp) and type(head.op) in family:
            chain.append(head)
            head = head.left
        first, known = self.build(head, depth)
        terms = [first]
        for partial in reversed(chain):
            term, term_known = self.build(partial.right, depth)
            kind = type(partial.op)
            if kind is ast.Sub:
                term, term_known = -term, None if term_known is None else _Known(-term_known.value,
                                                                                 term_known.magnitude)
            elif kind is ast.Div:
                if term == 0 or term_known is not None and term_known.value == 0 and term_known.resolved:
                    raise PlantError(f"division by zero in {quoted(self._text(partial))}")
                if term_known is not None and not term_known.resolved:
                    raise self._unresolved(partial.right)
                term = 1 / term
                if term_known is not None:    # 1/t keeps the relative rounding of t
                    v, m = term_known.value, term_known.magnitude
                    term_known = _Known(1 / v, m / (v * v))
            terms.append(term)
            if known is not None and term_known is not None:
                if family[0] is ast.Add:
                    value, magnitude = known.value + term_known.value, known.magnitude + term_known.magnitude
                else:
                    value, magnitude = known.value * term_known.value, known.magnitude * term_known.magnitude
                known = self._checked(partial, value, magnitude)
            else:
                known = None
        return (sp.Add(*terms) if family[0] is ast.Add else sp.Mul(*terms)), known

    def _power(self, node: ast.BinOp, depth: int) -> tuple[sp.Expr, _Known | None]:
        left, base = self.build(node.left, depth)
        right, exponent = self.build(node.right, depth)
        if exponent is not None and not abs(exponent.value) <= self.limits.max_exponent:
            raise PlantError(f"exponent {right} in {quoted(self._text(node))} exceeds "
                             f"the limit {self.limits.max_exponent} (raise it with --max-exponent)")
        if base is not None and not base.resolved and not (right.is_Integer and right > 0):
            raise self._unresolved(node.left)       # its sign or its zero decides the power
        if base is not None and base.value == 0 and exponent is not None and exponent.value < 0:
            raise PlantError(f"division by zero in {quoted(self._text(node))}")
        known = None
        if base is not None and exponent is not None:
            known = self._function(node, "pow", [base.value, exponent.value],
                                   self._power_value(node, base.value, exponent.value, left, right),
                                   [base.magnitude, exponent.magnitude])
            awkward = not right.is_Integer and not (
                right.is_Rational and max(abs(right.p), right.q) <= self.limits.max_exponent)
            long = left.is_Rational and right.is_Integer and \
                max(abs(left.p), left.q).bit_length() * abs(right) > _LONG.bit_length()
            if awkward or long or left.is_Float:
                # SymPy would search for exact roots of big numbers (awkward exponent), write out an exact
                # fraction of thousands of digits, or multiply the rounding error of a Float by the exponent:
                # the 30-digit rounding of the tracked value is exact enough for a constant
                return sp.Float(known.value, 30), known
        result = left ** right
        if result.is_Pow and result.exp.is_number and not abs(result.exp) <= self.limits.max_exponent:
            raise PlantError(f"{quoted(self._text(node))} is a power {result.exp}, beyond the "
                             f"limit {self.limits.max_exponent} (raise it with --max-exponent)")
        return result, known

    def _power_value(self, node: ast.BinOp, base, exponent, left: sp.Expr, right: sp.Expr) -> object:
        """base**exponent; a power far beyond the double's range is refused before it is computed."""
        if base == 0:
            return _MP.mpf(0) if exponent > 0 else _MP.mpf(1)
        if abs(exponent * _MP.log(abs(base))) > FAR_LOG:
            raise self._outside(node)
        value = base ** exponent
        if isinstance(value, _MP.mpc) and right.is_Rational and right.q % 2:
            root = f"{-left if (-left).is_Integer else f'({-left})'}**({right})"
            raise PlantError(f"{shown(self._text(node))} is not real: the principal root of a negative number is "
                             f"complex; for the real root write {f'-({root})' if right.p % 2 else root}")
        return value

    def _Call(self, node: ast.Call, depth: int) -> tuple[sp.Expr, _Known | None]:
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else _describe(node.func)
            raise PlantError(f"call of {quoted(name)} is not allowed (functions: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords:
            raise PlantError(f"{node.func.id}() takes no keyword arguments")
        name = node.func.id
        arity, function = FUNCTIONS[name]
        if len(node.args) != arity or any(isinstance(a, ast.Starred) for a in node.args):
            raise PlantError(f"{name}() takes {arity} argument{'s' if arity > 1 else ''}, "
                             f"got {len(node.args)}")
        built = [self.build(arg, depth) for arg in node.args]
        args = [known for _, known in built]
        known = None
        if all(a is not None for a in args):
            if name in _SIGN_MATTERS:
                for argument, a in zip(node.args, args):
                    if not a.resolved:
                        raise self._unresolved(argument)
            if name in ("exp", "sinh", "cosh") and abs(args[0].value) > FAR_LOG:
                raise self._outside(node)
            if name == "atan2" and args[0].value == 0 and args[1].value == 0:
                raise PlantError(f"{shown(self._text(node))} is undefined (the point (0, 0) has no angle)")
            value = _MP_FUNCTIONS[name](*(a.value for a in args))
            if name == "sqrt":           # the DAG's u**(1/2), with an exact exponent
                known = self._function(node, "pow", [args[0].value, _MP.mpf(0.5)], value, [args[0].magnitude, 0])
            else:
                known = self._function(node, name, [a.value for a in args], value, [a.magnitude for a in args])
        return function(*(expr for expr, _ in built)), known


def _top_numbers(expr: sp.Expr) -> Iterator[sp.Number]:
    """The numbers SymPy folds into the top of `expr`: the coefficient of a product, of each term of a
    sum, and numeric bases of powers (O(number of arguments), no walk of the tree)."""
    for term in expr.args if expr.is_Add else (expr,):
        for factor in term.args if term.is_Mul else (term,):
            base = factor.base if factor.is_Pow else factor
            if base.is_Number:
                yield base


def _describe(node: ast.AST) -> str:
    names = {
        "Attribute": "attribute access", "Subscript": "subscripting", "Lambda": "a lambda",
        "Compare": "a comparison", "BoolOp": "a boolean operator", "IfExp": "a conditional",
        "List": "a list", "Tuple": "a tuple", "Dict": "a dict", "Set": "a set",
        "ListComp": "a comprehension", "GeneratorExp": "a generator", "DictComp": "a comprehension",
        "SetComp": "a comprehension", "JoinedStr": "an f-string", "NamedExpr": "an assignment",
        "Await": "await", "Yield": "yield", "YieldFrom": "yield", "Starred": "unpacking",
        "BitAnd": "&", "BitOr": "|", "BitXor": "^", "LShift": "<<", "RShift": ">>",
        "FloorDiv": "//", "Mod": "%", "MatMult": "@", "Invert": "~", "Not": "not",
    }
    return names.get(type(node).__name__, type(node).__name__)
