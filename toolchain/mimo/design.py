"""MIMO design: one reference model and observer per output, B_hat (m x m), and the checks of the exact loop.

`make_mimo_design` turns a square plant's design block (toolchain.spec.MimoDesignSpec) into the numbers of the
MIMO law (docs/mimo.md, "The law"), checks each output's numbers as the single-input design does, and then the
design: the exact sampled loop on the nominal plant y_i^(r_i) = sum_j b_ij(x) u_j at every sampled point of the
check region, || I - b(x) B_hat^-1 ||_2 over the same points beside it (the textbook sufficient condition), and
the same law around the plant's own linearization at the operating point and at the command's steady state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping

import numpy as np

from ..design import (Design, DesignChecks, Margin, NOT_COVERED, ON_CIRCLE, PRECISIONS, PlantLinearization,
                      PlantLoopCheck, PlantPoint, RATIO_SCAN, SampledPlant, bisect_edge, channel_numbers,
                      check_representable, complex_text, delay_samples, edge_warning, hidden_modes_on_circle,
                      integrator_chain, interval_margin, json_number, loop_spectrum, margin_json, margin_text,
                      margin_warning, measurement_noise_std, plant_findings, plant_loop_json, point_text,
                      region_failures, sampled_loop, scan_gain_intervals, stability_text, stable_ratio_intervals,
                      stationary_gains, verdicts_json, zoh_integrator_chain)
from ..figures import first_largest
from ..region import GIVEN, check_region, held_dependence, region_text
from ..spec import MAX_B_HAT_CONDITION, PlantSpec
from .loop import mimo_ideal_run, mimo_plant_linearization

BATCH = 2048                   # loop matrices per batched eigenvalue solve
REGION_SCAN_POINTS = 100       # the scan of a factor s on b(x) over the region: log-spaced points across RATIO_SCAN

BMatrixFunction = Callable[[np.ndarray], np.ndarray]     # points (k, n) -> b(x) (k, m, m)


@dataclass(frozen=True)
class Channel:
    """Output i's part of the law: its reference model, observer and observer delay (docs/algorithm.md, MIMO)."""
    output: str
    relative_degree: int                       # r_i
    reference_coefficients: tuple[float, ...]  # a_mi,1 ... a_mi,r_i
    reference_gain: float                      # b_mi
    tdo_gains: tuple[float, ...]               # K_i,1 ... K_i,r_i (multiplying zhat_i,1 - y_i)
    alpha: float
    tdo_delay_samples: int                     # ds_i


@dataclass(frozen=True)
class MimoPlantLoopCheck(PlantLoopCheck):
    """The loop around the plant at one point, with the noise gain of each input (noise_to_input: the largest)."""
    noise_to_inputs: tuple[float, ...] = ()    # per input: std of u_j per unit std of white noise on every output


@dataclass(frozen=True)
class MimoDesignChecks:
    """What the tool checked about a MIMO design before generating code for it."""
    region: Mapping[str, tuple[float, float]]  # state box over which b(x) was sampled
    region_source: str
    spectral_radius_max: float                 # worst spectral radius of the exact sampled loop over the region
    decoupling_norm_max: float                 # max over the region of || I - b(x) B_hat^-1 ||_2 (the textbook
                                               # sufficient condition is < 1; shown beside the exact result)
    zero_dynamics: str
    failures: tuple[str, ...]                  # one sentence per failed check; empty = passed
    warnings: tuple[str, ...] = ()
    spectral_radius_at_b_hat: float = math.nan # of the exact loop with b(x) = B_hat
    plant_loops: tuple[MimoPlantLoopCheck, ...] = ()
    plant_notes: tuple[str, ...] = ()
    method: str = ""                           # how the loop was decided ("full loop matrix" | "decoupled ...")
    worst_state: Mapping[str, float] = field(default_factory=dict)   # the sampled point of spectral_radius_max
    sampled_points: int = 0                    # points of the region where b(x) was evaluated
    ratio_moduli: tuple[float, float] = (math.nan, math.nan)   # min and max |eigenvalue| of b(x) B_hat^-1
    ratio_imaginary_max: float = math.nan      # max |Im| of those eigenvalues (0: all real)
    shared_stable_intervals: tuple[tuple[float, float], ...] = ()   # where every output shares one law: the b/b_hat
                                               # intervals (in RATIO_SCAN) where that single-input loop is stable
    b_margin: Margin | None = None             # the factors by which b(x) (all of it, scaled) may fall and rise
                                               # before the nominal loop is unstable at a sampled point
    b_margin_method: str = ""                  # how b_margin was found ("shared law" | "scan of s b(x)")
    margin: float = math.nan                   # the smallest factor of b_margin and the plant loops' margins
    noise_to_input: tuple[float, ...] = ()     # per input: std of u_j per unit std of white noise on every
                                               # output (independent), the largest over the plant loops
    noise_to_input_at_b_hat: tuple[float, ...] = ()   # the same of the nominal loop at b(x) = B_hat
    input_noise_std: tuple[float, ...] = ()    # per input: the std of u_j simulation.noise and quantization give

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass(frozen=True)
class MimoDesign:
    """A complete, validated MIMO TDC + TDO design. u_k = u_{k-d} + B_hat^-1 (-w_{k-d} + v_k) (vectors of m)."""
    name: str
    plant_file: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    sample_time: float
    channels: tuple[Channel, ...]              # one per output
    b_hat: tuple[tuple[float, ...], ...]       # m x m
    b_hat_inverse: tuple[tuple[float, ...], ...]   # folded at generation time
    tdc_delay_samples: int                     # d, shared
    input_limits: tuple[tuple[float, float], ...] | None   # per input
    precision: str
    checks: MimoDesignChecks = field(compare=False)

    @property
    def num_outputs(self) -> int:
        return len(self.channels)

    @property
    def relative_degree(self) -> tuple[int, ...]:
        return tuple(channel.relative_degree for channel in self.channels)


# ---------------------------------------------------------------- the design

def make_mimo_design(plant: PlantSpec, analysis, force: bool = False,
                     linearize: Callable[[MimoDesign], PlantLinearization] | None = None) -> MimoDesign:
    """The validated, checked design of a square MIMO plant from its design block and its MimoAnalysis
    (relative_degree, well_defined, b_function(), zero_dynamics).

    A design that cannot be built (a list of the wrong length for output i, an unstable reference model or
    observer, alpha outside (0, 1], B_hat singular, delays that are not whole multiples of the sample time)
    raises a PlantError at the offending key: design.reference_model[i].poles where the file gives a list
    of blocks, design.reference_model.poles where one block serves every output. A design whose checks fail
    (check_mimo_design) raises a PlantError at `design` listing the failures, unless `force`: then it is
    returned with the failures in `design.checks`. `linearize(design)` gives the plant's linearizations
    (default: toolchain.mimo.loop.mimo_plant_linearization).
    """
    spec = plant.design
    if spec is None:
        raise plant.error("design", "the plant file has no design block; it is needed to generate a controller")
    degrees = analysis.relative_degree
    if degrees is None:
        raise plant.error("h", "some output never sees any input (no vector relative degree): no controller can "
                               "be designed")
    if not analysis.well_defined:
        raise plant.error("h", f"{analysis.reason}, so no controller can be designed")
    m = len(plant.outputs)
    channels = tuple(_channel(plant, i, int(r), len(set(degrees)) > 1) for i, r in enumerate(degrees))
    b_hat = np.array(spec.b_hat, dtype=float)
    condition = np.linalg.cond(b_hat) if b_hat.shape == (m, m) and np.all(np.isfinite(b_hat)) else math.inf
    if not condition <= MAX_B_HAT_CONDITION:
        raise plant.error("design.tdc.b_hat", f"must be an invertible {m} x {m} matrix (its condition number is "
                                              f"{condition:.3g}): the controller needs B_hat^-1")
    if spec.precision not in PRECISIONS:
        raise plant.error("design.precision", f"must be double or float, got {spec.precision!r}")
    unchecked = MimoDesign(
        name=plant.name, plant_file=plant.file, inputs=tuple(str(u) for u in plant.inputs),
        outputs=tuple(plant.outputs), sample_time=spec.sample_time, channels=channels, b_hat=_rows(b_hat),
        b_hat_inverse=_rows(np.linalg.inv(b_hat)),
        tdc_delay_samples=delay_samples(plant, "design.tdc.delay", spec.tdc_delay, spec.sample_time),
        input_limits=spec.input_limits, precision=spec.precision,
        checks=MimoDesignChecks(region={}, region_source="", spectral_radius_max=math.nan,
                                decoupling_norm_max=math.nan, zero_dynamics="none", failures=("not checked yet",)))
    check_representable(plant, mimo_code_constants(plant, unchecked), unchecked.precision)
    if linearize is None:
        linearize = lambda design: mimo_plant_linearization(plant, design)
    classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
    design = replace(unchecked, checks=check_mimo_design(plant, unchecked, analysis.b_function(), classification,
                                                         linearize(unchecked)))
    if design.checks.failures and not force:
        raise plant.error("design", "the design fails its checks:\n  - " + "\n  - ".join(design.checks.failures))
    return design


def channel_key(plant: PlantSpec, block: str, i: int) -> str:
    """The plant-file key of output i's `block` (design.reference_model or design.tdo): block[i] where the file
    gives a list of blocks, `block` where one block serves every output. A plant read from a mapping has no
    lines; there the reader's one block is the same object repeated, a list's blocks are not."""
    if any(key.startswith(f"{block}[") for key in plant.lines):
        return f"{block}[{i}]"
    if block in plant.lines:
        return block
    blocks = [getattr(channel, block.rsplit(".", 1)[1]) for channel in plant.design.channels]
    return f"{block}[{i}]" if any(other is not blocks[0] for other in blocks) else block


def _channel(plant: PlantSpec, i: int, r: int, degrees_differ: bool) -> Channel:
    """Output i's numbers, checked at its keys."""
    spec = plant.design
    block = spec.channels[i]
    output = plant.outputs[i]
    model_key, tdo_key = channel_key(plant, "design.reference_model", i), channel_key(plant, "design.tdo", i)
    degree = f"output {output} has relative degree r_{i + 1} = {r}"
    if degrees_differ and not ("[" in model_key and "[" in tdo_key):
        degree += (" (one block serves every output, whose relative degrees differ: give a list of one block "
                   "per output)")
    coefficients, gain, gains = channel_numbers(plant, model_key, tdo_key, block.reference_model, block.tdo, r,
                                                degree, f" of output {output}")
    return Channel(output=output, relative_degree=r, reference_coefficients=tuple(float(a) for a in coefficients),
                   reference_gain=float(gain), tdo_gains=tuple(float(k) for k in gains), alpha=float(block.tdo.alpha),
                   tdo_delay_samples=delay_samples(plant, f"{tdo_key}.delay", block.tdo.delay, spec.sample_time))


def _rows(matrix: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) + 0.0 for v in row) for row in matrix)       # + 0.0: no -0


def mimo_code_constants(plant: PlantSpec, design: MimoDesign) -> tuple[tuple[str, str, float, str], ...]:
    """The numbers the generated MIMO code holds, as toolchain.lower names them (name, meaning, value, the
    plant-file key they come from); entries of B_hat^-1 and B_hat that are 0 multiply nothing and are left out."""
    constants = [("SAMPLE_TIME", "Ts [s]", design.sample_time, "design.sample_time")]
    constants += [(f"INV_B_HAT_{j + 1}_{i + 1}", f"(B_hat^-1)_{j + 1},{i + 1}", v, "design.tdc.b_hat")
                  for j, row in enumerate(design.b_hat_inverse) for i, v in enumerate(row) if v != 0]
    for i, channel in enumerate(design.channels, 1):
        model_key = channel_key(plant, "design.reference_model", i - 1)
        tdo_key = channel_key(plant, "design.tdo", i - 1)
        constants += [(f"Y{i}_A_M{j}", f"a_m{i},{j}", a, model_key)
                      for j, a in enumerate(channel.reference_coefficients, 1)]
        constants += [(f"Y{i}_B_M", f"b_m{i}", channel.reference_gain, model_key),
                      (f"Y{i}_ALPHA", f"alpha_{i}", channel.alpha, f"{tdo_key}.alpha")]
        constants += [(f"Y{i}_ALPHA_B_HAT_{j}", f"alpha_{i} * B_hat_{i},{j}", channel.alpha * b, "design.tdc.b_hat")
                      for j, b in enumerate(design.b_hat[i - 1], 1) if b != 0]
        constants += [(f"Y{i}_K_{j}", f"K_{i},{j}", k, tdo_key) for j, k in enumerate(channel.tdo_gains, 1)]
    for j, (low, high) in enumerate(design.input_limits or ()):
        key = f"design.input_limits[{j}]"
        constants += [(f"U{j + 1}_MIN", f"lower limit of u_{j + 1}", low, key),
                      (f"U{j + 1}_MAX", f"upper limit of u_{j + 1}", high, key)]
    return tuple(constants)


# ---------------------------------------------------------------- the exact sampled loop

@dataclass(frozen=True, eq=False)
class MimoLoop:
    """The exact sampled loop of the MIMO law (command 0, no input limits) around a SampledPlant with m inputs
    and m outputs whose input is multiplied by an m x m `gain`: X_{k+1} = matrix(gain) X_k, with
        X = [x (N), zhat_1 (r_1) ... zhat_m (r_m), u_{k-1} ... u_{k-D} (m each), w_{k-1} ... w_{k-D} (m each)],
    D = max(d, ds_1 ... ds_m). Around the integrator chains y_i^(r_i) = sum_j b_ij u_j the gain is b(x); around
    a plant's linearization it is the identity (a scalar s: the plant's B scaled by s)."""
    base: np.ndarray            # (S, S): the loop with the plant's input cut
    input_column: np.ndarray    # (S, m): where gain @ u_k enters X_{k+1} (the plant's bd)
    input_row: np.ndarray       # (m, S): u_k = input_row @ X_k
    noise_columns: np.ndarray   # (S, m): where a measurement error n_i,k (y_i,k + n_i,k measured) enters X_{k+1}
    plant_order: int            # N
    hidden_modes: tuple[complex, ...] = ()

    def matrix(self, gain: np.ndarray | float) -> np.ndarray:
        """The loop matrix at `gain` (m, m), a stack of them at gains (k, m, m), or at a scalar s (s I)."""
        gain = np.asarray(gain)
        with np.errstate(all="ignore"):
            if gain.ndim == 0:
                return self.base + gain * (self.input_column @ self.input_row)
            return self.base + self.input_column @ gain @ self.input_row


def mimo_loop(design: MimoDesign, plant: SampledPlant) -> MimoLoop:
    """The loop of the law (docs/mimo.md) around `plant` (ad (N, N), bd (N, m), c (m, N)), written out row by row:
    each signal of sample k is a row vector over X_k, as in toolchain.design.closed_loop_matrix."""
    m, ts, d = design.num_outputs, design.sample_time, design.tdc_delay_samples
    degrees = design.relative_degree
    history = max(d, *(channel.tdo_delay_samples for channel in design.channels))
    n = len(plant.ad)
    size = n + sum(degrees) + 2 * m * history
    starts = n + np.concatenate(([0], np.cumsum(degrees)))           # zhat_i,1 is X[starts[i]]
    u_past = lambda j: n + sum(degrees) + m * j + np.arange(m)       # u_{k-1-j}
    w_past = lambda j: n + sum(degrees) + m * (history + j) + np.arange(m)
    unit = np.eye(size + m)                                           # entries S ... S + m - 1: the noise n_k
    b_hat, inverse = np.array(design.b_hat), np.array(design.b_hat_inverse)

    y = plant.c @ unit[:n] + unit[size:]                              # (m, S + m): y_k as measured
    e = np.array([unit[starts[i]] for i in range(m)]) - y
    model = np.array([sum(a * unit[starts[i] + j] for j, a in enumerate(channel.reference_coefficients))
                      for i, channel in enumerate(design.channels)])
    u = unit[u_past(d - 1)] + inverse @ (-unit[w_past(d - 1)] + model)
    w = np.array([channel.alpha * (unit[w_past(channel.tdo_delay_samples - 1)[i]]
                                   - b_hat[i] @ unit[u_past(channel.tdo_delay_samples - 1)] + b_hat[i] @ u)
                  + channel.tdo_gains[-1] * e[i] for i, channel in enumerate(design.channels)])

    rows = np.zeros((size, size + m))
    rows[:n, :n] = plant.ad
    for i, channel in enumerate(design.channels):
        zhat = starts[i] + np.arange(channel.relative_degree)
        for j in range(channel.relative_degree - 1):
            rows[zhat[j]] = unit[zhat[j]] + ts * (unit[zhat[j + 1]] + channel.tdo_gains[j] * e[i])
        rows[zhat[-1]] = unit[zhat[-1]] + ts * w[i]
    rows[u_past(0)], rows[w_past(0)] = u, w
    for j in range(1, history):
        rows[u_past(j)], rows[w_past(j)] = unit[u_past(j - 1)], unit[w_past(j - 1)]
    column = np.zeros((size, m))
    column[:n] = plant.bd.reshape(n, m)
    return MimoLoop(rows[:, :size], column, u[:, :size], rows[:, size:], n, hidden_modes_on_circle(plant))


def integrator_chains(design: MimoDesign) -> SampledPlant:
    """The nominal plant y_i^(r_i) = (b u)_i under a zero-order hold, b left out (MimoLoop's gain):
    each output's chain [y_i, ..., y_i^(r_i - 1)] (zoh_integrator_chain), one after the other."""
    degrees = design.relative_degree
    n, m = sum(degrees), design.num_outputs
    ad, bd, c = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    start = 0
    for i, r in enumerate(degrees):
        chain = slice(start, start + r)
        ad[chain, chain], bd[chain, i] = zoh_integrator_chain(r, design.sample_time)
        c[i, start] = 1.0
        start += r
    return SampledPlant(ad, bd, c)


def spectral_radii(matrices: Callable[[np.ndarray], np.ndarray], gains: np.ndarray) -> np.ndarray:
    """max |eigenvalue| of matrices(gains[k]) for each k, in batches; inf where a matrix is not finite."""
    radii = np.full(len(gains), math.inf)
    for start in range(0, len(gains), BATCH):
        stack = matrices(gains[start:start + BATCH])
        finite = np.all(np.isfinite(stack), axis=(1, 2))
        if finite.any():
            radii[start:start + BATCH][finite] = np.abs(np.linalg.eigvals(stack[finite])).max(axis=1)
    return radii


def shares_one_law(design: MimoDesign) -> bool:
    """Every output has the same r, reference model, observer, alpha and ds: then the loop decouples."""
    first = design.channels[0]
    same = lambda c: (c.relative_degree, c.reference_coefficients, c.tdo_gains, c.alpha, c.tdo_delay_samples)
    return all(same(channel) == same(first) for channel in design.channels)


def channel_design(design: MimoDesign, i: int) -> Design:
    """Output i's law as a single-input design with b_hat = 1 and the shared d (its loop gain is then b / b_hat)."""
    channel = design.channels[i]
    return Design(name=design.name, plant_file=design.plant_file, relative_degree=channel.relative_degree,
                  sample_time=design.sample_time, reference_coefficients=channel.reference_coefficients,
                  reference_gain=channel.reference_gain, b_hat=1.0, tdc_delay_samples=design.tdc_delay_samples,
                  tdo_gains=channel.tdo_gains, alpha=channel.alpha, tdo_delay_samples=channel.tdo_delay_samples,
                  input_limits=None, precision=design.precision,
                  checks=DesignChecks(region={}, b_ratio_min=math.nan, b_ratio_max=math.nan,
                                      stable_ratio_interval=None, spectral_radius_max=math.nan,
                                      zero_dynamics="none", failures=()))


def full_loop_radii(design: MimoDesign, b_values: np.ndarray) -> np.ndarray:
    """The spectral radius of the full loop matrix (mimo_loop on integrator_chains) at each b(x) of b_values."""
    return spectral_radii(mimo_loop(design, integrator_chains(design)).matrix, b_values)


def decoupled_radii(design: MimoDesign, b_values: np.ndarray) -> np.ndarray:
    """The same radii when every output shares one law (shares_one_law). With u~ = B_hat u the plant is
    y^(r) = Q u~, Q = b B_hat^-1, and the law acts on u~ output by output with b_hat = 1; in a Schur basis of Q
    the loop is block triangular, so its eigenvalues are those of the single-input loop at gain lambda for each
    eigenvalue lambda of Q (complex ones included)."""
    loop = sampled_loop(channel_design(design, 0), integrator_chain(channel_design(design, 0)))
    ratios = np.linalg.eigvals(b_values @ np.array(design.b_hat_inverse))       # (k, m)
    outer = np.outer(loop.input_column, loop.input_row)
    matrices = lambda q: loop.base + q[:, np.newaxis, np.newaxis] * outer
    return spectral_radii(matrices, ratios.ravel()).reshape(ratios.shape).max(axis=1)


# ---------------------------------------------------------------- the checks

def check_mimo_design(plant: PlantSpec, design: MimoDesign, b_function: BMatrixFunction, zero_dynamics: str,
                      linearization: PlantLinearization | None = None) -> MimoDesignChecks:
    """The checks of a MIMO design; each failure is one sentence in `failures` (docs/mimo.md, "MIMO design checks").

    1. b(x) over the check region (toolchain.region: design.check_region, or the default tube around the ideal
       run of toolchain.mimo.loop.mimo_ideal_run): finite, det b(x) of one sign.
    2. The nominal loop: the exact sampled loop of the law around y_i^(r_i) = sum_j b_ij u_j (ZOH) with b = b(x)
       at every sampled point: spectral radius < 1 at each. When every output shares one law, decided on the
       eigenvalues of b(x) B_hat^-1 (decoupled_radii); otherwise on the full loop matrix (full_loop_radii).
       Beside it, max || I - b(x) B_hat^-1 ||_2, the textbook sufficient condition (< 1), is reported.
    3. The plant loop: the same law around the plant's own linearization at each point of `linearization`.
    4. The zero dynamics must not be non-minimum-phase.
    """
    region = check_region(plant, design, mimo_ideal_run)
    points = region.sample()
    m = design.num_outputs
    with np.errstate(all="ignore"):
        b_values = np.asarray(b_function(points), dtype=float).reshape(len(points), m, m)
    finite = np.all(np.isfinite(b_values), axis=(1, 2))
    box_text = region_text(region.box)
    determinant = lambda p: _determinants(np.asarray(b_function(p), dtype=float).reshape(len(p), m, m))
    failures = region_failures(plant, region, determinant, points, _determinants(b_values), "det b(x)",
                               "so no B_hat fits: an eigenvalue of b(x) B_hat^-1 passes through 0, where the loop "
                               "cannot be stable")
    warnings: list[str] = []
    if not region.given:
        warnings += [f"b(x) depends on {x}, which the default check region holds at 0 (neither the ideal run nor "
                     f"the operating point moves it): b(x) was checked at {x} = 0 only; give design.check_region.{x} "
                     f"a range" for x in held_dependence(region.box, determinant)]

    inverse = np.array(design.b_hat_inverse)
    distinct, where = np.unique(b_values[finite].reshape(-1, m * m), axis=0, return_inverse=True)
    distinct = distinct.reshape(-1, m, m)
    decoupled = shares_one_law(design)
    radii_of = decoupled_radii if decoupled else full_loop_radii
    method = ("decoupled: the shared single-input loop at each eigenvalue of b(x) B_hat^-1" if decoupled else
              "full loop matrix")
    radii = radii_of(design, distinct)
    norms = np.linalg.norm(np.eye(m) - distinct @ inverse, 2, axis=(1, 2))
    ratios = np.linalg.eigvals(distinct @ inverse)
    spectral_radius_max = decoupling_norm_max = math.nan
    worst_state: dict[str, float] = {}
    if len(distinct):
        order = where.ravel()                        # the sampled points' order: the first worst one is named
        top = order[first_largest(radii[order])]
        spectral_radius_max, decoupling_norm_max = float(radii[top]), float(norms.max())
        worst = points[finite][np.flatnonzero(order == top)[0]]
        worst_state = {str(x): float(v) for x, v in zip(plant.states, worst)}
        unstable = np.count_nonzero(radii[where.ravel()] >= ON_CIRCLE)
        if radii[top] >= ON_CIRCLE:
            eigenvalues = ", ".join(complex_text(q) for q in np.linalg.eigvals(distinct[top] @ inverse))
            failures.append(f"The exact sampled loop on y_i^(r_i) = sum_j b_ij(x) u_j is unstable at {unstable} of "
                            f"{np.count_nonzero(finite)} sampled points of the check region {box_text}: spectral "
                            f"radius up to {radii[top]:.6g} at {_state_text(worst_state)} (b(x) B_hat^-1 has "
                            f"eigenvalues {eigenvalues} there; || I - b(x) B_hat^-1 ||_2 = {norms[top]:.4g}).")

        warnings += edge_warning("the nominal loop over the check region", "the largest spectral radius",
                                 spectral_radius_max)

    plant_loops = tuple(_plant_loop_check(design, point) for point in (linearization.points if linearization else ()))
    failed, warned = plant_findings(plant_loops, linearization, zero_dynamics)
    failures += failed
    warnings += warned
    shared = tuple((float(lo), float(hi)) for lo, hi in
                   (stable_ratio_intervals(channel_design(design, 0)) if decoupled else ()))
    b_margin, b_margin_method = _shared_margin(shared, ratios), "shared law"
    if b_margin is None and len(distinct) and spectral_radius_max < ON_CIRCLE:
        b_margin, b_margin_method = scaled_margin(design, distinct), "scan of s b(x)"
    if b_margin is not None:
        warnings += margin_warning("the nominal loop over the check region", b_margin)
    margins = [b_margin, *(loop.margin for loop in plant_loops)]
    nominal = mimo_loop(design, integrator_chains(design))
    at_b_hat = _noise_gains(nominal, np.array(design.b_hat))
    noise = _noise_to_input(nominal, plant_loops, lambda: np.asarray(
        b_function(np.array([plant.x0], dtype=float)), dtype=float).reshape(m, m))
    sigma = measurement_noise_std(plant)
    return MimoDesignChecks(
        region=region.box, region_source=region.source, spectral_radius_max=spectral_radius_max,
        decoupling_norm_max=decoupling_norm_max, zero_dynamics=zero_dynamics, failures=tuple(failures),
        warnings=tuple(warnings),
        spectral_radius_at_b_hat=float(radii_of(design, np.array(design.b_hat)[np.newaxis])[0]),
        plant_loops=plant_loops, plant_notes=linearization.notes if linearization else
        ("not checked: no linearization of the plant was given",), method=method, worst_state=worst_state,
        sampled_points=len(points),
        ratio_moduli=(float(np.abs(ratios).min()), float(np.abs(ratios).max())) if ratios.size else (math.nan,) * 2,
        ratio_imaginary_max=float(np.abs(ratios.imag).max()) if ratios.size else math.nan,
        shared_stable_intervals=shared, b_margin=b_margin, b_margin_method=b_margin_method if b_margin else "",
        margin=math.nan if None in margins else min(margin.smallest for margin in margins), noise_to_input=noise,
        noise_to_input_at_b_hat=at_b_hat,
        input_noise_std=tuple(gain * sigma for gain in noise) if sigma is not None else (math.nan,) * m)


def _shared_margin(intervals: tuple[tuple[float, float], ...], ratios: np.ndarray) -> Margin | None:
    """Scaling b(x) by q scales every eigenvalue of b(x) B_hat^-1 by q: where they are all real and inside one
    stable interval of the shared law, the factors q may fall and rise by before one leaves it."""
    if not ratios.size or np.any(ratios.imag != 0):
        return None
    low, high = float(ratios.real.min()), float(ratios.real.max())
    around = [(lo, hi) for lo, hi in intervals if lo < low and high < hi]
    if not around:
        return None
    lo, hi = around[0]
    return Margin(low / lo, hi / high, lo <= RATIO_SCAN[0], hi >= RATIO_SCAN[1])


def scaled_margin(design: MimoDesign, b_values: np.ndarray) -> Margin | None:
    """The factors s on b(x) (s b(x) at every b(x) of b_values, (k, m, m)) in RATIO_SCAN for which the nominal
    loop stays stable at every point, out from s = 1: along a log-spaced grid (REGION_SCAN_POINTS across
    RATIO_SCAN, 8.7 % apart) to the first grid point where a loop is unstable, then bisected to
    RATIO_EDGE_TOLERANCE on the points unstable there; None where s = 1 is unstable. Each grid step is one
    eigenvalue solve per point (at most REGION_SCAN_POINTS of them), each bisection step one per point left.
    Blind spot: a window of s narrower than the grid's step where a point is unstable between two stable grid
    points. The rank-one edge method of the single-input check (an edge where the scalar 1 / G(e^(i theta)) is
    real) does not carry over: with m inputs s enters through an m x m transfer matrix G(z), an edge is where
    one of its m eigenvalue branches is real, and those branches would have to be followed over theta."""
    loop = mimo_loop(design, integrator_chains(design))
    radii = lambda s, points: spectral_radii(loop.matrix, s * points)
    if np.any(radii(1.0, b_values) >= ON_CIRCLE):
        return None
    grid = np.geomspace(RATIO_SCAN[0], RATIO_SCAN[1], REGION_SCAN_POINTS)

    def edge(outward: np.ndarray) -> tuple[float, bool]:
        previous = 1.0
        for s in outward:
            unstable = radii(float(s), b_values) >= ON_CIRCLE
            if unstable.any():
                critical = b_values[unstable]
                # the edge between a stable grid point and this one: where a modulus reaches 1
                return bisect_edge(lambda q: bool(np.all(radii(q, critical) < 1)), previous, float(s)), False
            previous = float(s)
        return previous, True

    (high, high_limited), (low, low_limited) = edge(grid[grid > 1]), edge(grid[grid < 1][::-1])
    return Margin(1.0 / low, high, low_limited, high_limited)


def _noise_gains(loop: MimoLoop, gain: np.ndarray | float) -> tuple[float, ...]:
    """Per input, the std of u_j per unit std of white noise on every output (independent) of the loop at `gain`
    once settled (toolchain.design.stationary_gains); nan where the loop is unstable."""
    m = loop.input_row.shape[0]
    if not loop_spectrum(loop, gain).stable:
        return (math.nan,) * m
    return tuple(float(v) for v in stationary_gains(loop.matrix(gain), loop.noise_columns, loop.input_row))


def _noise_to_input(nominal: MimoLoop, plant_loops: tuple[MimoPlantLoopCheck, ...],
                    b_at_x0: Callable[[], np.ndarray]) -> tuple[float, ...]:
    """Per input, the largest noise gain of the plant loops; without them, the nominal loop's at b(x0)."""
    if plant_loops:
        if any(loop.verdict == "unstable" for loop in plant_loops):
            return (math.nan,) * nominal.input_row.shape[0]
        return tuple(float(v) for v in np.max([loop.noise_to_inputs for loop in plant_loops], axis=0))
    with np.errstate(all="ignore"):
        b0 = b_at_x0()
    return _noise_gains(nominal, b0) if np.all(np.isfinite(b0)) else (math.nan,) * nominal.input_row.shape[0]


def _determinants(b_values: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        return np.where(np.all(np.isfinite(b_values), axis=(1, 2)),
                        np.linalg.det(np.where(np.isfinite(b_values), b_values, 0.0)), math.nan)


def _state_text(state: Mapping[str, float]) -> str:
    return ", ".join(f"{x} = {v:.4g}" for x, v in state.items())


def _plant_loop_check(design: MimoDesign, point: PlantPoint) -> MimoPlantLoopCheck:
    """Check 3 at one point: the spectrum of the loop around point.sampled (ad, bd (n, m), c (m, n)); the stable
    intervals of a factor s on the plant's B (B -> s B) in RATIO_SCAN, by toolchain.design.scan_gain_intervals (a
    log-spaced scan, each edge bisected: some 1,300 eigenvalue solves; see scaled_margin for why not the edge
    method); the margin of s = 1 in its interval; the noise gains per input (_noise_gains)."""
    loop = mimo_loop(design, point.sampled)
    spectrum = loop_spectrum(loop, np.eye(design.num_outputs))
    intervals = scan_gain_intervals(loop)
    interval = next(((lo, hi) for lo, hi in intervals if lo < 1 < hi), None)
    finite = math.isfinite(spectrum.spectral_radius)
    noise = _noise_gains(loop, np.eye(design.num_outputs))
    return MimoPlantLoopCheck(
        label=point.label, state=dict(point.state), input=tuple(float(u) + 0.0 for u in point.input),
        spectral_radius=spectrum.spectral_radius, moved_radius=spectrum.moved_radius,
        frequency=abs(float(np.angle(spectrum.dominant))) / design.sample_time if finite else math.nan,
        verdict=spectrum.verdict, fixed_modes=spectrum.fixed_modes,
        stable_gain_intervals=tuple((float(lo), float(hi)) for lo, hi in intervals),
        margin=interval_margin(interval, 1.0, 1.0) if interval and spectrum.stable else None,
        noise_to_input=max(noise), noise_to_inputs=noise)


# ---------------------------------------------------------------- reports

def mimo_checks_json(design: MimoDesign) -> dict:
    """The checks as a JSON-ready mapping (summary.json "checks"), keys as the single-input checks_json where
    they mean the same; NaN becomes null."""
    checks = design.checks
    return {
        "passed": checks.passed,
        "region": {x: [lo, hi] for x, (lo, hi) in checks.region.items()},
        "region_source": checks.region_source,
        "sampled_points": checks.sampled_points,
        "method": checks.method,
        "spectral_radius_max": json_number(checks.spectral_radius_max),
        "worst_state": dict(checks.worst_state),
        "spectral_radius_at_b_hat": json_number(checks.spectral_radius_at_b_hat),
        "decoupling_norm_max": json_number(checks.decoupling_norm_max),
        "ratio_moduli": [json_number(v) for v in checks.ratio_moduli],
        "ratio_imaginary_max": json_number(checks.ratio_imaginary_max),
        "shared_stable_intervals": [list(interval) for interval in checks.shared_stable_intervals],
        "b_margin": margin_json(checks.b_margin),
        "b_margin_method": checks.b_margin_method,
        "ratio_scan": list(RATIO_SCAN),
        "plant_loops": [{
            **plant_loop_json(loop),
            "stable_gain_intervals": [list(interval) for interval in loop.stable_gain_intervals],
            "margin": margin_json(loop.margin), "noise_to_input": [json_number(v) for v in loop.noise_to_inputs],
        } for loop in checks.plant_loops],
        "plant_notes": list(checks.plant_notes),
        "margin": json_number(checks.margin),
        "noise_to_input": [json_number(v) for v in checks.noise_to_input],
        "noise_to_input_at_b_hat": [json_number(v) for v in checks.noise_to_input_at_b_hat],
        "input_noise_std": [json_number(v) for v in checks.input_noise_std],
        **verdicts_json(checks),
    }


def format_mimo_checks(design: MimoDesign) -> str:
    """The checks as a few lines of text for people."""
    checks = design.checks
    laws = "; ".join(f"{c.output}: r = {c.relative_degree}, ds = {c.tdo_delay_samples}, alpha = {c.alpha:g}"
                     for c in design.channels)
    lines = [
        f"design checks for {design.name} ({design.plant_file}):",
        f"  discrete loop: Ts = {design.sample_time:g} s, d = {design.tdc_delay_samples}; {laws}",
        f"  b(x) sampled at {checks.sampled_points} points of {region_text(checks.region)}",
        f"    ({'the check region: ' if checks.region_source == GIVEN else 'the default check region: '}"
        f"{checks.region_source})",
        f"  exact discrete loop on y_i^(r_i) = sum_j b_ij(x) u_j ({checks.method}): worst spectral radius "
        f"{checks.spectral_radius_max:.6g}" + (f" at {_state_text(checks.worst_state)}" if checks.worst_state
                                               else ""),
        f"    at b(x) = B_hat: {checks.spectral_radius_at_b_hat:.6g}",
        f"  || I - b(x) B_hat^-1 ||_2 over the region: up to {checks.decoupling_norm_max:.4g} (the textbook "
        f"sufficient condition asks < 1; the exact loop above decides)",
        f"  eigenvalues of b(x) B_hat^-1 over the region: moduli {checks.ratio_moduli[0]:.4g} to "
        f"{checks.ratio_moduli[1]:.4g}, " + ("all real" if checks.ratio_imaginary_max == 0 else
                                          f"imaginary parts up to {checks.ratio_imaginary_max:.4g}"),
    ]
    if checks.shared_stable_intervals:
        lines.append(f"    the shared single-input loop is {stability_text(checks.shared_stable_intervals)}")
    if checks.b_margin is not None:
        lines.append(f"  margin ({checks.b_margin_method}): b(x) may {margin_text(checks.b_margin)} before the "
                     f"nominal loop is unstable")
    lines += [
        "  exact discrete loop around the plant's linearization (design model, nominal parameters):",
    ]
    for loop in checks.plant_loops:
        text = (f"    {loop.label} ({point_text(loop.state, loop.input)}): spectral radius "
                f"{loop.spectral_radius:.6g}, {loop.verdict}")
        lines.append(text + (f"; B may {margin_text(loop.margin)}" if loop.margin else ""))
    lines += [f"    ({note})" for note in checks.plant_notes]
    lines.append(f"  zero dynamics: {checks.zero_dynamics}")
    if checks.noise_to_input and all(math.isfinite(v) for v in checks.noise_to_input):
        gains = lambda values: ", ".join(f"{u} {v:.4g}" for u, v in zip(design.inputs, values))
        noise = (f"  noise: std of each input per unit std of white noise on every output (independent): "
                 f"{gains(checks.noise_to_input)}")
        if all(math.isfinite(v) for v in checks.input_noise_std):
            noise += f"; for simulation.noise and quantization: {gains(checks.input_noise_std)}"
        lines.append(noise)
    lines.append(f"  these checks are linear, around the points above; not covered: {', '.join(NOT_COVERED)}")
    lines += [f"  WARNING: {warning}" for warning in checks.warnings]
    lines += [f"  FAILED: {failure}" for failure in checks.failures] or ["  passed"]
    return "\n".join(lines)
