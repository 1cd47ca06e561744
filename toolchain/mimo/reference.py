"""The CasADi reference of the MIMO TDC/TDO law (docs/mimo.md), built from the MimoDesign numbers.

Per sample k, vectors of m (output i has r_i, a_mi, b_mi, K_i, alpha_i, ds_i):

    e_i    = zhat_i,1 - y_i
    v_i    = sum_j a_mi,j zhat_i,j + b_mi r_i
    u_k    = u_{k-d} + B_hat^-1 (-w_{k-d} + v_k),   each u_j then clipped to input_limits[j]
    w_i,k  = alpha_i (w_i,k-ds_i - (B_hat u_{k-ds_i})_i + (B_hat u_k)_i) + K_i,r_i e_i
    zhat_i,j,k+1 = zhat_i,j + Ts (zhat_i,j+1 + K_i,j e_i) (j < r_i),   zhat_i,r_i,k+1 = zhat_i,r_i + Ts w_i,k

The delay lines hold the applied (clipped) u vector and the w vector. The plant, its integrator and the
reference model of each output are toolchain.reference's (they take the m input columns).
Nothing here is read from generated code.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .design import MimoDesign


@dataclass(frozen=True)
class MimoLawLayout:
    """Where each quantity sits in the MIMO law's state vector.

    [zhat_1 (r_1) .. zhat_m (r_m) | u_{k-1} (m) .. u_{k-D} (m) | w_{k-1} (m) .. w_{k-D} (m) | last applied u (m)],
    D = max(d, ds_1 .. ds_m).
    """
    relative_degrees: tuple[int, ...]
    history: int

    @property
    def inputs(self) -> int:
        return len(self.relative_degrees)

    @property
    def observer_size(self) -> int:
        return sum(self.relative_degrees)

    @property
    def size(self) -> int:
        return self.observer_size + (2 * self.history + 1) * self.inputs

    def zhat(self, i: int) -> slice:
        """Output i's observer zhat_i,1 .. zhat_i,r_i."""
        start = sum(self.relative_degrees[:i])
        return slice(start, start + self.relative_degrees[i])

    def u_past(self, delay: int) -> slice:
        """u_{k-delay} (m entries), 1 <= delay <= history."""
        start = self.observer_size + (delay - 1) * self.inputs
        return slice(start, start + self.inputs)

    def w_past(self, delay: int) -> slice:
        """w_{k-delay} (m entries), 1 <= delay <= history."""
        start = self.observer_size + (self.history + delay - 1) * self.inputs
        return slice(start, start + self.inputs)

    @property
    def last_input(self) -> slice:
        return slice(self.size - self.inputs, self.size)


def mimo_law_layout(design: MimoDesign) -> MimoLawLayout:
    """The state-vector layout of mimo_reference_law(design)."""
    delays = (design.tdc_delay_samples, *(channel.tdo_delay_samples for channel in design.channels))
    if min(delays) < 1:
        raise ValueError(f"delays must be at least one sample, got d = {delays[0]}, ds = {list(delays[1:])}")
    return MimoLawLayout(tuple(channel.relative_degree for channel in design.channels), max(delays))


def _row_sum(terms: list) -> ca.SX:
    """terms[0] + terms[1] + ... in that order (no leading 0 +)."""
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total


def mimo_reference_law(design: MimoDesign) -> ca.Function:
    """casadi Function 'mimo_tdc_tdo_law'(state, y[m], r[m]) -> (u[m], next_state): one sample of the law.

    The initial state is mimo_law_initial_state. A sample where any y_i or r_i, or any new value (u before
    its clipping too: an overflow is not an input at its limit), is not finite is dropped as a whole: the
    state is unchanged and the last applied u is returned (as the single-input law and the generated code do).
    """
    layout = mimo_law_layout(design)
    m, d, ts = layout.inputs, design.tdc_delay_samples, design.sample_time
    state, y, r = ca.SX.sym("state", layout.size), ca.SX.sym("y", m), ca.SX.sym("r", m)
    b_hat, b_hat_inverse = design.b_hat, design.b_hat_inverse
    zhat = [[state[k] for k in range(layout.zhat(i).start, layout.zhat(i).stop)] for i in range(m)]

    def past(part, delay: int) -> list:
        return [state[k] for k in range(part(delay).start, part(delay).stop)]

    e = [zhat[i][0] - y[i] for i in range(m)]
    v = [_row_sum([a * z for a, z in zip(channel.reference_coefficients, zhat[i])]) + channel.reference_gain * r[i]
         for i, channel in enumerate(design.channels)]
    u_d, w_d = past(layout.u_past, d), past(layout.w_past, d)
    unclipped = [u_d[j] + _row_sum([b_hat_inverse[j][l] * (-w_d[l] + v[l]) for l in range(m)]) for j in range(m)]
    u = unclipped
    if design.input_limits is not None:
        u = [ca.fmin(ca.fmax(u_j, low), high) for u_j, (low, high) in zip(u, design.input_limits)]
    w, zhat_next = [], []
    for i, channel in enumerate(design.channels):
        ds = channel.tdo_delay_samples
        u_ds, w_ds = past(layout.u_past, ds), past(layout.w_past, ds)
        then = _row_sum([b_hat[i][j] * u_ds[j] for j in range(m)])
        now = _row_sum([b_hat[i][j] * u[j] for j in range(m)])
        w.append(channel.alpha * (w_ds[i] - then + now) + channel.tdo_gains[-1] * e[i])
        z, gains = zhat[i], channel.tdo_gains
        zhat_next += [z[j] + ts * (z[j + 1] + gains[j] * e[i]) for j in range(channel.relative_degree - 1)]
        zhat_next.append(z[-1] + ts * w[i])
    older = [state[k] for k in range(layout.u_past(1).start, layout.u_past(layout.history).start)]
    older_w = [state[k] for k in range(layout.w_past(1).start, layout.w_past(layout.history).start)]
    shifted = ca.vertcat(*zhat_next, *u, *older, *w, *older_w, *u)

    finite = ca.SX(1)
    for value in (*(y[i] for i in range(m)), *(r[i] for i in range(m)), *unclipped, *w, *zhat_next):
        finite = ca.logic_and(finite, ca.fabs(value) < ca.inf)
    u_out = ca.if_else(finite, ca.vertcat(*u), state[layout.last_input])
    next_state = ca.if_else(finite, shifted, state)
    return ca.Function("mimo_tdc_tdo_law", [state, y, r], [u_out, next_state], ["state", "y", "r"],
                       ["u", "next_state"])


def mimo_law_initial_state(design: MimoDesign, y0, u0) -> np.ndarray:
    """The state of mimo_reference_law at rest at the outputs y0 with the inputs u0 held (the generated
    NAME_init_at): zhat_i = (y0_i, 0, ..., 0), every earlier u (and the last applied one) u0 clipped to the
    input limits, every earlier w 0. An entry of y0 or u0 that is not finite counts as 0."""
    layout = mimo_law_layout(design)
    y0, u0 = (np.where(np.isfinite(v), v, 0.0) for v in (np.asarray(y0, dtype=float), np.asarray(u0, dtype=float)))
    if design.input_limits is not None:
        u0 = np.array([min(max(u, low), high) for u, (low, high) in zip(u0, design.input_limits)])
    state = np.zeros(layout.size)
    for i in range(layout.inputs):
        state[layout.zhat(i).start] = y0[i]
    for delay in range(1, layout.history + 1):
        state[layout.u_past(delay)] = u0
    state[layout.last_input] = u0
    return state


def law_estimates(layout: MimoLawLayout, state: np.ndarray, next_state: np.ndarray) -> tuple[float, ...]:
    """What simulate records of one sample: per output i, zhat_i,1 .. zhat_i,r_i at k, then w_i,k (the
    states numpy arrays or CasADi vectors: the compiled loop records the same)."""
    w = layout.w_past(1).start
    return tuple(value for i in range(layout.inputs)
                 for value in (*(state[k] for k in range(layout.zhat(i).start, layout.zhat(i).stop)),
                               next_state[w + i]))
