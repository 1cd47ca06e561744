"""How long `iol-gen tune` takes: the paper's plant and two 4-state plants, every design key searched.

`tune_section()` returns the markdown lines of BENCHMARKS.md's section (benchmarks/run.py). The
target: a 4-state plant tuned in under 60 s (wall time, on the machine the table names).
Standalone: `python benchmarks/tune_bench.py [--into BENCHMARKS.md]` prints the section, or puts it
into BENCHMARKS.md in place of the one there (the rest of the file as it was).
"""
from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from toolchain.output import write_file  # noqa: E402
from toolchain.tuning import tune  # noqa: E402

TARGET_SECONDS = 60.0
HEADING = "## Tuning: `iol-gen tune`, every design key searched"
# The flexible joint's file has no design block: the sample time and the behaviour wanted are given here.
FLEXIBLE_JOINT_DESIGN = """\
design:
  sample_time: 0.001
  reference_model: {poles: [-5, -6, -7, -8]}
  check_region: {x1: [-0.5, 0.5]}
simulation:
  duration: 3
  reference: {kind: step, value: 0.5}
"""


def tune_section() -> list[str]:
    lines = [HEADING, "",
             "`benchmarks/tune_bench.py`: one `tune` per plant with the default grid (480 points), wall and CPU "
             "seconds from reading the file to the chosen design (analysis, grid, checks, the simulated shortlist). "
             f"Target: a 4-state plant in under {TARGET_SECONDS:.0f} s.", "",
             "| plant | states | grid | checked in full | simulated | wall [s] | CPU [s] | chosen: rms y - y_m | target |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    with tempfile.TemporaryDirectory(prefix="iol-gen-tune-bench-") as scratch:
        joint = Path(scratch) / "flexible_joint.yaml"
        joint.write_text((ROOT / "plants" / "flexible_joint.yaml").read_text() + FLEXIBLE_JOINT_DESIGN)
        for label, path in (("third_order (the paper's)", ROOT / "plants" / "third_order.yaml"),
                            ("pneumatic_servo", ROOT / "plants" / "pneumatic_servo.yaml"),
                            ("flexible_joint (design block above)", joint)):
            wall, cpu = time.perf_counter(), time.process_time()
            tuning = tune(path, free=("tdc", "tdo"))
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            states = len(tuning.source.plant.states)
            verdict = (f"{'within' if wall < TARGET_SECONDS else 'OVER'} {TARGET_SECONDS:.0f} s" if states == 4
                       else "")
            lines.append(f"| {label} | {states} | {tuning.grid} | {len(tuning.checked)} | {tuning.simulated} | "
                         f"{wall:.1f} | {cpu:.1f} | {tuning[0].tracking_rms:.3g} | {verdict} |")
            print(lines[-1], flush=True)
    return lines + ["", "The flexible joint's file has no design block; the benchmark adds:", "", "```yaml",
                    *FLEXIBLE_JOINT_DESIGN.splitlines(), "```"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--into", type=Path, metavar="BENCHMARKS.md",
                        help="replace this section of the file (or append it) instead of printing it")
    args = parser.parse_args()
    section = "\n".join(tune_section()) + "\n"
    if args.into is None:
        print(section, end="")
        return 0
    text = args.into.read_text()
    pattern = re.compile(rf"^{re.escape(HEADING)}\n.*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip("\n") + "\n\n" + section
    write_file(text, args.into)
    print(f"wrote {args.into}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
