"""The Python API (toolchain, toolchain.api): the flat names, plants from mappings, keyword
overrides, results equal to what the commands print, threads, and the examples of its docs."""
from __future__ import annotations

import copy
import dataclasses
import doctest
import importlib
import json
import pkgutil
import shutil
import subprocess
import sys
import threading
import tomllib
import warnings

import numpy as np
import pytest
import yaml

import toolchain
import toolchain.api
from toolchain.api import EXAMPLE_PLANT, KEYWORDS
from toolchain.cli import main
from toolchain.spec import design_block, parse_plant, simulation_block, with_blocks

from conftest import PLANTS, ROOT

needs_cc = pytest.mark.skipif((shutil.which("gcc") or shutil.which("cc")) is None, reason="no C compiler")
PAPER = PLANTS / "third_order.yaml"


def example(**changes) -> dict:
    """EXAMPLE_PLANT with keys changed: ("design", "tdc", "b_hat")=2.0 as design__tdc__b_hat=2.0;
    None removes the key."""
    data = copy.deepcopy(EXAMPLE_PLANT)
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = data
        for parent in parents:
            node = node.setdefault(parent, {})
        if value is None:
            node.pop(leaf)
        else:
            node[leaf] = value
    return data


def from_yaml(data: dict, file: str = "<plant>"):
    """The plant as a file holding `data` is read: the independent way to build the expected plant."""
    return parse_plant(yaml.safe_dump(data, sort_keys=False), file)


def cli_json(capsys, *args: str) -> dict:
    assert main([*args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# ---------------------------------------------------------------- the flat names

def test_every_public_name_exists_and_is_documented():
    assert len(set(toolchain.__all__)) == len(toolchain.__all__)
    for name in toolchain.__all__:
        value = getattr(toolchain, name)
        if name != "__version__":
            assert (value.__doc__ or "").strip(), f"toolchain.{name} has no docstring"
    for name in ("load_plant", "plant_from_dict", "analyze", "generate", "simulate", "verify", "PlantError"):
        assert name in toolchain.__all__
    assert issubclass(toolchain.OutputError, toolchain.PlantError)


def test_version_is_the_project_version():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert toolchain.__version__ == project["version"]


@needs_cc                                       # the verify example compiles the generated C
def test_docstring_examples():
    for module in (toolchain, toolchain.api):
        failures, tried = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert tried > 0 and failures == 0, f"{failures} of {tried} examples of {module.__name__} fail"
    assert doctest.testmod(toolchain.api).attempted >= 20


@needs_cc
def test_the_examples_of_docs_api_md(monkeypatch):
    monkeypatch.chdir(ROOT)                     # the page loads plants/third_order.yaml, as a user in the repository
    result = doctest.testfile(str(ROOT / "docs" / "api.md"), module_relative=False, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 15 and result.failed == 0


@needs_cc
def test_the_examples_of_docs_mimo_md(monkeypatch):
    """The MIMO guide's API example on the two-link arm: analyze, generate, simulate with the C, verify."""
    monkeypatch.chdir(ROOT)
    result = doctest.testfile(str(ROOT / "docs" / "mimo.md"), module_relative=False, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 10 and result.failed == 0


# ---------------------------------------------------------------- plants from mappings

def test_plant_from_dict_is_the_plant_its_yaml_gives():
    assert toolchain.plant_from_dict(EXAMPLE_PLANT) == from_yaml(EXAMPLE_PLANT)
    paper = yaml.safe_load(PAPER.read_text())
    assert toolchain.plant_from_dict(paper, str(PAPER)) == toolchain.load_plant(PAPER)


def test_plant_from_dict_takes_tuples_numpy_numbers_and_complex_poles():
    data = example(states=("p", "v"), parameters={"m": np.float64(2.0), "k": np.int64(1)},
                   design__tdo__poles=[complex(-100, 10), complex(-100, -10)])
    plant = toolchain.plant_from_dict(data)
    assert plant == from_yaml(example(design__tdo__poles=["-100+10j", "-100-10j"]))
    assert plant.design.tdo.poles == (complex(-100, 10), complex(-100, -10))


@pytest.mark.parametrize("change, key, message", [
    ({"f": ["v"]}, "f", "must have 2 entries (one per state), got 1"),
    ({"name": "Spring"}, "name", "must match"),
    ({"states": ["p", "p"]}, "states[1]", "duplicate name 'p'"),
    ({"design__tdc__bhat": 1}, "design.tdc.bhat", "unknown key 'bhat' (did you mean 'b_hat'?)"),
    ({"design__tdc__delay": "soon"}, "design.tdc.delay", "must be a number, got 'soon'"),
    ({"h": ["p + u"]}, "h[0]", "the input 'u' may not appear in h"),
])
def test_plant_from_dict_errors_are_the_files_without_a_line(change, key, message):
    data = example(**change)
    with pytest.raises(toolchain.PlantError) as from_dict:
        toolchain.plant_from_dict(data, "spring.py")
    with pytest.raises(toolchain.PlantError) as from_file:
        from_yaml(data, "spring.yaml")
    assert from_dict.value.key == from_file.value.key == key
    assert from_dict.value.message == from_file.value.message and message in from_dict.value.message
    assert from_dict.value.line is None and from_file.value.line is not None
    assert from_dict.value.file == "spring.py"


@pytest.mark.parametrize("data, key, message", [
    ({**EXAMPLE_PLANT, "parameters": {1: 2.0}}, "parameters", "mapping keys must be names (text), got a int"),
    ({**EXAMPLE_PLANT, "g": {0, 1}}, "g", "must be text, a number, a list or a mapping, got a set"),
    ({**EXAMPLE_PLANT, "parameters": {"m": 10 ** 5000}}, "parameters.m", "more than 4000 digits"),
    ([EXAMPLE_PLANT], "", "a plant file is a mapping"),
])
def test_what_only_a_mapping_can_hold_is_refused_at_its_key(data, key, message):
    with pytest.raises(toolchain.PlantError) as info:
        toolchain.plant_from_dict(data)
    assert info.value.key == key and message in info.value.message and info.value.line is None


def test_a_mapping_that_holds_itself_is_refused():
    data = example()
    data["design"]["pid"] = data["design"]
    with pytest.raises(toolchain.PlantError, match="nested more than 50 levels"):
        toolchain.plant_from_dict(data)


# ---------------------------------------------------------------- keyword overrides

RICH_DESIGN = {"sample_time": 0.002, "reference_model": {"poles": ["-2+1j", "-2-1j"], "gain": 4.5},
               "tdc": {"b_hat": 1.5, "delay": 0.01}, "tdo": {"gains": [-200, -9000], "alpha": 0.7, "delay": 0.004},
               "input_limits": [-30, 40], "precision": "float", "check_region": {"p": [-2, 2], "v": [-1, 3]},
               "numdiff": {"cutoff": 50}, "pid": {"kp": 3, "ki": 0.5, "kd": 0.1, "cutoff": 200}}
RICH_SIMULATION = {"duration": 3, "initial_state": {"v": 0.5}, "reference": {"kind": "step", "value": -2},
                   "noise": {"kind": "gaussian", "amplitude": 0.01, "seed": 9}, "integrator": "rk4", "substeps": 4}


@pytest.mark.parametrize("plant", [toolchain.plant_from_dict(example(design=RICH_DESIGN, simulation=RICH_SIMULATION)),
                                   *(toolchain.load_plant(path) for path in sorted(PLANTS.glob("*.yaml")))],
                         ids=lambda plant: plant.name)
def test_blocks_read_back_to_the_same_plant(plant):
    """design_block and simulation_block are what with_values edits: reading them back changes nothing."""
    design = None if plant.design is None else design_block(plant.design)
    simulation = None if plant.simulation is None else simulation_block(plant.simulation)
    assert with_blocks(plant, design, simulation) == plant
    assert yaml.safe_load(yaml.safe_dump({"design": design, "simulation": simulation})) == \
        {"design": design, "simulation": simulation}          # plain YAML values (what tune writes)


# keyword, value, the key path in the plant file (written out here, not taken from the API's table)
OVERRIDES = [
    ("sample_time", 0.002, "design__sample_time"),
    ("reference_model_gain", 25.0, "design__reference_model__gain"),
    ("tdc_b_hat", 2.0, "design__tdc__b_hat"),
    ("tdc_delay", 0.02, "design__tdc__delay"),
    ("tdo_alpha", 0.9, "design__tdo__alpha"),
    ("tdo_delay", 0.002, "design__tdo__delay"),
    ("input_limits", [-50, 50], "design__input_limits"),
    ("precision", "float", "design__precision"),
    ("check_region", {"p": [-2, 2]}, "design__check_region"),
    ("numdiff_cutoff", 30.0, "design__numdiff__cutoff"),
    ("pid_kp", 4.0, "design__pid__kp"),
    ("duration", 0.5, "simulation__duration"),
    ("initial_state", {"p": 0.2}, "simulation__initial_state"),
    ("reference_value", 2.0, "simulation__reference__value"),
    ("noise_kind", "gaussian", "simulation__noise__kind"),
    ("noise_amplitude", 0.01, "simulation__noise__amplitude"),
    ("noise_seed", 3, "simulation__noise__seed"),
    ("integrator", "rk4", "simulation__integrator"),
    ("substeps", 3, "simulation__substeps"),
]


@pytest.mark.parametrize("keyword, value, path", OVERRIDES, ids=[o[0] for o in OVERRIDES])
def test_a_keyword_sets_its_key_of_the_plant_file(keyword, value, path):
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    assert toolchain.with_values(plant, **{keyword: value}) == from_yaml(example(**{path: value}))


def test_the_keywords_are_every_design_and_simulation_key_but_the_simulated_plant():
    """Each keyword is a key of the blocks, and every leaf of a full design and simulation block has one."""
    def leaves(block: dict, prefix: str = "") -> set[str]:
        out = set()
        for key, value in block.items():
            path = f"{prefix}{key}"
            if isinstance(value, dict) and key not in ("check_region", "initial_state"):
                out |= leaves(value, f"{path}.")
            else:
                out.add(path)
        return out
    plant = toolchain.plant_from_dict(example(design=RICH_DESIGN, simulation=RICH_SIMULATION))
    keys = {("design", p) for p in leaves(design_block(plant.design))}
    keys |= {("design", "reference_model.coefficients"), ("design", "tdo.poles")}   # RICH_DESIGN has the others
    keys |= {("simulation", p) for p in leaves(simulation_block(plant.simulation))}
    assert set(KEYWORDS.values()) == keys
    assert all(keyword == path.replace(".", "_") for keyword, (_, path) in KEYWORDS.items())


def test_poles_replace_gains_and_none_removes_a_key():
    plant = toolchain.plant_from_dict(example(design__tdo__poles=None, design__tdo__gains=[-200, -10000],
                                              design__input_limits=[-9, 9]))
    changed = toolchain.with_values(plant, tdo_poles=[-100, -120], input_limits=None)
    assert changed == toolchain.plant_from_dict(EXAMPLE_PLANT)
    both = dict(tdo_poles=[-100, -120], tdo_gains=[-200, -10000])
    with pytest.raises(toolchain.PlantError, match="exactly one") as info:
        toolchain.with_values(plant, **both)
    assert info.value.key == "design.tdo"
    assert toolchain.with_values(plant) is plant


def test_an_unknown_keyword_lists_the_known_ones():
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    for call in (lambda: toolchain.with_values(plant, b_hat=2.0), lambda: toolchain.generate(plant, b_hat=2.0),
                 lambda: toolchain.simulate(plant, controler="pid")):
        with pytest.raises(TypeError) as info:
            call()
        assert "unknown keyword" in str(info.value) and "tdc_b_hat, tdc_delay" in str(info.value)
    with pytest.raises(TypeError, match="did you mean 'tdc_b_hat'"):
        toolchain.with_values(plant, tdc_bhat=2.0)


def test_a_changed_value_is_checked_and_located_without_the_files_line():
    plant = toolchain.load_plant(PAPER)
    with pytest.raises(toolchain.PlantError) as info:
        toolchain.generate(plant, force=True, tdo_alpha=1.5)
    assert (info.value.file, info.value.key, info.value.line) == (str(PAPER), "design.tdo.alpha", None)
    assert "0 < alpha <= 1" in info.value.message
    with pytest.raises(toolchain.PlantError) as info:
        toolchain.with_values(plant, noise_amplitude=-1)
    assert (info.value.key, info.value.line) == ("simulation.noise.amplitude", None)
    # the keys not changed keep their lines
    changed = toolchain.with_values(plant, tdo_alpha=0.5)
    assert changed.error("design.tdc.b_hat", "x").line == plant.error("design.tdc.b_hat", "x").line is not None
    assert changed.sha256 is None and plant.sha256 is not None


ARM = PLANTS / "two_link_arm.yaml"
ARM_ONE_TDO = "  tdo:\n    poles: [-400, -400]\n    alpha: 0.5\n    delay: 0.005\n"


def arm_with_tdo(blocks: str):
    """The two-link arm's file with its tdo block replaced by `blocks` (YAML under `  tdo:`), read as a file."""
    text = ARM.read_text()
    assert text.count(ARM_ONE_TDO) == 1
    return parse_plant(text.replace(ARM_ONE_TDO, "  tdo:\n" + blocks), str(ARM))


def test_a_per_output_block_takes_one_value_per_output():
    per_output = ("    - {poles: [-400, -400], alpha: 0.5, delay: 0.005}\n"
                  "    - {poles: [-300, -300], alpha: 0.6, delay: 0.005}\n")
    plant = arm_with_tdo(per_output)
    with pytest.raises(toolchain.PlantError) as info:
        toolchain.with_values(plant, tdo_alpha=0.4)
    tdo_line = ARM.read_text().splitlines().index("  tdo:") + 1
    assert (info.value.key, info.value.line) == ("design.tdo", tdo_line)
    assert "one block per output" in info.value.message and "tdo_alpha=[0.4, 0.4]" in info.value.message
    with pytest.raises(toolchain.PlantError, match="a list of 2 values") as info:
        toolchain.with_values(plant, tdo_alpha=[0.4, 0.5, 0.6])
    assert info.value.key == "design.tdo"
    # a list sets each output's block: the plant the file with those numbers gives
    changed = toolchain.with_values(plant, tdo_alpha=[0.4, 0.7], tdo_gains=[[-800, -160000], [-600, -90000]])
    assert changed == arm_with_tdo("    - {gains: [-800, -160000], alpha: 0.4, delay: 0.005}\n"
                                   "    - {gains: [-600, -90000], alpha: 0.7, delay: 0.005}\n")
    # None removes the key from every output's block (then each block misses it)
    with pytest.raises(toolchain.PlantError, match="alpha") as info:
        toolchain.with_values(plant, tdo_alpha=None)
    assert info.value.key.startswith("design.tdo")
    # the arm's own file shares one block: one value sets it for both outputs
    shared = toolchain.with_values(toolchain.load_plant(ARM), tdo_alpha=0.4)
    assert shared == arm_with_tdo("    poles: [-400, -400]\n    alpha: 0.4\n    delay: 0.005\n")


def test_a_plant_without_the_block_has_no_value_to_change():
    plant = toolchain.load_plant(PLANTS / "cart_pole.yaml")
    with pytest.raises(toolchain.PlantError, match="no design block") as info:
        toolchain.with_values(plant, tdc_b_hat=2.0)
    assert info.value.key == "design"
    with pytest.raises(toolchain.PlantError, match="no simulation block"):
        toolchain.simulate(plant, duration=1.0)


# ---------------------------------------------------------------- results: what the commands print

def test_analysis_to_json_is_analyze_json(capsys):
    assert toolchain.analyze(toolchain.load_plant(PAPER)).to_json() == cli_json(capsys, "analyze", str(PAPER))


def test_generation_writes_what_generate_writes(tmp_path, capsys):
    generation = toolchain.generate(toolchain.load_plant(PAPER), force=True)
    assert generation.checks is generation.design.checks and not generation.checks.passed
    generation.write(tmp_path / "api")
    assert generation.to_json() == cli_json(capsys, "generate", str(PAPER), "-o", str(tmp_path / "cli"), "--force")
    written = {p.name: p.read_bytes() for p in (tmp_path / "api").iterdir()}
    assert written == {p.name: p.read_bytes() for p in (tmp_path / "cli").iterdir()}
    assert set(generation.files) <= set(written)
    assert json.loads(generation.files["summary.json"]) == generation.to_json()


def test_a_failing_design_needs_force():
    with pytest.raises(toolchain.PlantError, match="fails its checks") as info:
        toolchain.generate(toolchain.load_plant(PAPER))
    assert info.value.key == "design"


def test_simulation_to_json_is_simulate_json(plant_file, capsys):
    text = PAPER.read_text().replace("g: [0, -1, 1]", "parameters: {c: 1}\ng: [0, -c, c]")
    path = plant_file(text)
    result = toolchain.simulate(toolchain.load_plant(path), controller="numdiff", duration=0.5,
                                noise_amplitude=0.001, plant_parameters={"c": 1.2})
    assert result.to_json() == cli_json(capsys, "simulate", str(path), "--controller", "numdiff",
                                        "--duration", "0.5", "--noise", "0.001", "--plant-param", "c=1.2")
    assert result.samples == 500 and result.to_json()["plant_parameters"] == {"c": 1.2}
    assert isinstance(result, toolchain.Simulation) and result.plant.simulation.duration == 0.5


def test_simulate_with_keywords_is_simulating_the_changed_file(plant_file):
    changed = toolchain.simulate(toolchain.load_plant(PAPER), duration=0.3, tdc_b_hat=8.0, reference_value=0.5)
    text = PAPER.read_text().replace("duration: 10", "duration: 0.3").replace("b_hat: 4", "b_hat: 8.0") \
        .replace("value: 1.0", "value: 0.5")
    direct = toolchain.simulate(toolchain.load_plant(plant_file(text)))
    assert np.array_equal(changed.u, direct.u) and np.array_equal(changed.y, direct.y)
    assert changed.design == dataclasses.replace(direct.design, plant_file=str(PAPER)) and changed.design.b_hat == 8.0


def test_simulate_refuses_what_cannot_run():
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    with pytest.raises(toolchain.PlantError, match="unknown parameter 'mass'") as info:
        toolchain.simulate(plant, plant_parameters={"mass": 2.0})
    assert info.value.key == "parameters"
    with pytest.raises(ValueError, match="tdo controller"):
        toolchain.simulate(plant, controller="pid", implementation="c")
    with pytest.raises(ValueError, match="controller must be one of"):
        toolchain.simulate(plant, controller="lqr")


@needs_cc
def test_verification_to_json_is_verify_json(capsys):
    verification = toolchain.verify(toolchain.load_plant(PAPER), duration=0.5)
    assert verification.passed and verification.samples == 500
    out = verification.to_json()
    assert out["passed"] is True and out["samples"] == 500
    assert out.keys() == cli_json(capsys, "verify", str(PAPER)).keys()


def test_an_analysis_is_reused_only_for_its_own_plant():
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    analysis = toolchain.analyze(plant)
    assert toolchain.generate(plant, analysis=analysis, tdc_b_hat=1.0).analysis is analysis
    other = toolchain.plant_from_dict(example(parameters={"m": 3.0, "k": 1.0}))
    with pytest.raises(ValueError, match="another plant model"):
        toolchain.generate(other, analysis=analysis)


# ---------------------------------------------------------------- threads

def test_the_api_works_outside_the_main_thread():
    """Issue 11: analyze installed a SIGALRM handler and worked in the main thread only. In a thread the
    API gives what it gives in the main thread, with no warning (the time limit itself: test_analysis)."""
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)

    def work() -> tuple:
        return (toolchain.analyze(plant).to_json(), toolchain.generate(plant).files,
                toolchain.simulate(plant, duration=0.2).to_json())

    results, errors = [], []

    def run() -> None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                results.append(work())
        except BaseException as exc:            # handed back to the test's thread
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert errors == [] and results == [work()]


# ---------------------------------------------------------------- the example script

def test_the_example_script_designs_simulates_and_plots(tmp_path):
    figure = tmp_path / "run.png"
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "design_and_simulate.py"), str(figure)],
                            capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "fails its check" in result.stdout and "b_hat = 12: checks passed" in result.stdout
    assert "tdo: tracking rms" in result.stdout and "diverged" not in result.stdout
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    source = (ROOT / "examples" / "design_and_simulate.py").read_text()
    imports = {line.split()[1] for line in source.splitlines() if line.startswith(("import ", "from "))}
    assert imports == {"__future__", "sys", "pathlib", "toolchain"}      # the API only


def test_the_api_functions_keep_their_names_after_every_module_loads():
    """toolchain.simulate, .verify, .tune, .sweep and .report are the API's functions; no stage module takes one
    of their names, so loading every module of the package leaves them as they are."""
    for module in pkgutil.walk_packages(toolchain.__path__, "toolchain."):
        importlib.import_module(module.name)
    for name in ("simulate", "verify", "tune", "sweep", "report", "analyze", "generate"):
        assert getattr(toolchain, name) is getattr(toolchain.api, name), name
