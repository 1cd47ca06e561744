"""`iol-gen simulate`: the contract's JSON, divergence as a result, model mismatch, outputs, errors."""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys

import pytest

from toolchain import cli
from toolchain.cli import main
from toolchain.simulation import CONTRACT_KEYS

from conftest import PLANTS, ROOT

PAPER = str(PLANTS / "third_order.yaml")
needs_gcc = pytest.mark.skipif((shutil.which("gcc") or shutil.which("cc")) is None, reason="no C compiler")
# The paper's plant with the input gain as a parameter c: g = [0, -c, c], b = c (1 + 3 x2^2).
WITH_GAIN = (PLANTS / "third_order.yaml").read_text().replace(
    "g: [0, -1, 1]", "parameters: {c: C}\ng: [0, -c, c]").replace("duration: 10", "duration: 2")


def simulate_json(capsys, *args: str) -> dict:
    assert main(["simulate", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_has_the_contract_keys(capsys):
    out = simulate_json(capsys, PAPER, "--duration", "1")
    assert list(out)[:len(CONTRACT_KEYS)] == list(CONTRACT_KEYS)
    assert out["controller"] == "tdo" and out["implementation"] == "reference"
    assert out["diverged"] is False and out["samples"] == 1000 and out["checks_passed"] is False
    assert out["noise_amplitude"] == 0.0 and out["plant_parameters"] == {}


def test_divergence_is_a_result_not_an_error(capsys):
    """ERRATA.md: uniform noise of amplitude 0.1 makes the paper's loop diverge."""
    out = simulate_json(capsys, PAPER, "--noise", "0.1")
    assert out["diverged"] is True and out["samples"] < 10_000 and out["noise_amplitude"] == 0.1
    assert main(["simulate", PAPER, "--noise", "0.1"]) == 0
    assert "DIVERGED at t = " in capsys.readouterr().out


@pytest.mark.parametrize("controller", ["numdiff", "tdo"])
def test_plant_param_changes_the_simulated_plant_only(plant_file, capsys, controller):
    """--plant-param c=1.3 on a file with c = 1 simulates what a file with c = 1.3 simulates: the
    controller's numbers come from the design block, which c does not enter. And it is not the
    nominal run."""
    nominal = plant_file(WITH_GAIN.replace("C}", "1}"), "nominal.yaml")
    heavier = plant_file(WITH_GAIN.replace("C}", "1.3}"), "heavier.yaml")
    mismatched = simulate_json(capsys, str(nominal), "--controller", controller, "--plant-param", "c=1.3")
    assert mismatched.pop("plant_parameters") == {"c": 1.3}
    direct = simulate_json(capsys, str(heavier), "--controller", controller)
    direct.pop("plant_parameters")
    mismatched.pop("checks_passed"), direct.pop("checks_passed")     # the checks use the nominal b(x)
    assert mismatched == direct
    assert simulate_json(capsys, str(nominal), "--controller", controller)["tracking_rms"] != direct["tracking_rms"]


def test_unknown_plant_param_is_a_located_one_line_error(plant_file):
    text = WITH_GAIN.replace("C}", "1}")
    line = text.splitlines().index("parameters: {c: 1}") + 1
    path = plant_file(text)
    result = subprocess.run([sys.executable, "-m", "toolchain.cli", "simulate", str(path), "--plant-param", "mass=2"],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert f"{path}:{line}: parameters: cannot override unknown parameter 'mass' (parameters: c)" in lines[0]


@pytest.mark.parametrize("argument", ["mass", "=2", "c=heavy"])
def test_malformed_plant_param_is_a_usage_error(capsys, argument):
    with pytest.raises(SystemExit) as info:
        main(["simulate", PAPER, "--plant-param", argument])
    assert info.value.code == 2 and "NAME=VALUE" in capsys.readouterr().err


def test_csv_and_plot_replace_files_atomically(tmp_path, capsys):
    table, figure = tmp_path / "run.csv", tmp_path / "run.png"
    table.write_text("old contents\n")
    assert main(["simulate", PAPER, "--duration", "0.5", "--csv", str(table), "--plot", str(figure)]) == 0
    assert f"wrote {table}" in capsys.readouterr().out
    with open(table) as handle:
        rows = list(csv.reader(handle))
    assert rows[0][:6] == ["t", "r", "y", "y_measured", "y_m", "u"] and len(rows) == 1 + 500
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.csv", "run.png"]     # no temporary left over


def test_an_unwritable_output_is_a_located_error(tmp_path, capsys):
    target = tmp_path / "no" / "such" / "folder" / "run.csv"
    assert main(["simulate", PAPER, "--duration", "0.1", "--csv", str(target)]) == 2
    assert "--csv: cannot write" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


@needs_gcc
@pytest.mark.parametrize("implementation", ["c", "python"])
def test_generated_code_in_the_loop_matches_the_reference(capsys, implementation):
    reference = simulate_json(capsys, PAPER, "--duration", "2")
    generated = simulate_json(capsys, PAPER, "--duration", "2", "--implementation", implementation)
    assert generated.pop("implementation") == implementation
    reference.pop("implementation")
    for key in ("tracking_rms", "tracking_max", "final_output", "max_abs_input"):
        assert generated[key] == pytest.approx(reference[key], rel=1e-9, abs=1e-12)


def test_implementation_applies_to_tdo_only(capsys):
    assert main(["simulate", PAPER, "--controller", "pid", "--implementation", "c"]) == 2
    assert "--implementation: " in capsys.readouterr().err


def test_progress_goes_to_stderr_and_json_stays_clean(capsys, monkeypatch):
    monkeypatch.setattr(cli, "PROGRESS_AFTER_SECONDS", 0.0)
    out = simulate_json(capsys, PAPER, "--duration", "0.2")      # simulate_json parses all of stdout
    assert out["samples"] == 200
    monkeypatch.setattr(cli, "PROGRESS_AFTER_SECONDS", 0.0)
    assert main(["simulate", PAPER, "--duration", "0.2", "--json"]) == 0
    captured = capsys.readouterr()
    json.loads(captured.out)
    progress = [line for line in captured.err.splitlines() if "simulating third_order" in line]
    assert len(progress) >= 10 and progress[-1].startswith("iol-gen: simulating third_order: 100%")


def test_pid_needs_its_gains(capsys):
    assert main(["simulate", PAPER, "--controller", "pid"]) == 2
    assert "design.pid" in capsys.readouterr().err


@pytest.mark.parametrize("plant", ["third_order", "two_link_arm"])
def test_a_plant_without_a_simulation_block_is_a_located_error(plant, tmp_path, capsys):
    """simulate of a file without the block: one line at `simulation`, exit 2 (it was an AttributeError, exit 3)."""
    path = tmp_path / f"{plant}.yaml"
    path.write_text((PLANTS / f"{plant}.yaml").read_text().split("\nsimulation:")[0] + "\n")
    assert main(["simulate", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == (f"iol-gen: error: {path}:1: simulation: simulating needs the "
                                                   f"simulation block (duration, ...)\n")
