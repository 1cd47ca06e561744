"""MIMO design: one reference model and observer per output, B_hat (m x m), and the checks of the exact loop."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from ..design import PlantLoopCheck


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
    plant_loops: tuple[PlantLoopCheck, ...] = ()
    plant_notes: tuple[str, ...] = ()
    method: str = ""                           # how the loop was decided ("full loop matrix" | "decoupled ...")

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
