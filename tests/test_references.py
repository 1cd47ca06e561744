"""simulation.reference: step (value, time), ramp, sine, square and samples (a CSV): what the reader
accepts and refuses (every key at its name and line), the command r_k each kind gives, its range, and
the reference model driven by the same command."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from toolchain.cli import main
from toolchain.commands import command, command_range
from toolchain.errors import PlantError
from toolchain.simulation import simulate
from toolchain.spec import load_plant, parse_plant, simulation_block, with_blocks
from conftest import MINIMAL, ROOT, paper_design

# the paper's plant and design (r = 2, y^(2)_m = -4 y_m - 2 y_m' + 4 r: poles -1 +- 1.732j, unit DC gain)
PAPER = (ROOT / "plants" / "third_order.yaml").read_text()


def with_reference(reference: str, duration: float = 1.0, text: str = MINIMAL) -> str:
    return text + f"simulation:\n  duration: {duration}\n  reference: {reference}\n"


def paper_with(reference: str, duration: float) -> str:
    head = PAPER[:PAPER.index("simulation:")]
    return with_reference(reference, duration, head)


# ---------------------------------------------------------------- what the reader accepts

@pytest.mark.parametrize("reference, fields", [
    ("{kind: step, value: 2.5}", {"reference_kind": "step", "reference_value": 2.5, "reference_time": 0.0}),
    ("{kind: step, value: -1, time: 0.25}", {"reference_value": -1.0, "reference_time": 0.25}),
    ("{kind: ramp, slope: -0.5}", {"reference_kind": "ramp", "reference_slope": -0.5}),
    ("{kind: sine, amplitude: 0.2, frequency: 1.5}", {"reference_amplitude": 0.2, "reference_frequency": 1.5}),
    ("{kind: square, amplitude: 1, period: 0.4}", {"reference_amplitude": 1.0, "reference_period": 0.4}),
])
def test_each_kind_reads_its_keys(reference, fields):
    simulation = parse_plant(with_reference(reference), "p.yaml").simulation
    assert {key: getattr(simulation, key) for key in fields} == fields


def test_no_reference_is_a_unit_step():
    simulation = parse_plant(MINIMAL + "simulation: {duration: 1}\n", "p.yaml").simulation
    assert (simulation.reference_kind, simulation.reference_value, simulation.reference_time) == ("step", 1.0, 0.0)


# ---------------------------------------------------------------- what it refuses, located

LINE = MINIMAL.count("\n") + 3          # the reference's line (after "simulation:" and "duration:")


@pytest.mark.parametrize("reference, key, fragment", [
    ("{kind: pulse}", "simulation.reference.kind", "must be one of step, ramp, sine, square, samples"),
    ("{kind: []}", "simulation.reference.kind", "must be one of step, ramp, sine, square, samples, got a list"),
    ("{kind: step, frequency: 2}", "simulation.reference.frequency", "for a step reference (a key of sine)"),
    ("{kind: ramp, slope: 1, value: 2}", "simulation.reference.value", "a ramp has kind, slope"),
    ("{kind: sine, amplitude: 1}", "simulation.reference", "'frequency' is missing"),
    ("{kind: sine, amplitude: 1, frequency: 0}", "simulation.reference.frequency", "must be positive"),
    ("{kind: sine, amplitude: x, frequency: 1}", "simulation.reference.amplitude", "must be a number"),
    ("{kind: square, amplitude: 1, period: -2}", "simulation.reference.period", "must be positive"),
    ("{kind: step, time: -0.1}", "simulation.reference.time", "must be >= 0"),
    ("{kind: ramp}", "simulation.reference", "a ramp reference needs slope"),
    ("{kind: samples}", "simulation.reference", "needs file"),
    ("{kind: samples, file: 3}", "simulation.reference.file", "must be the name of a CSV file"),
    ("[step, 1]", "simulation.reference", "must be a mapping"),
])
def test_a_bad_reference_is_refused_at_its_key_and_line(reference, key, fragment):
    with pytest.raises(PlantError) as info:
        parse_plant(with_reference(reference), "p.yaml")
    assert info.value.key == key and info.value.line == LINE and info.value.file == "p.yaml"
    assert fragment in info.value.message, info.value.message


def test_the_command_line_prints_the_located_error(tmp_path, capsys):
    path = tmp_path / "p.yaml"
    path.write_text(with_reference("{kind: step, frequency: 2}"))
    assert main(["simulate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"iol-gen: error: {path}:{LINE}: simulation.reference.frequency: unknown key")
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------- the samples file

def samples_plant(folder: Path, csv_text: str | bytes, name: str = "r.csv") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / name
    csv_path.write_bytes(csv_text if isinstance(csv_text, bytes) else csv_text.encode())
    plant_path = folder / "p.yaml"
    plant_path.write_text(with_reference(f"{{kind: samples, file: {name}}}"))
    return plant_path


def test_samples_are_read_relative_to_the_plant_file(tmp_path, monkeypatch):
    plant_path = samples_plant(tmp_path / "plants", "t, r\n0, 0.5\n0.25, 1.5\n\n0.5,-1e-3\n")
    monkeypatch.chdir(tmp_path)                                     # not the plant file's folder
    simulation = load_plant(plant_path).simulation
    assert simulation.reference_file == "r.csv"
    assert simulation.reference_samples == ((0.0, 0.5), (0.25, 1.5), (0.5, -0.001))


@pytest.mark.parametrize("text, fragment", [
    ("0, 1\n0.5, 2\n0.5, 3\n", "r.csv line 3: t = 0.5 does not come after the line before (t = 0.5)"),
    ("0, 1\n0.2, 2, 3\n", "r.csv line 2: 3 fields; each line is t, r"),
    ("0, 1\n0.2, nan\n", "r.csv line 2: r = 'nan' is not a number"),
    ("0, 1\n0.2, inf\n", "r.csv line 2: r = 'inf' is not a number"),
    ("0, 1\n0.2, 1e999\n", "r.csv line 2: r = 1e999 is beyond the range of a double"),
    ("0, 1\n1e-400, 2\n", "r.csv line 2: t = 1e-400 is below the range of a double"),
    ("0, 1\nt, r\n", "r.csv line 2: t = 't' is not a number"),
    ("0.1, 1\n0.2, 2\n", "the first t is 0.1; the command must be given from t = 0 on"),
    ("t, r\n\n", "r.csv: no t, r rows"),
    ("", "r.csv: no t, r rows"),
    (b"0, 1\n0.1, \xff\n", "r.csv: not UTF-8 text (byte 10)"),
])
def test_a_bad_samples_file_is_refused_naming_its_line(tmp_path, text, fragment):
    with pytest.raises(PlantError) as info:
        load_plant(samples_plant(tmp_path, text))
    assert info.value.key == "simulation.reference.file" and info.value.line == LINE
    assert fragment in info.value.message, info.value.message


def test_a_samples_file_that_is_missing_a_folder_a_fifo_or_too_big_is_refused(tmp_path, monkeypatch):
    plant_path = samples_plant(tmp_path, "0, 1\n")
    (tmp_path / "r.csv").unlink()
    for make, fragment in ((lambda path: None, "r.csv: cannot read the file: No such file or directory"),
                           (lambda path: path.mkdir(), "r.csv: cannot read the file: it is a folder"),
                           (lambda path: os.mkfifo(path), "it is a FIFO (named pipe)")):
        target = tmp_path / "r.csv"
        make(target)
        with pytest.raises(PlantError) as info:
            load_plant(plant_path)                                  # a FIFO without a writer: no hang
        assert info.value.key == "simulation.reference.file" and fragment in info.value.message
        if target.is_dir():
            target.rmdir()
        elif target.exists():
            target.unlink()
    monkeypatch.setattr("toolchain.spec.MAX_REFERENCE_FILE_BYTES", 10)
    (tmp_path / "r.csv").write_text("0, 1\n0.1, 2\n")                 # 12 bytes
    with pytest.raises(PlantError, match="more than 10 bytes \\(the limit of a reference file\\)"):
        load_plant(plant_path)


# ---------------------------------------------------------------- the command each kind gives

def simulation_of(reference: str, duration: float = 1.0, folder: Path | None = None):
    if folder is None:
        return parse_plant(with_reference(reference, duration), "p.yaml").simulation
    path = folder / "p.yaml"
    path.write_text(with_reference(reference, duration))
    return load_plant(path).simulation


def test_a_step_holds_the_initial_output_until_its_time():
    r = command(simulation_of("{kind: step, value: 2, time: 0.3}"), 0.1, 6, 0.5)
    np.testing.assert_array_equal(r, [0.5, 0.5, 0.5, 2.0, 2.0, 2.0])   # t = 0.1 * 3 counts as 0.3
    assert command_range(simulation_of("{kind: step, value: 2, time: 0.3}"), 0.5) == 1.5


def test_ramp_sine_and_square_start_from_the_initial_output():
    t = np.arange(8) * 0.125
    ramp = simulation_of("{kind: ramp, slope: -2}", duration=3)
    np.testing.assert_allclose(command(ramp, 0.125, 8, 1.0), 1.0 - 2.0 * t, rtol=0, atol=1e-15)
    assert command_range(ramp, 1.0) == 6.0
    sine = simulation_of("{kind: sine, amplitude: 0.5, frequency: 2}")
    np.testing.assert_allclose(command(sine, 0.125, 8, 1.0), 1.0 + 0.5 * np.sin(4 * np.pi * t), rtol=0, atol=1e-15)
    assert command_range(sine, 1.0) == 1.0
    square = simulation_of("{kind: square, amplitude: 0.5, period: 0.5}")
    np.testing.assert_array_equal(command(square, 0.125, 8, 1.0), [1.5, 1.5, 0.5, 0.5, 1.5, 1.5, 0.5, 0.5])
    assert command_range(square, 7.0) == 1.0


def test_samples_hold_the_last_value_between_rows_and_after_the_last(tmp_path):
    (tmp_path / "r.csv").write_text("t,r\n-1, 9\n0, 1\n0.25, 3\n0.35, -2\n")
    simulation = simulation_of("{kind: samples, file: r.csv}", folder=tmp_path)
    np.testing.assert_array_equal(command(simulation, 0.1, 6, 100.0), [1, 1, 1, 3, -2, -2])
    assert command_range(simulation, 100.0) == 11.0                     # the file's values: 9 - (-2)


@pytest.mark.parametrize("reference", ["{kind: step, value: 2, time: 0.5}", "{kind: ramp, slope: 3}",
                                       "{kind: sine, amplitude: 2, frequency: 0.5}",
                                       "{kind: square, amplitude: 0.1, period: 2}"])
def test_every_kind_reads_back_from_its_block(reference):
    plant = parse_plant(with_reference(reference), "p.yaml")
    assert with_blocks(plant, None, simulation_block(plant.simulation)) == plant


# ---------------------------------------------------------------- the loop driven by the command

def test_the_reference_model_follows_a_ramp_with_the_lag_of_its_poles():
    """The reference model y_m'' = -4 y_m - 2 y_m' + 4 r is driven by the same ramp r = slope t: at steady
    state it lags by slope * 2/4 (a_m2 / a_m1 of a unit-gain second-order model), plus half a sample from
    holding r over each sample; y follows y_m."""
    slope, duration = 0.2, 8.0
    plant = parse_plant(paper_with(f"{{kind: ramp, slope: {slope}}}", duration), "third_order.yaml")
    result = simulate(plant, paper_design(b_hat=8.0), "tdo")
    np.testing.assert_allclose(result.r, slope * result.t, rtol=0, atol=1e-12)
    lag = (result.r - result.y_m)[-1]
    assert lag == pytest.approx(slope * (2.0 / 4.0 + 0.5e-3), rel=1e-3)
    assert result.settled and not result.diverged and result.tracking_max < 0.01


def test_a_square_command_drives_the_loop_and_the_model():
    plant = parse_plant(paper_with("{kind: square, amplitude: 0.5, period: 4}", 8.0), "third_order.yaml")
    result = simulate(plant, paper_design(b_hat=8.0), "tdo")
    assert set(np.unique(result.r)) == {-0.5, 0.5}
    high = (result.t % 4.0) < 2.0
    assert np.all(result.r[high] == 0.5) and np.all(result.r[~high] == -0.5)
    # the model's output turns with the command: up in each first half, down in each second
    assert result.y_m[1999] > 0.4 and result.y_m[3999] < -0.4 and result.y_m[5999] > 0.4
    assert result.tracking_max < 0.05 * 1.0         # 5 % of each jump of 1 (measured: 3.2 %)


def test_samples_drive_the_run_by_zero_order_hold(tmp_path):
    (tmp_path / "r.csv").write_text("0, 0\n0.5, 1\n1.0, 0.25\n")
    path = tmp_path / "third_order.yaml"
    path.write_text(paper_with("{kind: samples, file: r.csv}", 1.5))
    result = simulate(load_plant(path), paper_design(b_hat=8.0), "tdo")
    expected = np.where(result.t < 0.5 - 1e-12, 0.0, np.where(result.t < 1.0 - 1e-12, 1.0, 0.25))
    np.testing.assert_array_equal(result.r, expected)
    assert math.isclose(result.settle_tolerance, 0.01 * 1.0)           # 1 % of max - min = 1
