"""The MIMO plant files against independent constructions: the two-link arm's f and g from its Lagrangian, its
energy balance, the textbook inertia matrix; the quadruple tank's balances and equilibrium; the unicycle's
kinematics."""
from __future__ import annotations

import random

import mpmath
import sympy as sp

from toolchain.analysis import analyze
from toolchain.spec import load_plant, parse_plant

from conftest import PLANTS

DIGITS = 60


def numeric_points(symbols, count: int, seed: int, low: float = -2.0, high: float = 2.0) -> list[dict]:
    """`count` points with every symbol a random rational in [low, high]."""
    rng = random.Random(seed)
    return [{s: sp.Rational(rng.randint(int(low * 1000), int(high * 1000)), 1000) for s in symbols}
            for _ in range(count)]


def exact(values) -> dict:
    """A plant's parameter values as the decimals the file writes, exactly (0.0153125, not its double)."""
    return {symbol: sp.Rational(repr(value)) for symbol, value in values.items()}


def assert_zero_at(expressions, points) -> None:
    """Each expression vanishes at each point, evaluated with DIGITS digits (mpmath): to 1e-(DIGITS - 10)
    of 1 + the size of its largest top-level term, so that a double's rounding (1e-16) would fail it."""
    with mpmath.workdps(DIGITS):
        for expression in expressions:
            symbols = sorted(expression.free_symbols, key=str)
            value = sp.lambdify(symbols, expression, "mpmath")
            terms = [sp.lambdify(symbols, term, "mpmath") for term in sp.Add.make_args(expression)]
            for point in points:
                arguments = [mpmath.mpf(point[s].p) / point[s].q for s in symbols]
                size = 1 + max(abs(term(*arguments)) for term in terms)
                assert abs(value(*arguments)) <= mpmath.mpf(10) ** (10 - DIGITS) * size, (expression, point)


# ------------------------------------------------------------------------ the two-link arm

def arm_symbols(plant):
    names = {str(s): s for s in (*plant.states, *plant.parameters)}
    return names, [names[n] for n in ("q1", "q2", "dq1", "dq2")]


def lagrangian_arm(names):
    """M(q), the rest n(q, dq) = C dq + G + F dq, and the energy E of the arm, from its Lagrangian.

    Link i's centre of mass at lc_i along it, angles as in Spong, Hutchinson and Vidyasagar, Robot Modeling
    and Control (2006), Sec. 7.4 (planar elbow manipulator): q1 of link 1 from the horizontal, q2 relative.
    T = sum 1/2 m_i |v_ci|^2 + 1/2 I_i w_i^2, V = sum m_i g0 y_ci; d/dt dL/d(dq) - dL/dq = tau - F dq."""
    q1, q2, dq1, dq2 = (names[n] for n in ("q1", "q2", "dq1", "dq2"))
    m1, m2, l1, lc1, lc2, I1, I2, g0, b1, b2 = (names[n] for n in
                                                ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g0", "b1", "b2"))
    q, dq = sp.Matrix([q1, q2]), sp.Matrix([dq1, dq2])
    c1 = sp.Matrix([lc1 * sp.cos(q1), lc1 * sp.sin(q1)])
    c2 = sp.Matrix([l1 * sp.cos(q1) + lc2 * sp.cos(q1 + q2), l1 * sp.sin(q1) + lc2 * sp.sin(q1 + q2)])
    v1, v2 = c1.jacobian(q) * dq, c2.jacobian(q) * dq
    kinetic = (m1 * v1.dot(v1) + I1 * dq1 ** 2 + m2 * v2.dot(v2) + I2 * (dq1 + dq2) ** 2) / 2
    potential = m1 * g0 * c1[1] + m2 * g0 * c2[1]
    momentum = sp.Matrix([kinetic]).jacobian(dq).T                    # dT/d(dq) = M(q) dq
    inertia = momentum.jacobian(dq)
    rest = (momentum.jacobian(q) * dq - sp.Matrix([kinetic]).jacobian(q).T + sp.Matrix([potential]).jacobian(q).T
            + sp.Matrix([b1 * dq1, b2 * dq2]))
    return inertia, rest, kinetic + potential


def test_the_arm_inertia_matrix_is_the_textbook_one():
    """Spong et al. (2006), Sec. 7.4: d11 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I1 + I2,
    d12 = d21 = m2 (lc2^2 + l1 lc2 cos q2) + I2, d22 = m2 lc2^2 + I2 (the same in Craig, Introduction to
    Robotics, for a two-link arm with its masses at lc_i)."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    names, _ = arm_symbols(plant)
    inertia, _, _ = lagrangian_arm(names)
    m1, m2, l1, lc1, lc2, I1, I2, q2 = (names[n] for n in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "q2"))
    d11 = m1 * lc1 ** 2 + m2 * (l1 ** 2 + lc2 ** 2 + 2 * l1 * lc2 * sp.cos(q2)) + I1 + I2
    d12 = m2 * (lc2 ** 2 + l1 * lc2 * sp.cos(q2)) + I2
    d22 = m2 * lc2 ** 2 + I2
    assert sp.simplify(inertia - sp.Matrix([[d11, d12], [d12, d22]])) == sp.zeros(2, 2)


def test_the_arm_file_is_its_lagrangian():
    """f's accelerations are -M^-1 (C dq + G + F dq) and the g columns are M^-1's columns: at random states,
    and with every parameter random as well (an identity in them, not only at the file's numbers)."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    names, x = arm_symbols(plant)
    inertia, rest, _ = lagrangian_arm(names)
    inverse = inertia.adjugate() / inertia.det(method="berkowitz")     # no simplification on the way
    acceleration = -inverse * rest
    assert list(plant.f[:2]) == x[2:]
    differences = [plant.f[2] - acceleration[0], plant.f[3] - acceleration[1]]
    for j, column in enumerate(plant.g_columns):
        assert list(column[:2]) == [0, 0]
        differences += [column[2] - inverse[0, j], column[3] - inverse[1, j]]
    at_file_values = [{**point, **exact(plant.parameters)} for point in numeric_points(x, 5, seed=1, low=-3, high=3)]
    everything = numeric_points([*x, *plant.parameters], 5, seed=2, low=0.1, high=2.0)
    assert_zero_at(differences, at_file_values + everything)


def test_the_arm_energy_balance():
    """dE/dt along x' = f + g tau is the power in, dq . tau, less the friction's b1 dq1^2 + b2 dq2^2: an
    energy argument that does not use the equations of motion at all."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    names, x = arm_symbols(plant)
    _, _, energy = lagrangian_arm(names)
    tau = sp.symbols("tau1 tau2", real=True)
    field = [plant.f[i] + sum(column[i] * t for column, t in zip(plant.g_columns, tau)) for i in range(4)]
    rate = sum(sp.diff(energy, xi) * fi for xi, fi in zip(x, field))
    dq1, dq2, b1, b2 = (names[n] for n in ("dq1", "dq2", "b1", "b2"))
    power = dq1 * tau[0] + dq2 * tau[1] - b1 * dq1 ** 2 - b2 * dq2 ** 2
    points = numeric_points([*x, *tau], 6, seed=3, low=-3, high=3)
    assert_zero_at([rate - power], [{**point, **exact(plant.parameters)} for point in points])


def test_the_arm_payload_is_a_point_mass_at_the_tip():
    """simulation.plant's m2, lc2, I2 are link 2 (1.0 kg, 0.30 m, centre at 0.15 m) with 0.5 kg at its tip:
    the combined mass, centre of mass and inertia about it (parallel axes), computed here from those."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    names, _ = arm_symbols(plant)
    link_mass, link_length, tip = sp.Rational(1), sp.Rational(3, 10), sp.Rational(1, 2)
    link_inertia = link_mass * link_length ** 2 / 12
    mass = link_mass + tip
    centre = (link_mass * link_length / 2 + tip * link_length) / mass
    inertia = link_inertia + link_mass * (centre - link_length / 2) ** 2 + tip * (link_length - centre) ** 2
    assert plant.parameters[names["m2"]] == float(link_mass) and plant.parameters[names["I2"]] == float(link_inertia)
    heavier = plant.simulation.plant.parameters
    assert {str(k): v for k, v in heavier.items()} == {"m2": float(mass), "lc2": float(centre), "I2": float(inertia)}


def test_the_arm_b_hat_is_the_inverse_inertia_at_the_operating_point():
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    names, x = arm_symbols(plant)
    inertia, _, _ = lagrangian_arm(names)
    at_x0 = inertia.subs({**plant.operating_point, **plant.parameters}).inv()
    b_hat = sp.Matrix(plant.design.b_hat)
    assert max(abs(float(v)) for v in (b_hat - at_x0)) <= 0.005 * max(abs(float(v)) for v in at_x0)


def test_the_arm_analysis_finds_the_inverse_inertia_as_its_decoupling_matrix():
    """The published answer for a rigid arm with joint-angle outputs: relative degree (2, 2) and b(x) = M(q)^-1
    (each y_i'' = q_i''), here M from the Lagrangian above; b - M^-1 vanishes to 60 digits at random states
    with random parameters, and det b(x0) != 0."""
    plant = load_plant(PLANTS / "two_link_arm.yaml")
    analysis = analyze(plant)
    assert analysis.relative_degree == (2, 2) and analysis.well_defined and analysis.reason == ""
    names, x = arm_symbols(plant)
    inertia, rest, _ = lagrangian_arm(names)
    inverse = inertia.adjugate() / inertia.det(method="berkowitz")
    b = [[analysis.graph.to_sympy(node) for node in row] for row in analysis.b]
    differences = [b[i][j] - inverse[i, j] for i in range(2) for j in range(2)]
    a = [analysis.graph.to_sympy(node) for node in analysis.a]
    differences += [a[i] - (-inverse * rest)[i] for i in range(2)]           # y'' = a(x) + b(x) tau
    everything = numeric_points([*x, *plant.parameters], 4, seed=4, low=0.1, high=2.0)
    assert_zero_at(differences, everything)
    at_x0 = inertia.subs({**plant.operating_point, **exact(plant.parameters)}).inv()
    assert all(abs(analysis.b_at_operating_point[i][j] - float(at_x0[i, j])) <= 1e-12 * float(abs(at_x0[i, j]))
               for i in range(2) for j in range(2))
    assert analysis.zero_dynamics.classification == "none"                # sum r_i = n: no internal dynamics


# ------------------------------------------------------------------------ the quadruple tank

def tank_symbols(plant):
    return {str(s): s for s in (*plant.states, *plant.parameters)}


def test_the_quadruple_tank_is_johanssons_balance():
    """A_i h_i' = inflows - a_i sqrt(2 g h_i): tank 1 gets gamma1 k1 v1 and tank 3's outflow, tank 2 gets
    gamma2 k2 v2 and tank 4's, tank 3 gets (1 - gamma2) k2 v2, tank 4 (1 - gamma1) k1 v1 (Johansson 2000, eq. 1)."""
    plant = load_plant(PLANTS / "quadruple_tank.yaml")
    s = tank_symbols(plant)
    v1, v2 = plant.inputs
    out = {i: s[f"a{i}"] * sp.sqrt(2 * s["g0"] * s[f"h{i}"]) for i in range(1, 5)}
    inflow = {1: s["gamma1"] * s["k1"] * v1 + out[3], 2: s["gamma2"] * s["k2"] * v2 + out[4],
              3: (1 - s["gamma2"]) * s["k2"] * v2, 4: (1 - s["gamma1"]) * s["k1"] * v1}
    for i in range(1, 5):
        rate = plant.f[i - 1] + plant.g_columns[0][i - 1] * v1 + plant.g_columns[1][i - 1] * v2
        assert sp.simplify(rate - (inflow[i] - out[i]) / s[f"A{i}"]) == 0


def test_the_quadruple_tank_operating_point_is_the_equilibrium_at_three_volts():
    plant = load_plant(PLANTS / "quadruple_tank.yaml")
    point = {**plant.operating_point, **plant.parameters, plant.inputs[0]: 3.0, plant.inputs[1]: 3.0}
    for i in range(4):
        rate = plant.f[i] + plant.g_columns[0][i] * plant.inputs[0] + plant.g_columns[1][i] * plant.inputs[1]
        assert abs(float(rate.subs(point))) <= 1e-12
    rounded = (12.4, 12.7, 1.8, 1.4)                    # Johansson's table of P-
    assert all(abs(plant.x0[i] - rounded[i]) <= 0.2 for i in range(4))


def test_the_quadruple_tank_internal_coordinates_see_no_pump():
    plant = load_plant(PLANTS / "quadruple_tank.yaml")
    for eta in plant.internal_coordinates:
        for column in plant.g_columns:
            assert sp.simplify(sum(sp.diff(eta, x) * gx for x, gx in zip(plant.states, column))) == 0
    rows = [*plant.h, *plant.internal_coordinates]
    jacobian = sp.Matrix([[sp.diff(r, x) for x in plant.states] for r in rows])
    assert jacobian.det().subs(plant.parameters) != 0


def zero_dynamics_of_the_tanks(plant) -> list[complex]:
    """Derived here: hold h1, h2 at the operating point, take the pump voltages that keep them there from
    h1' = h2' = 0, and linearize what is left of h3', h4' at the operating point."""
    h1, h2, h3, h4 = plant.states
    v1, v2 = plant.inputs
    rates = [plant.f[i] + plant.g_columns[0][i] * v1 + plant.g_columns[1][i] * v2 for i in range(4)]
    holding = sp.solve(rates[:2], [v1, v2], dict=True)[0]
    held = {h1: plant.operating_point[h1], h2: plant.operating_point[h2]}
    upper = sp.Matrix([rates[2].subs(holding), rates[3].subs(holding)]).subs(held)
    jacobian = upper.jacobian([h3, h4]).subs({**plant.operating_point, **plant.parameters})
    return sorted((complex(e) for e in sp.Matrix(jacobian).evalf(30).eigenvals(multiple=True)), key=lambda e: (e.real, e.imag))


def p_plus(plant_text: str) -> str:
    """The quadruple tank at Johansson's non-minimum-phase point P-+ (gamma1, gamma2) = (0.43, 0.34),
    k = (3.14, 3.29) cm^3/(V s), v = 3.15 V, with the operating point at that equilibrium."""
    g0, a1, a2, a3, a4, k1, k2, g1, g2, v = 981, 0.071, 0.057, 0.071, 0.057, 3.14, 3.29, 0.43, 0.34, 3.15
    h3 = ((1 - g2) * k2 * v / a3) ** 2 / (2 * g0)
    h4 = ((1 - g1) * k1 * v / a4) ** 2 / (2 * g0)
    h1 = ((g1 * k1 * v + (1 - g2) * k2 * v) / a1) ** 2 / (2 * g0)
    h2 = ((g2 * k2 * v + (1 - g1) * k1 * v) / a2) ** 2 / (2 * g0)
    text = plant_text.split("\noperating_point:")[0] + f"\noperating_point: {{h1: {h1!r}, h2: {h2!r}, h3: {h3!r}, h4: {h4!r}}}\n"
    for name, value in (("k1", k1), ("k2", k2), ("gamma1", g1), ("gamma2", g2)):
        text = text.replace(f"  {name}: ", f"  {name}: {value!r}  # ", 1)
    return text


def test_the_quadruple_tank_analysis_against_its_hand_derived_zero_dynamics():
    """Relative degree (1, 1) < 4, b = diag(gamma1 k1 / A1, gamma2 k2 / A2), two internal states whose
    linearized zero dynamics (derived above) are stable at P- (gamma1 + gamma2 = 1.3 > 1) and have one
    unstable eigenvalue at P+ (0.43 + 0.34 < 1): Johansson's minimum- and non-minimum-phase settings."""
    plant = load_plant(PLANTS / "quadruple_tank.yaml")
    analysis = analyze(plant)
    s = tank_symbols(plant)
    assert analysis.relative_degree == (1, 1) and analysis.well_defined
    b = [[sp.simplify(analysis.graph.to_sympy(node)) for node in row] for row in analysis.b]
    assert b == [[s["gamma1"] * s["k1"] / s["A1"], 0], [0, s["gamma2"] * s["k2"] / s["A2"]]]
    assert analysis.internal_coordinates_source == "given"
    expected = zero_dynamics_of_the_tanks(plant)
    assert all(e.real < 0 for e in expected)
    found = sorted((complex(e) for e in analysis.zero_dynamics.eigenvalues), key=lambda e: (e.real, e.imag))
    assert len(found) == 2 and all(abs(f - e) <= 1e-9 * abs(e) for f, e in zip(found, expected))
    assert analysis.zero_dynamics.classification == "minimum_phase"

    other = parse_plant(p_plus((PLANTS / "quadruple_tank.yaml").read_text()), "p_plus.yaml")
    expected = zero_dynamics_of_the_tanks(other)
    assert sum(e.real > 0 for e in expected) == 1
    analysis = analyze(other)
    found = sorted((complex(e) for e in analysis.zero_dynamics.eigenvalues), key=lambda e: (e.real, e.imag))
    assert all(abs(f - e) <= 1e-9 * abs(e) for f, e in zip(found, expected))
    assert analysis.zero_dynamics.classification == "non_minimum_phase"


# ------------------------------------------------------------------------ the unicycle

def test_the_unicycle_rolls_along_its_heading():
    plant = load_plant(PLANTS / "unicycle.yaml")
    x, y, theta = plant.states
    v, omega = plant.inputs
    field = [plant.f[i] + plant.g_columns[0][i] * v + plant.g_columns[1][i] * omega for i in range(3)]
    assert field == [v * sp.cos(theta), v * sp.sin(theta), omega]
    assert plant.h == (x, y)


def test_the_unicycle_is_not_well_defined():
    """b = [[cos theta, 0], [sin theta, 0]]: relative degree (1, 1) but det b = 0 for every heading."""
    plant = load_plant(PLANTS / "unicycle.yaml")
    analysis = analyze(plant)
    theta = plant.states[2]
    assert analysis.relative_degree == (1, 1) and not analysis.well_defined and analysis.reason
    b = [[analysis.graph.to_sympy(node) for node in row] for row in analysis.b]
    assert b == [[sp.cos(theta), 0], [sp.sin(theta), 0]]
    assert analysis.det_b_at_operating_point == 0
