"""The main job (toolchain.pipeline): the plant file, its analysis, the checked design, the generated
files and their summary, and writing them."""
from __future__ import annotations

import json

import pytest

from toolchain.analysis import analyze
from toolchain.design import checks_json
from toolchain.errors import PlantError
from toolchain.figures import rounded
from toolchain.lower import lower, operation_counts, state_bytes
from toolchain.pipeline import design_for, generate, load_and_analyze
from toolchain.spec import load_plant, parse_plant

from conftest import MINIMAL, PLANTS

PAPER = PLANTS / "third_order.yaml"
DESIGN = """\
design:
  sample_time: 0.001
  reference_model: {poles: [-4, -5]}
  tdc: {b_hat: 2, delay: 0.01}
  tdo: {poles: [-100, -120], alpha: 0.8, delay: 0.001}
"""


def test_load_and_analyze_is_load_then_analyze():
    plant, analysis = load_and_analyze(PAPER)
    assert plant == load_plant(PAPER) and analysis.plant is plant
    assert analysis.relative_degree == analyze(plant).relative_degree == 2


def test_no_relative_degree_no_controller():
    plant = parse_plant(MINIMAL.replace("g: [0, 1]", "g: [0, 0]") + DESIGN, "p.yaml")
    with pytest.raises(PlantError, match="the input never reaches the output") as info:
        design_for(plant, analyze(plant))
    assert info.value.key == "h" and info.value.line == 7


def test_no_design_block_no_controller():
    plant = parse_plant(MINIMAL, "p.yaml")
    with pytest.raises(PlantError, match="no design block") as info:
        design_for(plant, analyze(plant))
    assert info.value.key == "design"


def test_failed_checks_need_force_and_are_listed():
    plant, analysis = load_and_analyze(PAPER)
    forced = design_for(plant, analysis, force=True)
    assert forced.checks.failures                     # the paper's design fails the sampled-loop check
    with pytest.raises(PlantError) as info:
        design_for(plant, analysis)
    assert info.value.key == "design" and "--force generates it anyway" in info.value.message
    for failure in forced.checks.failures:
        assert f"\n  - {failure}" in info.value.message


def test_a_passing_design_needs_no_force():
    plant = parse_plant(MINIMAL + DESIGN, "p.yaml")        # x'' = u: b = 1, b/b_hat = 0.5
    design = design_for(plant, analyze(plant))
    assert design.checks.passed and design.b_hat == 2.0 and design.tdc_delay_samples == 10


def test_the_summary_describes_the_files():
    plant, analysis = load_and_analyze(PAPER)
    generation = generate(plant, analysis, force=True)
    summary = generation.summary
    name = plant.name
    assert sorted(generation.files) == sorted([f"{name}.h", f"{name}.c", f"{name}.py", "summary.json"])
    assert generation.files["summary.json"] == json.dumps(summary, indent=2, sort_keys=True) + "\n"
    assert summary["files"] == sorted(set(generation.files) - {"summary.json"})
    assert summary["name"] == name and summary["relative_degree"] == 2 and summary["precision"] == "double"
    spec = lower(generation.design)
    assert summary["operations_per_step"] == operation_counts(spec)
    assert summary["state_bytes"] == state_bytes(spec)
    assert summary["checks"] == rounded(checks_json(generation.design))     # the figures to FIGURE_DIGITS
    assert generation.checks is generation.design.checks and generation.to_json() == summary
    generation.to_json()["name"] = "changed"                # a copy: the generation stays as it was
    assert generation.summary["name"] == name


def test_write_replaces_the_folder_with_exactly_the_files(tmp_path):
    plant, analysis = load_and_analyze(PAPER)
    out = tmp_path / "out"
    generate(plant, analysis, force=True).write(out)
    other = parse_plant(MINIMAL + DESIGN, "p.yaml")
    second = generate(other, analyze(other))
    second.write(out)
    written = {p.name: p.read_text() for p in out.iterdir() if not p.name.startswith(".")}
    assert written == second.files
