"""Design, simulate and plot a plant through the Python API only.

    python examples/design_and_simulate.py [OUT.png]        (default: design_and_simulate.png)

The plant is the paper's (plants/third_order.yaml). Its own design, b_hat = 4, fails iol-gen's check
of the exact sampled loop, which says which b_hat would pass; b_hat = 12 is one of them. With it the
script simulates the time delay observer (tdo) and, for comparison, numerical differentiation
(numdiff) with a little measurement noise, and plots both against the reference model.
"""
from __future__ import annotations

import sys
from pathlib import Path

import toolchain

PLANT = Path(__file__).resolve().parent.parent / "plants" / "third_order.yaml"
B_HAT = 12.0           # inside the range the design check suggests for this plant
NOISE = 0.001          # amplitude of the uniform measurement noise
DURATION = 5.0         # [s]


def main(out: Path) -> int:
    plant = toolchain.load_plant(PLANT)
    analysis = toolchain.analyze(plant)
    print(f"{plant.name}: relative degree {analysis.relative_degree}, "
          f"zero dynamics {analysis.zero_dynamics.classification}")

    paper = toolchain.generate(plant, analysis=analysis, force=True)
    print(f"the paper's design (b_hat = {plant.design.tdc.b_hat:g}) fails its check:")
    for failure in paper.checks.failures:
        print(f"  {failure}")

    remedy = toolchain.generate(plant, analysis=analysis, tdc_b_hat=B_HAT)
    checks = remedy.checks
    stable = ", ".join(f"({low:.4g}, {high:.4g})" for low, high in checks.stable_ratio_intervals)
    print(f"b_hat = {B_HAT:g}: checks passed; b(x)/b_hat over the check region is in "
          f"[{checks.b_ratio_min:.4g}, {checks.b_ratio_max:.4g}], the sampled loop is stable for {stable}")

    runs = [toolchain.simulate(plant, analysis=analysis, controller=controller, tdc_b_hat=B_HAT,
                               noise_amplitude=NOISE, duration=DURATION)
            for controller in ("tdo", "numdiff")]
    for run in runs:
        print(f"{run.controller:>8}: tracking rms {run.tracking_rms:.3g}, largest |u| {run.max_abs_input:.3g}"
              + (" (diverged)" if run.diverged else ""))
    toolchain.plot_result(runs, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("design_and_simulate.png")))
