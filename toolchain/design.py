"""TDC/TDO design numbers from the `design` block, and the stability checks of that design (stage 3).

(This header and the two dataclasses below are the interface; the functions are filled in.)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping


@dataclass(frozen=True)
class DesignChecks:
    """What the tool checked about a design before generating code for it."""
    region: Mapping[str, tuple[float, float]]      # state box over which b(x)/b_hat was sampled
    b_ratio_min: float                             # min of b(x)/b_hat over the region
    b_ratio_max: float                             # max of b(x)/b_hat over the region
    stable_ratio_interval: tuple[float, float] | None   # b/b_hat interval (containing 1) where the
                                                        # exact discrete loop is stable; None if 1 is not
    spectral_radius_max: float                     # worst spectral radius for b over [b_min, b_max]
    zero_dynamics: str                             # classification from the analysis
    failures: tuple[str, ...]                      # one sentence per failed check; empty = passed

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass(frozen=True)
class Design:
    """A complete, validated TDC + TDO design in the discrete form of ERRATA.md."""
    name: str                                      # plant name (C symbol prefix)
    plant_file: str
    relative_degree: int                           # r
    sample_time: float                             # Ts [s]
    reference_coefficients: tuple[float, ...]      # a_m1 ... a_mr
    reference_gain: float                          # b_m
    b_hat: float
    tdc_delay_samples: int                         # d = L / Ts
    tdo_gains: tuple[float, ...]                   # K_1 ... K_r (multiplying zhat_1 - y)
    alpha: float
    tdo_delay_samples: int                         # ds = L* / Ts
    input_limits: tuple[float, float] | None
    precision: str                                 # "double" | "float"
    checks: DesignChecks
