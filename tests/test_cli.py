"""The command line: exit codes, one-line errors without tracebacks, the contract's JSON."""
from __future__ import annotations

import json
import subprocess
import sys

from toolchain.analysis import analyze
from toolchain.cli import main
from toolchain.analysis_report import analysis_text
from toolchain.spec import load_plant

from conftest import MINIMAL, PLANTS, ROOT


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toolchain.cli", *args], capture_output=True, text=True, cwd=ROOT)


def test_analyze_json_has_contract_keys():
    result = run("analyze", str(PLANTS / "third_order.yaml"), "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    for key in ("name", "relative_degree", "well_defined", "output_derivatives", "a", "b",
                "internal_coordinates", "jacobian_det", "zero_dynamics"):
        assert key in out
    assert set(out["zero_dynamics"]) >= {"equations", "eigenvalues", "classification"}


def test_not_well_defined_is_exit_0(capsys):
    assert main(["analyze", str(PLANTS / "ball_and_beam.yaml"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["well_defined"] is False


def test_human_output_is_the_reports_text(capsys):
    """What the equations say is tested in test_report.py; the command prints exactly them."""
    assert main(["analyze", str(PLANTS / "third_order.yaml")]) == 0
    assert capsys.readouterr().out == analysis_text(analyze(load_plant(PLANTS / "third_order.yaml")))


def test_bad_file_one_line_no_traceback(plant_file):
    path = plant_file(MINIMAL.replace("f: [x2, -x1]", "f: [x2, x1.real]"))
    result = run("analyze", str(path))
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert f"{path}:5: f[1]: attribute access" in lines[0]
    assert "Traceback" not in result.stderr


def test_missing_file():
    result = run("analyze", "no/such/plant.yaml")
    assert result.returncode == 2 and "cannot read" in result.stderr and "Traceback" not in result.stderr


def test_bare_plant_path_runs_main_job(tmp_path):
    plant = tmp_path / "third_order.yaml"
    plant.write_text((PLANTS / "third_order.yaml").read_text())
    # the paper's design fails the exact discrete-loop check: the main job stops and says why
    result = subprocess.run([sys.executable, "-m", "toolchain.cli", str(plant)], capture_output=True, text=True,
                            cwd=tmp_path)
    assert result.returncode == 2
    assert "Relative degree r = 2" in result.stdout
    assert "stable" in result.stderr and "b_hat" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "generated").exists()
    forced = subprocess.run([sys.executable, "-m", "toolchain.cli", str(plant), "--force"], capture_output=True,
                            text=True, cwd=tmp_path)
    assert forced.returncode == 0, forced.stderr
    assert "FAILED" in forced.stdout and "generated anyway" in forced.stdout
    assert sorted(p.name for p in (tmp_path / "generated" / "third_order").iterdir()) == [
        ".iol-gen-manifest", "summary.json", "third_order.c", "third_order.h", "third_order.py"]


def test_generate_writes_elsewhere_and_json(tmp_path):
    result = run("generate", str(PLANTS / "third_order.yaml"), "-o", str(tmp_path / "out"), "--force", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["relative_degree"] == 2 and summary["checks"]["passed"] is False
    assert (tmp_path / "out" / "third_order.c").is_file()


def test_failed_generation_leaves_previous_output(tmp_path):
    out = tmp_path / "out"
    assert run("generate", str(PLANTS / "third_order.yaml"), "-o", str(out), "--force").returncode == 0
    before = {p.name: p.read_text() for p in out.iterdir()}
    bad = tmp_path / "bad.yaml"
    bad.write_text((PLANTS / "third_order.yaml").read_text().replace("alpha: 0.8", "alpha: 1.5"))
    result = run("generate", str(bad), "-o", str(out), "--force")
    assert result.returncode == 2 and "design.tdo.alpha" in result.stderr
    assert {p.name: p.read_text() for p in out.iterdir()} == before


def test_help_teaches():
    result = run("--help")
    assert result.returncode == 0
    assert "examples:" in result.stdout and "exit codes" in result.stdout
    assert "analyze" in run("analyze", "--help").stdout


def test_limits_are_options(plant_file):
    path = plant_file(MINIMAL.replace("f: [x2, -x1]", "f: [x2, x1**100]"))
    assert run("analyze", str(path)).returncode == 2
    assert run("analyze", str(path), "--max-exponent", "200").returncode == 0
