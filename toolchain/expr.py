"""Safe expression parser: Python syntax -> SymPy, by walking `ast` with a whitelist.

Nothing the user wrote is evaluated: no `eval`, `sympify` or `parse_expr` on user text.
Decimal literals become exact rationals (`0.1` is 1/10), so the analysis stays exact.
"""
from __future__ import annotations

import ast
import keyword
import re
from dataclasses import dataclass
from typing import Mapping

import sympy as sp

from .errors import PlantError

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
_TOKEN = re.compile(r"[A-Za-z_]\w*|\d[\d_]*\.?[\d_]*(?:[eE][-+]?\d+)?|\.\d+|\*\*|[-+*/%@&|^~<>=!]=?")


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
        return f"{name!r} is not an identifier (letters, digits and _, not starting with a digit)"
    if keyword.iskeyword(name) or keyword.issoftkeyword(name):
        return f"{name!r} is a Python keyword and cannot be a name here; rename it (e.g. {name}_)"
    if name in RESERVED:
        return f"{name!r} is a built-in function or constant of plant expressions; rename it"
    if name.startswith("_"):
        return f"{name!r} starts with '_', which is reserved for the tool's own names"
    return None


def parse_expression(text: object, symbols: Mapping[str, sp.Symbol], limits: Limits = Limits()) -> sp.Expr:
    """Parse one expression (a string or a number) into SymPy; raises PlantError without a location."""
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
        raise PlantError(f"cannot parse {text.strip()!r}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise PlantError(f"cannot parse expression: nested too deeply") from None
    count = sum(1 for _ in ast.walk(tree))
    if count > limits.max_nodes:
        raise PlantError(f"expression has {count} syntax nodes, more than the limit {limits.max_nodes} "
                         f"(raise it with --max-expression-nodes)")
    source = text.strip()
    return _Builder(symbols, limits, source).build(tree.body, 0)


class _Builder:
    def __init__(self, symbols: Mapping[str, sp.Symbol], limits: Limits, source: str):
        self.symbols = symbols
        self.limits = limits
        self.source = source

    def build(self, node: ast.AST, depth: int) -> sp.Expr:
        if depth > self.limits.max_depth:
            raise PlantError(f"expression nested more than {self.limits.max_depth} levels deep")
        method = getattr(self, "_" + type(node).__name__, None)
        if method is None:
            raise PlantError(f"{_describe(node)} is not allowed in a plant expression "
                             f"(allowed: numbers, declared names, + - * / **, pi and "
                             f"{', '.join(sorted(FUNCTIONS))})")
        result = method(node, depth + 1)
        if result.has(sp.I):
            raise PlantError(f"{ast.get_source_segment(self.source, node) or 'expression'} is not real")
        if result.has(sp.nan, sp.zoo, sp.oo, -sp.oo):
            raise PlantError(f"{ast.get_source_segment(self.source, node) or 'expression'} is undefined "
                             f"(division by zero or an infinite value)")
        return result

    def _Constant(self, node: ast.Constant, depth: int) -> sp.Expr:
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PlantError(f"{value!r} is not a number")
        if isinstance(value, int):
            if abs(value) >= 10 ** MAX_INTEGER_DIGITS:
                raise PlantError(f"integer literal with more than {MAX_INTEGER_DIGITS} digits; "
                                 f"write it in floating-point notation (1e40)")
            return sp.Integer(value)
        literal = (ast.get_source_segment(self.source, node) or repr(value)).replace("_", "")
        if value != value or value in (float("inf"), float("-inf")):
            raise PlantError(f"{literal} is not a finite number")
        return sp.Rational(literal)

    def _Name(self, node: ast.Name, depth: int) -> sp.Expr:
        if node.id in self.symbols:
            return self.symbols[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        if node.id in FUNCTIONS:
            raise PlantError(f"{node.id!r} is a function: call it, as in {node.id}(x)")
        raise PlantError(f"unknown name {node.id!r} (declare it in states or parameters)")

    def _UnaryOp(self, node: ast.UnaryOp, depth: int) -> sp.Expr:
        operand = self.build(node.operand, depth)
        if isinstance(node.op, ast.USub):
            return -operand
        if isinstance(node.op, ast.UAdd):
            return operand
        raise PlantError(f"operator {_describe(node.op)} is not allowed (allowed: + - * / **)")

    def _BinOp(self, node: ast.BinOp, depth: int) -> sp.Expr:
        op = type(node.op)
        if op not in (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow):
            raise PlantError(f"operator {_describe(node.op)} is not allowed (allowed: + - * / **)")
        if op is ast.Pow:
            return self._power(node, depth)
        # a + b - c + ... is a left-deep chain: walk it without recursion, so long sums are not "deep"
        family = (ast.Add, ast.Sub) if op in (ast.Add, ast.Sub) else (ast.Mult, ast.Div)
        chain: list[tuple[type, ast.AST]] = []
        head: ast.AST = node
        while isinstance(head, ast.BinOp) and type(head.op) in family:
            chain.append((type(head.op), head.right))
            head = head.left
        terms = [self.build(head, depth)]
        for kind, operand in reversed(chain):
            value = self.build(operand, depth)
            if kind is ast.Sub:
                value = -value
            elif kind is ast.Div:
                if value == 0:
                    raise PlantError(f"division by zero in {ast.get_source_segment(self.source, node)!r}")
                value = 1 / value
            terms.append(value)
        return sp.Add(*terms) if family[0] is ast.Add else sp.Mul(*terms)

    def _power(self, node: ast.BinOp, depth: int) -> sp.Expr:
        left = self.build(node.left, depth)
        right = self.build(node.right, depth)
        if right.is_number and not (abs(right) <= self.limits.max_exponent):
            raise PlantError(f"exponent {right} in {ast.get_source_segment(self.source, node)!r} exceeds "
                             f"the limit {self.limits.max_exponent} (raise it with --max-exponent)")
        if left == 0 and right.is_number and right.is_negative:
            raise PlantError(f"division by zero in {ast.get_source_segment(self.source, node)!r}")
        if left.is_number and right.is_number and not right.is_Integer and not (
                right.is_Rational and max(abs(right.p), right.q) <= self.limits.max_exponent):
            # a number to a power with a large numerator or denominator: SymPy would search for exact
            # roots of big numbers; a 30-digit value is exact enough for a constant
            value = sp.Float(left, 30) ** sp.Float(right, 30)
            if not value.is_real:
                raise PlantError(f"{ast.get_source_segment(self.source, node)} is not real")
            return value
        result = left ** right
        if result.is_Pow and result.exp.is_number and not abs(result.exp) <= self.limits.max_exponent:
            raise PlantError(f"{ast.get_source_segment(self.source, node)!r} is a power {result.exp}, beyond the "
                             f"limit {self.limits.max_exponent} (raise it with --max-exponent)")
        return result

    def _Call(self, node: ast.Call, depth: int) -> sp.Expr:
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else _describe(node.func)
            raise PlantError(f"call of {name!r} is not allowed (functions: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords:
            raise PlantError(f"{node.func.id}() takes no keyword arguments")
        arity, function = FUNCTIONS[node.func.id]
        if len(node.args) != arity or any(isinstance(a, ast.Starred) for a in node.args):
            raise PlantError(f"{node.func.id}() takes {arity} argument{'s' if arity > 1 else ''}, "
                             f"got {len(node.args)}")
        return function(*(self.build(arg, depth) for arg in node.args))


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
