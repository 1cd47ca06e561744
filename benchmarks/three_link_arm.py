"""Analysis time of a planar three-link arm (6 states, 3 torques; issue 15's target: under 10 s), against
the two-link arm of plants/two_link_arm.yaml in the same run.

The arm moves in a vertical plane: link i (mass m_i, length l_i, centre of mass lc_i from its joint,
inertia I_i about it, viscous friction b_i at its joint) at the angle theta_i = q_1 + ... + q_i from the
horizontal, gravity along -y. Its equations come from the Lagrangian here, not from a file: with the
centre of mass of link i at p_i = sum_{a<i} l_a e^{j theta_a} + lc_i e^{j theta_i} (the plane as complex
numbers), M(q) = sum_i m_i Re(conj(dp_i/dq)^T dp_i/dq) + I_i (the rotation of link i is dtheta_i), the
Coriolis and centrifugal terms from M's Christoffel symbols, G = dV/dq with V = g0 sum_i m_i Im(p_i),
and q'' = M^-1 (tau - C q' - G - F q') written with M^-1 = adj(M) / det(M), so that the g columns are
the columns of M(q)^-1 (the decoupling matrix; r = (2, 2, 2)). Before anything is timed, the same
construction with two links is checked against plants/two_link_arm.yaml (Spong, Hutchinson and
Vidyasagar's arm) at random states, and the three-link arm's f and g against its energy balance.

Timed per arm, in a new Python process: reading the plant file (parsing and validating the
expressions), toolchain.analyze, and the report (to_json and the whiteboard text, what `iol-gen analyze`
prints), CPU seconds (time.process_time) and wall seconds, the first run (SymPy's cache empty) and the
best of the next REPEATS - 1; and `iol-gen analyze FILE` as a command.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import sympy as sp
import yaml

from toolchain.api import analyze, load_plant, plant_from_dict
from toolchain.mimo.analysis_report import mimo_analysis_text

ROOT = Path(__file__).resolve().parent.parent
TWO_LINK_FILE = ROOT / "plants" / "two_link_arm.yaml"
REPEATS = 3
TARGET_SECONDS = 10.0
# links 1 and 2 as in plants/two_link_arm.yaml; link 3: a 0.20 m, 0.5 kg uniform bar (I = m l^2 / 12)
PARAMETERS = {"m1": 1.5, "l1": 0.35, "lc1": 0.175, "I1": 0.0153125,
              "m2": 1.0, "l2": 0.30, "lc2": 0.15, "I2": 0.0075,
              "m3": 0.5, "l3": 0.20, "lc3": 0.10, "I3": 0.5 * 0.20 ** 2 / 12,
              "g0": 9.81, "b1": 0.08, "b2": 0.05, "b3": 0.03}


def arm_equations(links: int) -> tuple[list[sp.Symbol], list[sp.Expr], list[list[sp.Expr]], sp.Matrix, sp.Expr]:
    """States (q, dq), f, the g columns (one list per torque), M(q) and the potential energy V(q) of a planar
    arm of `links` links."""
    q = sp.symbols(f"q1:{links + 1}")
    dq = sp.symbols(f"dq1:{links + 1}")
    m, lc, inertia, b = (sp.symbols(f"{name}1:{links + 1}") for name in ("m", "lc", "I", "b"))
    length = sp.symbols(f"l1:{links + 1}")
    g0 = sp.Symbol("g0")
    theta = [sum(q[:i + 1]) for i in range(links)]

    def arms(i: int) -> list[tuple[sp.Expr, int]]:
        """Link i's centre of mass as (length, angle index) terms: sum of r e^{j theta_a}."""
        return [(length[a], a) for a in range(i)] + [(lc[i], i)]

    def mass_entry(j: int, k: int) -> sp.Expr:
        total = sp.Integer(0)
        for i in range(links):
            # dp_i/dq_j = j sum over the terms whose angle includes q_j (a >= j); Re(conj(x) y) of two such sums
            terms_j = [(r, a) for r, a in arms(i) if a >= j]
            terms_k = [(r, a) for r, a in arms(i) if a >= k]
            total += m[i] * sum(ra * rb * sp.cos(theta[b_] - theta[a]) for ra, a in terms_j for rb, b_ in terms_k)
            if i >= max(j, k):
                total += inertia[i]
        return total

    mass = sp.Matrix(links, links, lambda j, k: mass_entry(min(j, k), max(j, k)))
    potential = g0 * sum(m[i] * sum(r * sp.sin(theta[a]) for r, a in arms(i)) for i in range(links))
    bias = []
    for i in range(links):
        coriolis = sum(sp.Rational(1, 2) * (sp.diff(mass[i, j], q[k]) + sp.diff(mass[i, k], q[j])
                                           - sp.diff(mass[j, k], q[i])) * dq[j] * dq[k]
                       for j in range(links) for k in range(links))
        bias.append(coriolis + sp.diff(potential, q[i]) + b[i] * dq[i])
    adjugate = mass.adjugate()
    det = sum(mass[0, j] * adjugate[j, 0] for j in range(links))       # Laplace along the first row
    f = [*dq, *(sum(-adjugate[i, j] * bias[j] for j in range(links)) / det for i in range(links))]
    columns = [[sp.Integer(0)] * links + [adjugate[i, j] / det for i in range(links)] for j in range(links)]
    return [*q, *dq], f, columns, mass, potential


def arm_plant(links: int) -> dict:
    """The plant mapping of the arm (plant_from_dict reads it as it reads a file)."""
    states, f, columns, _, _ = arm_equations(links)
    names = {str(s) for expr in (*f, *(e for c in columns for e in c)) for s in expr.free_symbols}
    torques = [f"tau{i}" for i in range(1, links + 1)]
    return {"name": f"arm{links}", "states": [str(s) for s in states], "inputs": torques,
            "outputs": [f"angle{i}" for i in range(1, links + 1)],
            "parameters": {name: value for name, value in PARAMETERS.items() if name in names},
            "f": [str(e) for e in f], "g": {tau: [str(e) for e in column] for tau, column in zip(torques, columns)},
            "h": [f"q{i}" for i in range(1, links + 1)],
            "operating_point": {**{f"q{i}": 0 for i in range(1, links + 1)}, "q2": "pi/2",
                                **{f"dq{i}": 0 for i in range(1, links + 1)}}}


def check_against_the_two_link_file(points: int = 20, seed: int = 7) -> float:
    """The largest relative difference of f and g between arm_plant(2) and plants/two_link_arm.yaml at
    random states and parameters (independent: the file writes Spong et al.'s D(q) by hand)."""
    derived, written = plant_from_dict(arm_plant(2)), load_plant(TWO_LINK_FILE)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(points):
        values = {str(p): rng.uniform(0.5, 1.5) * PARAMETERS[str(p)] for p in written.parameters}
        values |= {str(s): rng.uniform(-3, 3) for s in written.states}
        pairs = list(zip(derived.f, written.f)) + [
            (a, b) for ca, cb in zip(derived.g_columns, written.g_columns) for a, b in zip(ca, cb)]
        for a, b in pairs:
            va, vb = (float(e.subs({s: values[str(s)] for s in e.free_symbols})) for e in (a, b))
            worst = max(worst, abs(va - vb) / max(1.0, abs(vb)))
    return worst


def energy_residual(links: int = 3, points: int = 20, seed: int = 1) -> float:
    """The largest relative residual of the energy balance dE/dt = dq . tau - sum_i b_i dq_i^2 along f + g tau
    (E = dq^T M dq / 2 + V) at random states, torques and parameters: f and g are the Lagrangian's."""
    states, f, columns, mass, potential = arm_equations(links)
    q, dq = states[:links], states[links:]
    tau, b = sp.symbols(f"tau1:{links + 1}"), sp.symbols(f"b1:{links + 1}")
    energy = (sp.Matrix(dq).T * mass * sp.Matrix(dq))[0] / 2 + potential
    acceleration = [f[links + i] + sum(columns[j][links + i] * tau[j] for j in range(links)) for i in range(links)]
    rate = sum(sp.diff(energy, q[i]) * dq[i] + sp.diff(energy, dq[i]) * acceleration[i] for i in range(links))
    supplied = sum(dq[i] * tau[i] - b[i] * dq[i] ** 2 for i in range(links))
    symbols = sorted((rate - supplied).free_symbols, key=str)
    residual, scale = sp.lambdify(symbols, rate - supplied), sp.lambdify(symbols, supplied)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(points):
        values = [PARAMETERS[str(s)] * rng.uniform(0.5, 1.5) if str(s) in PARAMETERS else rng.uniform(-3, 3)
                  for s in symbols]
        worst = max(worst, abs(residual(*values)) / max(1.0, abs(scale(*values))))
    return worst


def timed(action) -> tuple[float, float, object]:
    cpu, wall = time.process_time(), time.perf_counter()
    result = action()
    return time.process_time() - cpu, time.perf_counter() - wall, result


def stage_times(path: Path) -> list[dict[str, list[float]]]:
    """(CPU, wall) seconds of reading, analysing and reporting the plant file, REPEATS times in this process."""
    runs = []
    for _ in range(REPEATS):
        read_cpu, read_wall, plant = timed(lambda: load_plant(path))
        analyze_cpu, analyze_wall, analysis = timed(lambda: analyze(plant))
        report_cpu, report_wall, _ = timed(lambda: (analysis.to_json(), mimo_analysis_text(analysis)))
        assert analysis.well_defined, analysis.reason
        runs.append({"read": [read_cpu, read_wall], "analyze": [analyze_cpu, analyze_wall],
                     "report": [report_cpu, report_wall]})
    return runs


def fresh_process_times(path: Path) -> list[dict[str, list[float]]]:
    """stage_times in a new Python process: its first run starts with SymPy's cache empty, as `iol-gen analyze` does."""
    result = subprocess.run([sys.executable, __file__, "--stage-times", str(path)], capture_output=True, text=True,
                            check=True, cwd=ROOT)
    return json.loads(result.stdout)


def command_seconds(path: Path) -> float:
    """Wall seconds of `iol-gen analyze FILE` (a new process: imports, reading, analysis, the printed report)."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "toolchain.cli", "analyze", str(path)], capture_output=True, check=True,
                   cwd=ROOT)
    return time.perf_counter() - start


def load_average() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "unknown"


def _row(name: str, run: dict[str, list[float]]) -> str:
    cpu = {stage: run[stage][0] for stage in run}
    wall = sum(run[stage][1] for stage in run)
    return (f"| {name} | {cpu['read']:.3f} | {cpu['analyze']:.3f} | {run['analyze'][1]:.3f} | {cpu['report']:.3f} | "
            f"{sum(cpu.values()):.3f} | {wall:.3f} |")


def three_link_section() -> list[str]:
    difference = check_against_the_two_link_file()
    if difference > 1e-9:
        raise RuntimeError(f"the derived two-link arm differs from {TWO_LINK_FILE.name} by {difference:.3g}")
    balance = energy_residual()
    if balance > 1e-9:
        raise RuntimeError(f"the three-link arm's energy balance is off by {balance:.3g}")
    three = arm_plant(3)
    size = sum(len(e) for e in three["f"]) + sum(len(e) for c in three["g"].values() for e in c)
    load_before = load_average()
    with tempfile.TemporaryDirectory(prefix="three-link-") as tmp:
        three_file = Path(tmp) / "three_link_arm.yaml"
        three_file.write_text(yaml.safe_dump(three, sort_keys=False, width=1 << 20))
        files = {"three-link arm": three_file, "two-link arm": TWO_LINK_FILE}
        runs = {name: fresh_process_times(path) for name, path in files.items()}
        commands = {name: min(command_seconds(path) for _ in range(REPEATS)) for name, path in files.items()}
        file_size = three_file.stat().st_size
    load_after = load_average()
    rows = ["## MIMO analysis: a planar three-link arm (6 states, 3 torques)", "",
            "`benchmarks/three_link_arm.py`: the arm in a vertical plane derived from its Lagrangian with SymPy "
            "(M(q), Christoffel symbols, gravity, viscous friction), q'' = M^-1 (tau - C q' - G - F q') with "
            f"M^-1 = adj(M) / det(M) written out (a {file_size / 1000:.0f} kB plant file, {size / 1000:.1f} k "
            "characters of f and g); links 1 and 2 as in plants/two_link_arm.yaml, link 3 a 0.20 m, 0.5 kg bar, "
            "b3 = 0.03 N m s/rad. The same derivation with two links equals plants/two_link_arm.yaml to "
            f"{difference:.1e} (relative, 20 random states and parameters); the three-link arm's energy balance "
            f"dE/dt = dq . tau - sum b_i dq_i^2 holds to {balance:.1e}. Per plant, in a new Python process: "
            "reading the file (load_plant), toolchain.analyze, and the report (to_json and the whiteboard text); "
            f"cold: the process's first run (SymPy's cache empty), warm: the best of the next {REPEATS - 1}. "
            f"CPU = time.process_time. `iol-gen analyze FILE`: the command's wall time, imports included, best of "
            f"{REPEATS}. Load average {load_before} before and {load_after} after (2 cores). "
            f"Target: under {TARGET_SECONDS:.0f} s.", "",
            "| plant, run | read CPU [s] | analyze CPU [s] | analyze wall [s] | report CPU [s] | total CPU [s] | "
            "total wall [s] |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, plant_runs in runs.items():
        rows.append(_row(f"{name}, cold", plant_runs[0]))
        best = min(plant_runs[1:], key=lambda run: sum(stage[1] for stage in run.values()))
        rows.append(_row(f"{name}, warm", best))
    for row in rows[-4:]:
        print(row, flush=True)
    cold = {name: plant_runs[0] for name, plant_runs in runs.items()}
    ratio = lambda stage: cold["three-link arm"][stage][1] / cold["two-link arm"][stage][1]
    total = {name: sum(stage[1] for stage in run.values()) for name, run in cold.items()}
    verdict = "meets" if commands["three-link arm"] < TARGET_SECONDS else "misses"
    rows += ["", "| plant | `iol-gen analyze FILE` wall [s] |", "|---|---:|",
             *(f"| {name} | {seconds:.2f} |" for name, seconds in commands.items()), "",
             f"Three-link against two-link (cold, wall): analyze {ratio('analyze'):.1f} times, read + analyze + "
             f"report {total['three-link arm'] / total['two-link arm']:.1f} times; the command "
             f"{commands['three-link arm'] / commands['two-link arm']:.1f} times. `iol-gen analyze` on the three-link "
             f"arm takes {commands['three-link arm']:.2f} s: {verdict} the target of {TARGET_SECONDS:.0f} s.", ""]
    return rows


if __name__ == "__main__":
    if sys.argv[1:2] == ["--stage-times"]:
        print(json.dumps(stage_times(Path(sys.argv[2]))))
    else:
        for line in three_link_section():
            print(line)
