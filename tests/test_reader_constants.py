"""The reader's policy for constants (toolchain/expr.py): a subexpression without a declared name must be a
real number in the normal range of a double, and so must every number SymPy folds into a result; exact
values stay exact, except fractions of more than 300 digits, which become 30-digit Floats."""
from __future__ import annotations

import pytest
import sympy as sp

from toolchain.errors import PlantError
from toolchain.expr import Limits, parse_expression

from test_fuzz_reader import READ_SECONDS, cpu_time_bound

x1 = sp.Symbol("x1", real=True)
OUTSIDE = "outside the range of a double (about 2.2e-308 to 1.8e308)"


def read(text: str, limits: Limits = Limits()) -> sp.Expr:
    with cpu_time_bound(READ_SECONDS):
        return parse_expression(text, {"x1": x1}, limits)


def refused(text: str, limits: Limits = Limits()) -> str:
    with cpu_time_bound(READ_SECONDS), pytest.raises(PlantError) as info:
        parse_expression(text, {"x1": x1}, limits)
    return info.value.message


@pytest.mark.parametrize("text, expected", [
    ("0.1*x1", sp.Rational(1, 10) * x1),
    ("sqrt(2)*x1", sp.sqrt(2) * x1),
    ("pi/4*x1", sp.pi / 4 * x1),
    ("exp(-700)*x1", sp.exp(-700) * x1),
    ("cosh(710)*x1", sp.cosh(710) * x1),
    ("asin(2*sin(pi/6))*x1", sp.pi / 2 * x1),          # sin(pi/6) is 1/2 exactly: no rounding beyond 1
], ids=["decimal", "sqrt", "pi", "exp_small", "cosh_large", "asin_one"])
def test_constants_stay_exact(text, expected):
    assert read(text) == expected


def test_largest_power_of_two_below_the_double_maximum():
    limits = Limits(max_exponent=1024)
    coefficient = read("2**1023*x1", limits).as_coeff_Mul()[0]
    assert coefficient.is_Float and float(coefficient) == 2.0**1023     # 308 digits: a 30-digit Float
    assert refused("2**1024*x1", limits) == f"2**1024 = 1.7977e+308 is {OUTSIDE}"
    assert float(read("(2**31)**33*x1").as_coeff_Mul()[0]) == 2.0**1023
    assert refused("(2**32)**32*x1") == f"(2**32)**32 = 1.7977e+308 is {OUTSIDE}"


@pytest.mark.parametrize("text, message", [
    ("exp(-1000)*x1", f"exp(-1000) = 5.076e-435 is {OUTSIDE}"),
    ("exp(1e300)*x1", f"exp(1e300) is {OUTSIDE}"),
    ("sinh(711)*x1", f"sinh(711) = 3.0363e+308 is {OUTSIDE}"),
    ("1e-400*x1", f"1e-400 = 1.0e-400 is {OUTSIDE}"),
    ("1e-300*1e-300*x1", f"1e-300*1e-300 = 1.0e-600 is {OUTSIDE}"),
    ("1e300*1e300*1e-300*x1", f"1e300*1e300 = 1.0e+600 is {OUTSIDE}"),
    ("x1/1e308", f"x1/1e308 contains the number 1.0e-308, {OUTSIDE}"),
    ("(1e300*x1)**2", f"(1e300*x1)**2 contains the number 1.0e+600, {OUTSIDE}"),
    ("1e300*(1e300*(x1+1))", f"1e300*(1e300*(x1+1)) contains the number 1.0e+600, {OUTSIDE}"),
    ("x1 + 1e308 + 1e308", f"x1 + 1e308 + 1e308 contains the number 2.0e+308, {OUTSIDE}"),
    ("exp(1e307*x1)**64", f"exp(1e307*x1)**64 contains the number 6.4e+308, {OUTSIDE}"),   # the final check
    ("(10**64)**64*x1", f"(10**64)**64 is {OUTSIDE}"),
], ids=["exp_tiny", "exp_huge", "sinh", "literal", "product", "partial_product", "reciprocal", "power_of_product",
        "distributed", "sum", "inside_exp", "power"])
def test_constants_beyond_a_double_are_refused(text, message):
    assert refused(text) == message


@pytest.mark.parametrize("text, message", [
    ("(-8)**(2/3)*x1", "(-8)**(2/3) is not real: the principal root of a negative number is complex; "
                       "for the real root write 8**(2/3)"),
    ("(-8.5)**(1/3)*x1", "(-8.5)**(1/3) is not real: the principal root of a negative number is complex; "
                         "for the real root write -((17/2)**(1/3))"),
    ("(-2)**0.5*x1", "(-2)**0.5 is not real"),
    ("log(-1)*x1", "log(-1) is not real"),
    ("sqrt(cos(pi) - 1)*x1", "sqrt(cos(pi) - 1) is not real"),
    ("log(0)*x1", "log(0) is undefined (division by zero or an infinite value)"),
    ("atan2(0, 0)*x1", "atan2(0, 0) is undefined (the point (0, 0) has no angle)"),
    ("x1/(1 - cos(0))", "division by zero in 'x1/(1 - cos(0))'"),
], ids=["two_thirds", "decimal_base", "square_root", "log", "sqrt", "log_zero", "atan2_zero", "division"])
def test_constants_that_are_not_real_numbers(text, message):
    assert refused(text) == message


def test_long_exact_fractions_become_30_digit_floats():
    coefficient = read("(((1+1e-29)**64)**64)*x1").as_coeff_Mul()[0]    # exact: 118,000 digits
    assert coefficient.is_Float and abs(coefficient - sp.Float("1.00000000000000000000000004096", 30)) < 1e-30
    exact = read("(1+1e-29)**10*x1").as_coeff_Mul()[0]                  # 291 digits: stays exact
    assert exact == sp.Rational(10**29 + 1, 10**29) ** 10
    product = read("x1*" + "*".join(["(1+1e-29)"] * 800)).as_coeff_Mul()[0]
    assert product.is_Float and abs(product - sp.Float("1.000000000000000000000000008", 30)) < 1e-30


def test_atan2_with_zero_first_argument_has_no_step_function():
    """SymPy writes atan2(0, x) as pi*Heaviside(-x) where it knows x real and nonzero; the reader writes
    the step with sign, which the analysis knows."""
    expr = read("atan2(0, 0.5 + sign(x1))")
    assert not expr.has(sp.Heaviside)
    assert [expr.subs(x1, v) for v in (-1, 0, 1)] == [sp.pi, 0, 0]


@pytest.mark.parametrize("text, cancelling", [
    ("x1/(cos(6)**2 + sin(6)**2 - 1)", "cos(6)**2 + sin(6)**2 - 1"),      # exactly 0, about 1e-50 in 50 digits
    ("sqrt(cos(6)**2 + sin(6)**2 - 1)*x1", "cos(6)**2 + sin(6)**2 - 1"),
    ("x1/(tanh(60) - 1)", "tanh(60) - 1"),                                # -1.5e-52: beyond 50 digits
    ("x1*(cosh(100) - sinh(100))**(1/2)", "cosh(100) - sinh(100)"),
    ("sign(cos(6)**2 + sin(6)**2 - 1)*x1", "cos(6)**2 + sin(6)**2 - 1"),
], ids=["divisor", "sqrt", "tanh", "fractional_power", "sign"])
def test_a_constant_that_cancels_below_its_rounding_is_not_decided(text, cancelling):
    """Found by review (fixed): the reader decided zero and sign from the raw 50-digit value, so a divisor
    that is exactly 0 (cos(6)**2 + sin(6)**2 - 1, about 1e-50 in 50 digits) was accepted (b(x0) = 1.5e61)
    and 1/(tanh(60) - 1) = -6.5e51 was refused as a division by zero. A constant whose value is below 1e-40
    of its rounding magnitude is now refused where its zero or its sign decides the result."""
    assert refused(text) == f"{cancelling} cannot be told from 0 in 50-digit arithmetic (its terms cancel); " \
                            f"write its value, or 0"


@pytest.mark.parametrize("text, expected", [
    ("x1*(cos(6)**2 + sin(6)**2 - 1)", x1 * (sp.cos(6)**2 + sp.sin(6)**2 - 1)),   # a factor: the analysis decides
    ("x1/(1 - tanh(25))", x1 / (1 - sp.tanh(25))),                                # 3.9e-22: resolved in 50 digits
    ("x1/(cos(1e-9) - 1)", x1 / (sp.cos(sp.Rational(1, 10**9)) - 1)),
], ids=["factor", "tanh", "cos"])
def test_small_resolved_constants_are_kept(text, expected):
    assert read(text) == expected
