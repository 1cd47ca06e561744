"""The reader of square MIMO plant files: what a valid file gives, and one located error for every bad input."""
from __future__ import annotations

import pytest
import sympy as sp

from toolchain.errors import PlantError
from toolchain.spec import (MimoDesignSpec, PidSpec, channel_simulation, design_block, load_plant, parse_plant,
                            simulation_block, with_blocks)

from conftest import MINIMAL

# Two decoupled double integrators, written as a user would (line numbers matter below).
MIMO = """\
name: twin
states: [q1, q2, w1, w2]
inputs: [u1, u2]
outputs: [y1, y2]
f: [w1, w2, -q1, -q2]
g: {u1: [0, 0, 1, 0], u2: [0, 0, 0.5, 2]}
h: [q1, q2]
design:
  sample_time: 0.001
  reference_model: {poles: [-10, -10]}
  tdc: {b_hat: [[1.0, 0.5], [0.0, 2.0]], delay: 0.001}
  tdo: {poles: [-100, -100], alpha: 0.5, delay: 0.002}
  input_limits: [[-5, 5], [-3, 4]]
simulation:
  duration: 1.0
  reference: {kind: step, value: [0.5, -0.3], time: [0.0, 0.25]}
"""


def error_of(text: str) -> PlantError:
    with pytest.raises(PlantError) as info:
        parse_plant(text, "p.yaml")
    return info.value


def line(text: str, fragment: str) -> int:
    """The line of `text` that holds `fragment` (1-based), so that a case names its line by content."""
    return next(i for i, row in enumerate(text.splitlines(), start=1) if fragment in row)


def test_a_mimo_file_reads_into_columns_and_a_mimo_design():
    plant = parse_plant(MIMO, "p.yaml")
    q1, q2, w1, w2 = plant.states
    assert plant.is_mimo and plant.g == ()
    assert plant.g_columns == ((0, 0, 1, 0), (0, 0, sp.Rational(1, 2), 2))
    assert plant.h == (q1, q2) and plant.outputs == ("y1", "y2")
    design = plant.design
    assert isinstance(design, MimoDesignSpec)
    assert design.b_hat == ((1.0, 0.5), (0.0, 2.0)) and design.tdc_delay == 0.001
    assert design.input_limits == ((-5.0, 5.0), (-3.0, 4.0))
    assert len(design.channels) == 2 and design.channels[0] == design.channels[1]   # one block: every output
    assert design.channels[0].reference_model.poles == (-10, -10) and design.channels[0].tdo.alpha == 0.5
    assert plant.simulation.reference_value == (0.5, -0.3) and plant.simulation.reference_time == (0.0, 0.25)
    assert plant.simulation.reference_slope == (0.0, 0.0)


def test_a_siso_file_keeps_its_plant_spec():
    plant = parse_plant(MINIMAL, "p.yaml")
    assert not plant.is_mimo and plant.g_columns == (plant.g,) and plant.g == (0, 1)
    as_mapping = parse_plant(MINIMAL.replace("g: [0, 1]", "g: {u: [0, 1]}"), "p.yaml")
    assert as_mapping == plant


def test_per_output_lists_diagonal_b_hat_and_pid():
    text = (MIMO.replace("reference_model: {poles: [-10, -10]}",
                         "reference_model: [{poles: [-10, -10]}, {coefficients: [-4, -4], gain: 4}]")
            .replace("tdo: {poles: [-100, -100], alpha: 0.5, delay: 0.002}",
                     "tdo: [{poles: [-100, -100], alpha: 0.5, delay: 0.002}, {gains: [-50, -600], alpha: 0.1, delay: 0.001}]")
            .replace("b_hat: [[1.0, 0.5], [0.0, 2.0]]", "b_hat: [2, 3]")
            .replace("simulation:\n", "  pid: [{kp: 1}, {kp: 2, ki: 3}]\nsimulation:\n"))
    design = parse_plant(text, "p.yaml").design
    assert design.b_hat == ((2.0, 0.0), (0.0, 3.0))
    assert design.channels[1] != design.channels[0]
    assert design.channels[1].reference_model.coefficients == (-4.0, -4.0)
    assert design.channels[1].tdo.gains == (-50.0, -600.0) and design.channels[1].tdo.delay == 0.001
    assert design.pid == (PidSpec(1.0, 0.0, 0.0, 1000.0), PidSpec(2.0, 3.0, 0.0, 1000.0))
    one_pid = parse_plant(MIMO.replace("simulation:\n", "  pid: {kp: 7}\nsimulation:\n"), "p.yaml").design
    assert one_pid.pid == (PidSpec(7.0, 0.0, 0.0, 1000.0),) * 2


def test_reference_numbers_apply_to_every_output_or_one_each():
    sine = MIMO.replace("{kind: step, value: [0.5, -0.3], time: [0.0, 0.25]}",
                        "{kind: sine, amplitude: 0.2, frequency: [1, 2]}")
    simulation = parse_plant(sine, "p.yaml").simulation
    assert simulation.reference_amplitude == (0.2, 0.2) and simulation.reference_frequency == (1.0, 2.0)
    second = channel_simulation(simulation, 1)
    assert (second.reference_amplitude, second.reference_frequency, second.reference_value) == (0.2, 2.0, 0.0)
    assert second.duration == simulation.duration and second.plant is simulation.plant


def test_samples_csv_has_a_column_per_output(tmp_path):
    (tmp_path / "r.csv").write_text("t, r1, r2\n0, 0, 1\n0.5, 1, 2\n")
    path = tmp_path / "p.yaml"
    path.write_text(MIMO.replace("{kind: step, value: [0.5, -0.3], time: [0.0, 0.25]}",
                                 "{kind: samples, file: r.csv}"))
    simulation = load_plant(path).simulation
    assert simulation.reference_samples == ((0.0, 0.0, 1.0), (0.5, 1.0, 2.0))
    assert channel_simulation(simulation, 1).reference_samples == ((0.0, 1.0), (0.5, 2.0))
    (tmp_path / "r.csv").write_text("0, 0\n0.5, 1\n")
    with pytest.raises(PlantError) as info:
        load_plant(path)
    assert info.value.key == "simulation.reference.file" and "2 fields; each line is t, r1, r2" in info.value.message


def test_simulated_plant_takes_every_input_and_a_limit_per_input():
    text = MIMO + ("  plant:\n    input_limits: [[-1, 1], [-2, 2]]\n"
                   "    f: [w1, w2, -q1 + u1*u2, -q2 + u2**3]\n")
    true_plant = parse_plant(text, "p.yaml").simulation.plant
    assert true_plant.input_limits == ((-1.0, 1.0), (-2.0, 2.0))
    u1, u2 = sp.symbols("u1 u2", real=True)
    assert true_plant.f[2].has(u1) and true_plant.f[2].has(u2) and true_plant.f[3].has(u2)


def test_design_and_simulation_blocks_read_back_to_the_same_plant():
    plant = parse_plant(MIMO, "p.yaml")
    block = design_block(plant.design)
    assert block["tdc"]["b_hat"] == [[1.0, 0.5], [0.0, 2.0]] and isinstance(block["tdo"], dict)
    again = with_blocks(plant, block, simulation_block(plant.simulation))
    assert again.design == plant.design and again.simulation == plant.simulation
    listed = MIMO.replace("reference_model: {poles: [-10, -10]}",
                          "reference_model: [{poles: [-10, -10]}, {poles: [-5, '-3+1j', '-3-1j']}]")
    plant = parse_plant(listed, "p.yaml")
    block = design_block(plant.design)
    assert isinstance(block["reference_model"], list) and len(block["reference_model"]) == 2
    assert with_blocks(plant, block, None).design == plant.design
    changed = dict(block, tdc={"b_hat": [[1, 1], [1, 1]], "delay": 0.001})
    with pytest.raises(PlantError) as info:
        with_blocks(plant, changed, None, ("design.tdc.b_hat",))
    assert info.value.key == "design.tdc.b_hat" and "singular" in info.value.message


def test_channel_simulation_of_a_siso_simulation_is_itself():
    plant = parse_plant(MINIMAL + "simulation: {duration: 1}\n", "p.yaml")
    assert channel_simulation(plant.simulation, 0) is plant.simulation
    with pytest.raises(IndexError):
        channel_simulation(plant.simulation, 1)


DESIGN_LINE = "  tdc: {b_hat: "

# (text, key, the text on the key's line, fragment of the message): item 6 of issue 15 and its neighbours
BAD = [
    # not square
    (MIMO.replace("outputs: [y1, y2]", "outputs: [y1, y2, y3]").replace("h: [q1, q2]", "h: [q1, q2, w1]"),
     "outputs", "outputs:", "a square plant: 2 inputs need 2 outputs, got 3"),
    (MIMO.replace("outputs: [y1, y2]", "outputs: [y1]"), "outputs", "outputs:", "2 inputs need 2 outputs, got 1"),
    (MINIMAL.replace("outputs: [y]", "outputs: [y, z]"), "outputs", "outputs:", "1 input needs 1 output, got 2"),
    # g: a mapping with one column per input
    (MIMO.replace("g: {u1: [0, 0, 1, 0], u2: [0, 0, 0.5, 2]}", "g: [0, 0, 1, 0]"), "g", "g:",
     "must be a mapping with one column of 4 expressions per input (u1: [...], u2: [...])"),
    (MIMO.replace("u2: [0, 0, 0.5, 2]", "u3: [0, 0, 0.5, 2]"), "g.u3", "g:", "unknown key 'u3'"),
    (MIMO.replace(", u2: [0, 0, 0.5, 2]}", "}"), "g", "g:", "missing required key 'u2'"),
    (MIMO.replace("u2: [0, 0, 0.5, 2]", "u2: [0, 0, 2]"), "g.u2", "g:", "must have 4 entries"),
    (MIMO.replace("u2: [0, 0, 0.5, 2]", "u2: [0, 0, u1, 2]"), "g.u2[2]", "g:", "input 'u1' may not appear"),
    (MIMO.replace("h: [q1, q2]", "h: [q1]"), "h", "h:", "must have 2 entries"),
    # b_hat: shape and invertibility
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[1, 2, 3]"), "design.tdc.b_hat", DESIGN_LINE,
     "must be 2 x 2: a list of 2 rows of 2 numbers, or a list of 2 numbers (its diagonal); got a list of 3"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "4.0"), "design.tdc.b_hat", DESIGN_LINE, "got 4.0"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1.0, 0.5], [2.0]]"), "design.tdc.b_hat[1]", DESIGN_LINE,
     "row 2 of b_hat has 1 number; b_hat is 2 x 2"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1.0, 0.5], 2.0]"), "design.tdc.b_hat", DESIGN_LINE,
     "not a mix of rows and numbers"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1.0, 0.5], [0.0, big]]"), "design.tdc.b_hat[1][1]", DESIGN_LINE,
     "must be a number"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1, 2], [2, 4]]"), "design.tdc.b_hat", DESIGN_LINE,
     "is singular (det = 0); the controller needs B_hat^-1"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[1, 0]"), "design.tdc.b_hat", DESIGN_LINE, "is singular (det = 0)"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1, 2], [1, 2.0000000000001]]"), "design.tdc.b_hat", DESIGN_LINE,
     "singular in double precision"),
    (MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[3e-308, 3e-308], [3e-308, 3.0000003e-308]]"), "design.tdc.b_hat", DESIGN_LINE,
     "beyond the range of a double"),
    # per-output lists of the wrong length
    (MIMO.replace("reference_model: {poles: [-10, -10]}",
                  "reference_model: [{poles: [-1]}, {poles: [-1]}, {poles: [-1]}]"),
     "design.reference_model", "reference_model:", "a list of 2 blocks (one per output), got a list of 3"),
    (MIMO.replace("tdo: {poles: [-100, -100], alpha: 0.5, delay: 0.002}",
                  "tdo: [{poles: [-100, -100], alpha: 0.5, delay: 0.002}]"),
     "design.tdo", "tdo:", "a list of 2 blocks (one per output), got a list of 1"),
    (MIMO.replace("tdo: {poles: [-100, -100], alpha: 0.5, delay: 0.002}",
                  "tdo: [{poles: [-100, -100], alpha: 0.5, delay: 0.002}, {poles: [-1], delay: 0.001}]"),
     "design.tdo[1]", "tdo:", "missing required key 'alpha'"),
    (MIMO.replace("simulation:\n", "  pid: [{kp: 1}, {kp: 1}, {kp: 1}]\nsimulation:\n"),
     "design.pid", "pid:", "a list of 2 blocks (one per output), got a list of 3"),
    (MIMO.replace("[[-5, 5], [-3, 4]]", "[-5, 5]"), "design.input_limits", "input_limits:",
     "must be one [low, high] pair per input, 2 of them ([[low, high], ...]); got a list of 2 numbers"),
    (MIMO.replace("[[-5, 5], [-3, 4]]", "[[-5, 5], [-3, 4], [0, 1]]"), "design.input_limits", "input_limits:",
     "got a list of 3"),
    (MIMO.replace("[[-5, 5], [-3, 4]]", "[[-5, 5], [4, -3]]"), "design.input_limits[1]", "input_limits:",
     "low < high"),
    (MIMO.replace("[[-5, 5], [-3, 4]]", "[[-5, 5], 4]"), "design.input_limits[1]", "input_limits:",
     "must be a [low, high] pair (input 2's limits), got 4"),    # was at the whole list: '2 of them; got a list of 2'
    (MIMO.replace("value: [0.5, -0.3]", "value: [0.5, -0.3, 1]"), "simulation.reference.value", "reference:",
     "one number for every output or a list of 2 (one per output), got a list of 3"),
    (MIMO.replace("time: [0.0, 0.25]", "time: [0.0]"), "simulation.reference.time", "reference:", "got a list of 1"),
    (MIMO.replace("time: [0.0, 0.25]", "time: [0.0, -1]"), "simulation.reference.time", "reference:",
     "must be >= 0 (the run starts at t = 0), got 0, -1"),
    (MIMO.replace("{kind: step, value: [0.5, -0.3], time: [0.0, 0.25]}", "{kind: sine, amplitude: 1, frequency: [1, 0]}"),
     "simulation.reference.frequency[1]", "reference:", "must be positive"),
    (MIMO + "  plant: {input_limits: [[-1, 1]]}\n", "simulation.plant.input_limits", "plant:",
     "one [low, high] pair per input, 2 of them"),
    (MIMO + "  plant: {f: [w1, w2, -q1 + u3, -q2]}\n", "simulation.plant.f[2]", "plant:", "unknown name 'u3'"),
]


@pytest.mark.parametrize("text, key, where, fragment", BAD, ids=[b[3][:60] for b in BAD])
def test_bad_mimo_file_is_one_located_error(text, key, where, fragment):
    err = error_of(text)
    assert fragment in err.message
    assert err.file == "p.yaml" and err.key == key
    assert err.line == line(text, where)
    assert str(err).startswith(f"p.yaml:{err.line}: {key}: ")


def test_cli_prints_a_mimo_file_error_without_a_traceback(tmp_path, capsys):
    from toolchain.cli import main
    path = tmp_path / "p.yaml"
    path.write_text(MIMO.replace("[[1.0, 0.5], [0.0, 2.0]]", "[[1, 2], [2, 4]]"))
    assert main(["analyze", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"iol-gen: error: {path}:11: design.tdc.b_hat: is singular") and "Traceback" not in err

