"""The CasADi reference: the discrete TDC/TDO law as a Function, and the reference model's response.

Everything here is built from the Design numbers, never from generated code, so that the generated C and
Python can be checked against it sample by sample (the plant it is run on: toolchain.plant_model).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .design import Design
from .plant_model import discretize_zoh


# ---------------------------------------------------------------- the discrete TDC/TDO law

@dataclass(frozen=True)
class LawStateLayout:
    """Where each quantity sits in the reference law's state vector.

    [zhat_1 .. zhat_r | u_{k-1} .. u_{k-D} | w_{k-1} .. w_{k-D} | last applied u], D = max(d, ds).
    """
    relative_degree: int
    history: int

    @property
    def size(self) -> int:
        return self.relative_degree + 2 * self.history + 1

    @property
    def zhat(self) -> slice:
        return slice(0, self.relative_degree)

    @property
    def u_history(self) -> slice:
        return slice(self.relative_degree, self.relative_degree + self.history)

    @property
    def w_history(self) -> slice:
        return slice(self.relative_degree + self.history, self.relative_degree + 2 * self.history)

    @property
    def last_input(self) -> int:
        return self.size - 1


def law_state_layout(design: Design) -> LawStateLayout:
    """The state-vector layout of reference_law(design)."""
    d, ds = design.tdc_delay_samples, design.tdo_delay_samples
    if d < 1 or ds < 1:
        raise ValueError(f"delays must be at least one sample, got d = {d}, ds = {ds}")
    return LawStateLayout(design.relative_degree, max(d, ds))


def reference_law(design: Design) -> ca.Function:
    """casadi Function 'tdc_tdo_law'(state, y, r) -> (u, next_state): one sample of ERRATA.md.

    The initial state is law_initial_state (all zeros: observer and delay lines at 0, or at rest
    at y0 with u0 held). A non-finite y or r leaves the state unchanged and returns the last applied input.
    """
    layout = law_state_layout(design)
    r_deg, d, ds = design.relative_degree, design.tdc_delay_samples, design.tdo_delay_samples
    state = ca.SX.sym("state", layout.size)
    y = ca.SX.sym("y")
    r = ca.SX.sym("r")
    zhat = [state[i] for i in range(r_deg)]
    u_past = state[layout.u_history]          # u_past[j] = u_{k-1-j}
    w_past = state[layout.w_history]          # w_past[j] = w_{k-1-j}
    ts, b_hat = design.sample_time, design.b_hat

    e = zhat[0] - y
    model = sum(a * z for a, z in zip(design.reference_coefficients, zhat)) + design.reference_gain * r
    unclipped = u_past[d - 1] + (1.0 / b_hat) * (-w_past[d - 1] + model)
    u = unclipped
    if design.input_limits is not None:
        low, high = design.input_limits
        u = ca.fmin(ca.fmax(u, low), high)
    w = design.alpha * (w_past[ds - 1] - b_hat * u_past[ds - 1] + b_hat * u) + design.tdo_gains[-1] * e
    zhat_next = [zhat[i] + ts * (zhat[i + 1] + design.tdo_gains[i] * e) for i in range(r_deg - 1)]
    zhat_next.append(zhat[-1] + ts * w)
    older = range(layout.history - 1)         # (CasADi's [:-1] of a 1-vector is not empty)
    shifted = ca.vertcat(*zhat_next, u, *[u_past[j] for j in older], w, *[w_past[j] for j in older], u)

    # a sample is dropped when y or r, or any new value (u before its clipping too), is not finite (as the
    # generated code does)
    finite = ca.logic_and(ca.fabs(y) < ca.inf, ca.fabs(r) < ca.inf)
    for value in (unclipped, w, *zhat_next):
        finite = ca.logic_and(finite, ca.fabs(value) < ca.inf)
    u_out = ca.if_else(finite, u, state[layout.last_input])
    next_state = ca.if_else(finite, shifted, state)
    return ca.Function("tdc_tdo_law", [state, y, r], [u_out, next_state],
                       ["state", "y", "r"], ["u", "next_state"])


def law_initial_state(design: Design, y0: float, u0: float) -> np.ndarray:
    """The state of reference_law at rest at the output y0 with the input u0 held (the generated
    NAME_init_at): zhat = (y0, 0, ..., 0), every earlier u (and the last applied one) u0 clipped to
    the input limits, every earlier w 0. A y0 or u0 that is not finite counts as 0. (0, 0) gives
    the all-zero state."""
    layout = law_state_layout(design)
    y0, u0 = (float(v) if np.isfinite(v) else 0.0 for v in (y0, u0))
    if design.input_limits is not None:
        u0 = min(max(u0, design.input_limits[0]), design.input_limits[1])
    state = np.zeros(layout.size)
    state[layout.zhat.start] = y0
    state[layout.u_history] = u0
    state[layout.last_input] = u0
    return state


def law_linearization(design: Design) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the reference law without input limits: s+ = A s + B [y, r], u = C s + D [y, r]."""
    return law_jacobians(reference_law(dataclasses.replace(design, input_limits=None)), law_state_layout(design).size,
                         1)


def law_jacobians(law: ca.Function, size: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of a law (state[size], y[m], r[m]) -> (u, next_state), linear once its limits are left out:
    s+ = A s + B [y, r], u = C s + D [y, r] (one input: toolchain.reference; MIMO: toolchain.mimo.reference)."""
    state, inputs = ca.SX.sym("state", size), ca.SX.sym("inputs", 2 * m)
    u, next_state = law(state, inputs[:m], inputs[m:])
    jacobians = ca.Function("jacobians", [state, inputs],
                            [ca.jacobian(next_state, state), ca.jacobian(next_state, inputs),
                             ca.jacobian(u, state), ca.jacobian(u, inputs)])
    return tuple(np.array(v, dtype=float) for v in jacobians(np.zeros(size), np.zeros(2 * m)))


# ---------------------------------------------------------------- the reference model

def reference_model_matrices(design: Design) -> tuple[np.ndarray, np.ndarray]:
    """(A_m, B_m) of Eqs. (7)-(8): companion form, last row a_m1 .. a_mr, B_m = [0 .. 0, b_m]."""
    r_deg = design.relative_degree
    a = np.zeros((r_deg, r_deg))
    a[:-1, 1:] = np.eye(r_deg - 1)
    a[-1, :] = design.reference_coefficients
    b = np.zeros(r_deg)
    b[-1] = design.reference_gain
    return a, b


def reference_model_response(design: Design, r_sequence, y0: float, sample_time: float | None = None) -> np.ndarray:
    """y_m(t_k) of y^(r) = sum a_mi y^(i-1) + b_m r for a piecewise-constant command r_k.

    Starts at y_m(0) = y0 with zero derivatives; exact ZOH discretisation at the sample time.
    `design` may be one output's Channel of a MIMO design (same field names), with its `sample_time`.
    """
    a, b = reference_model_matrices(design)
    phi, gamma = discretize_zoh(a, b, design.sample_time if sample_time is None else sample_time)
    commands = np.asarray(r_sequence, dtype=float)
    z = np.zeros(design.relative_degree)
    z[0] = y0
    y_m = np.empty(len(commands))
    for k, r_k in enumerate(commands):
        y_m[k] = z[0]
        z = phi @ z + gamma * r_k
    return y_m
