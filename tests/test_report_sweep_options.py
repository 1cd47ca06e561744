"""iol-gen report's sweep (--sweep-runs, --sweep-param): its bound said "raise it with --max-sweep-steps", an
option report did not have, and its errors named sweep's --runs and --param (docs/cli.md)."""
from __future__ import annotations

import json

import pytest

import toolchain
from toolchain.api import EXAMPLE_PLANT, report
from toolchain.cli import main
from toolchain.design_report import SweepRequest, report_command
from toolchain.errors import PlantError
from toolchain.simulation import MAX_STEPS
from toolchain.sweeps import ParameterRange

SHORT = {**EXAMPLE_PLANT, "simulation": {**EXAMPLE_PLANT["simulation"], "duration": 0.5}}   # 500 samples x 10


@pytest.fixture
def spring_file(tmp_path):
    path = tmp_path / "spring.yaml"
    path.write_text(json.dumps(SHORT))
    return path


def test_report_has_the_sweeps_bound_and_names_its_own_options(spring_file, tmp_path, capsys):
    out = str(tmp_path / "r.html")
    assert main(["report", str(spring_file), "-o", out, "--sweep-runs", "1000", "--max-sweep-steps", "1000"]) == 2
    assert capsys.readouterr().err == (f"iol-gen: error: {spring_file}: --sweep-runs: 1000 runs of 500 samples x 10 "
                                       "RK4 substeps are 5e+06 integration steps, more than the bound of 1000 for a "
                                       "sweep (raise it with --max-sweep-steps)\n")
    assert main(["report", str(spring_file), "-o", out, "--sweep-runs", "4", "--sweep-param", "q=1:2"]) == 2
    assert capsys.readouterr().err == (f"iol-gen: error: {spring_file}: --sweep-param: unknown parameter 'q' (the "
                                       "simulated plant's parameters: m, k)\n")
    assert not (tmp_path / "r.html").exists()


def test_the_api_passes_the_bound_and_the_report_command_names_it():
    with pytest.raises(PlantError, match="more than the bound of 1000 for a sweep") as failure:
        report(toolchain.plant_from_dict(SHORT), sweep_runs=1000, max_sweep_steps=1000)
    assert failure.value.key == "--runs"                                      # the API's; the CLI names its own
    plant = toolchain.plant_from_dict(SHORT)
    sweep = SweepRequest(8, (ParameterRange("m", 1.0, 3.0),), max_steps=1000)
    assert report_command(plant, "r.html", sweep, MAX_STEPS).endswith("--sweep-seed 0 --max-sweep-steps 1000")
    assert "--max-sweep-steps" not in report_command(plant, "r.html", SweepRequest(8, ()), MAX_STEPS)
