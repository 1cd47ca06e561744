"""make mutate: mutation testing of the stages whose bugs give a wrong answer silently (mutmut).

Each module is mutated in its own snapshot of the committed tree (git archive HEAD into build/mutate/NAME/,
so the work tree is never touched and a colleague's edit in progress is not mutated), with its own test files:
mutmut runs those once to learn which tests reach which function, then for each mutant only the tests that
reach the mutated function, stopping at the first failure. Each module has a time budget; mutants left when
it runs out are reported as not checked. The report (build/mutate/report.md) has the score per module and
the diff of every surviving mutant.

    python benchmarks/mutate.py [MODULE ...] [--budget SECONDS] [--sample DIGITS]

Default: every module, 300 s each, the mutants whose number ends in 0 (a tenth, spread over every function:
mutmut numbers each function's mutants in source order); --sample 0123456789 takes them all.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "mutate"
BIN = Path(sys.executable).parent
# module -> the test files that exercise it (run whole once for the coverage map, then per mutant)
MODULES = {                  # in the order run
    "design": ("toolchain/design.py", ["tests/test_design.py", "tests/test_loop.py", "tests/test_blind_spots.py",
                                       "tests/test_mutants_design.py"]),
    "analysis": ("toolchain/analysis.py", ["tests/test_analysis.py", "tests/test_blind_spots.py",
                                           "tests/test_mutants_analysis.py"]),
    "normal_form": ("toolchain/normal_form.py", ["tests/test_analysis.py", "tests/test_blind_spots.py",
                                                 "tests/test_mutants_analysis.py"]),
    "region": ("toolchain/region.py", ["tests/test_design.py", "tests/test_blind_spots.py"]),
    "lower": ("toolchain/lower.py", ["tests/test_codegen.py", "tests/test_mimo_codegen.py"]),
    "render": ("toolchain/render.py", ["tests/test_codegen.py", "tests/test_layout.py"]),
    "reference": ("toolchain/reference.py", ["tests/test_reference.py", "tests/test_references.py"]),
    "verification": ("toolchain/verification.py", ["tests/test_verify.py", "tests/test_verify_sensitivity.py"]),
    "mimo_design": ("toolchain/mimo/design.py", ["tests/test_mimo_design.py"]),
}
# what the tests read beside the code (ROOT in tests/conftest.py is the mutants/ folder mutmut runs in)
ALSO_COPY = ["plants", "generated", "templates", "benchmarks", "docs", "examples", "studies", "results",
             "README.md", "BENCHMARKS.md", "Makefile"]
STATUS = re.compile(r"^\s+(\S+): (.+)$")


def config(module: str, tests: list[str]) -> str:
    """mutmut's setup.cfg for one module (pyproject.toml has no [tool.mutmut], so setup.cfg is read)."""
    lines = ["[mutmut]", "source_paths = toolchain", f"only_mutate = {module}",
             # a fresh process per mutant (no cache of a clean run shared with the mutants)
             "process_isolation = forkserver", "use_git_change_detection = false",
             "also_copy =", *(f"    {path}" for path in ALSO_COPY),
             "pytest_add_cli_args_test_selection =", *(f"    {path}" for path in tests),
             "pytest_add_cli_args =", "    -p", "    no:cacheprovider", ""]
    return "\n".join(lines)


def snapshot(folder: Path) -> None:
    """The committed tree (HEAD) in `folder`."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "HEAD"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)


def run_module(name: str, budget: float, sample: str) -> dict:
    """Mutate one module within `budget` seconds, the mutants whose number ends in a digit of `sample`; their
    statuses and the diffs of the survivors."""
    module, tests = MODULES[name]
    folder = BUILD / name
    snapshot(folder)
    (folder / "setup.cfg").write_text(config(module, tests))
    start = time.monotonic()
    with open(folder / "mutmut.log", "w") as log:
        selection = [f"*__mutmut_*{digit}" for digit in sample]
        process = subprocess.Popen([str(BIN / "mutmut"), "run", "--max-children", "2", *selection], cwd=folder, stdout=log,
                                   stderr=subprocess.STDOUT, start_new_session=True)
        try:
            process.wait(timeout=budget)
            finished = True
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait()
            finished = False
    seconds = time.monotonic() - start
    listing = subprocess.run([str(BIN / "mutmut"), "results", "--all", "true"], cwd=folder, capture_output=True,
                             text=True).stdout
    statuses = {key: status for key, status in (match.groups() for match in map(STATUS.match, listing.splitlines())
                                                if match) if key[-1] in sample}
    survivors = {key: subprocess.run([str(BIN / "mutmut"), "show", key], cwd=folder, capture_output=True,
                                     text=True).stdout for key, status in statuses.items() if status == "survived"}
    return {"name": name, "module": module, "tests": tests, "seconds": seconds, "finished": finished,
            "statuses": statuses, "survivors": survivors}


def score(statuses: dict[str, str]) -> tuple[int, int, int, int]:
    """(killed, survived, not run, total): a timeout counts as killed (the mutant hangs a test); 'no tests'
    (no selected test reaches the function) as survived; not checked (the budget ran out) as not run."""
    counts = {}
    for status in statuses.values():
        counts[status] = counts.get(status, 0) + 1
    killed = counts.get("killed", 0) + counts.get("timeout", 0) + counts.get("segfault", 0)
    survived = counts.get("survived", 0) + counts.get("no tests", 0) + counts.get("suspicious", 0)
    return killed, survived, len(statuses) - killed - survived, len(statuses)


def report(results: list[dict]) -> str:
    rows = ["| module | tests | mutants | killed | survived | not run | score | time |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for result in results:
        killed, survived, not_run, total = score(result["statuses"])
        rate = f"{killed / (killed + survived):.1%}" if killed + survived else "-"
        rows.append(f"| {result['module']} | {', '.join(Path(t).name for t in result['tests'])} | {total} | {killed} | "
                    f"{survived} | {not_run} | {rate} | {result['seconds']:.0f} s"
                    f"{'' if result['finished'] else ' (budget)'} |")
    parts = ["# make mutate", "", *rows, ""]
    for result in results:
        others = sorted(f"{key}: {status}" for key, status in result["statuses"].items()
                        if status not in ("killed", "survived", "timeout"))
        if result["survivors"] or others:
            parts += [f"## {result['module']}", ""]
        for key, diff in sorted(result["survivors"].items()):
            parts += ["```diff", diff.strip(), "```", ""]
        if others:
            parts += ["Not killed and not survived:", "", *(f"- {line}" for line in others), ""]
    return "\n".join(parts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", metavar="MODULE", help=f"of {', '.join(MODULES)} (default: all)")
    parser.add_argument("--budget", type=float, default=300.0, help="seconds per module (default 300)")
    parser.add_argument("--sample", default="0", help="last digits of the mutants run (default 0: a tenth)")
    args = parser.parse_args()
    unknown = [name for name in args.modules if name not in MODULES]
    if unknown:
        parser.error(f"unknown module {unknown[0]!r}: the modules are {', '.join(MODULES)}")
    results = []
    for name in args.modules or list(MODULES):
        result = run_module(name, args.budget, args.sample)
        killed, survived, not_run, total = score(result["statuses"])
        print(f"{result['module']}: {total} mutants, {killed} killed, {survived} survived, {not_run} not run "
              f"({result['seconds']:.0f} s{'' if result['finished'] else ', budget reached'})", flush=True)
        results.append(result)
        (BUILD / "report.md").write_text(report(results))
    print(f"report: {(BUILD / 'report.md').relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
