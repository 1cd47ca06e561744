"""Bounds and limits: every numeric option and key is checked at its name (exit 2), the simulation's
work is bounded (--max-steps), the plant file is read with a bound, and the command line ends
cleanly on a closed output pipe, a full disk and Ctrl-C."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import toolchain
from toolchain.cli import main
from toolchain.design import measurement_noise_std
from toolchain.spec import MAX_FILE_BYTES, MAX_SUBSTEPS
from toolchain.terminal import json_text

from conftest import ROOT

# a double integrator with a mass parameter; its design passes the checks; 50 samples
DEMO = """\
name: demo
description: a double integrator
states: [x1, x2]
inputs: [u]
outputs: [y]
parameters: {m: 1.0}
f: [x2, -x1]
g: [0, 1/m]
h: [x1]
design:
  sample_time: 0.001
  reference_model: {poles: [-10, -10]}
  tdc: {b_hat: 20, delay: 0.001}
  tdo: {poles: [-100, -100], alpha: 0.5, delay: 0.001}
simulation:
  duration: 0.05
"""


def status(*args: str) -> int:
    """main's exit status, also for argparse's usage errors (which exit)."""
    try:
        return main(list(args))
    except SystemExit as exit_:
        return exit_.code


def demo(plant_file, *changes: tuple[str, str]):
    text = DEMO
    for old, new in changes:
        assert old in text
        text = text.replace(old, new)
    return str(plant_file(text))


# ---------------------------------------------------------------- the command line's numbers

@pytest.mark.parametrize("option, value, says", [
    ("--duration", "inf", "finite"), ("--duration", "nan", "finite"), ("--duration", "1e-400", "below the range"),
    ("--duration", "1e-310", "below the range"), ("--duration", "0", "> 0"),
    ("--noise", "inf", "finite"), ("--noise", "1e308", "from 0 to"), ("--noise", "-1", "from 0 to"),
    ("--plant-param", "m=nan", "finite"), ("--plant-param", "m=-inf", "finite"), ("--plant-param", "m=1e-320", "below"),
    ("--max-seconds", "nan", "finite"), ("--max-seconds", "inf", "finite"), ("--max-seconds", "-1", "from 0"),
    ("--max-seconds", "1e12", "from 0"),
    ("--max-nodes", "0", ">= 1"), ("--max-nodes", "-5", ">= 1"), ("--max-nodes", "1e9", ">= 1"),
    ("--max-expression-chars", "0", ">= 1"), ("--max-exponent", "nan", ">= 1"), ("--max-steps", "0", ">= 1"),
])
def test_a_bad_number_on_the_command_line_is_a_usage_error(plant_file, capsys, option, value, says):
    assert status("simulate", demo(plant_file), option, value) == 2
    err = capsys.readouterr().err
    assert f"argument {option}: " in err and says in err and "Traceback" not in err


def test_max_nodes_at_the_smallest_is_a_located_error_not_a_crash(plant_file, capsys):
    """--max-nodes 0 crashed (GraphTooLarge, exit 3); 0 is now refused, and 1 stops the analysis at f."""
    assert status("analyze", demo(plant_file), "--max-nodes", "1") == 2
    assert ": f: the analysis stopped" in capsys.readouterr().err


def test_a_zero_parameter_the_plant_divides_by_is_located(plant_file, capsys):
    """--plant-param m=0 with g = [0, 1/m] was a ZeroDivisionError (exit 3) where the parameters are
    numbers in the CasADi expressions (CVODES)."""
    path = demo(plant_file, ("duration: 0.05", "duration: 0.05\n  integrator: cvodes"))
    assert status("simulate", path, "--plant-param", "m=0") == 2
    assert "g[1]: 1/m divides by zero at m = 0" in capsys.readouterr().err


# ---------------------------------------------------------------- the plant file's numbers

@pytest.mark.parametrize("change, key", [
    (("poles: [-10, -10]", "poles: [-1e200, -1e200]"), "design.reference_model.poles"),
    (("poles: [-100, -100]", "poles: ['-1e200+1e200j', '-1e200-1e200j']"), "design.tdo.poles"),
    (("poles: [-10, -10]", "poles: ['-1e-320+1j', '-1e-320-1j']"), "design.reference_model.poles[0]"),
    (("poles: [-10, -10]", "poles: ['-1e308+1e308j', '-1e308-1e308j']"), "design.reference_model.poles[0]"),
    (("design:\n", "design:\n  check_region: {x1: [-1e308, 1e308]}\n"), "design.check_region.x1"),
    (("duration: 0.05", "duration: 0.05\n  noise: {amplitude: 1e308}"), "simulation.noise.amplitude"),
    (("duration: 0.05", f"duration: 0.05\n  substeps: {MAX_SUBSTEPS + 1}"), "simulation.substeps"),
    (("duration: 0.05", "duration: 0.05\n  substeps: 100000000"), "simulation.substeps"),
])
def test_a_number_out_of_bounds_in_the_plant_file_is_located(plant_file, capsys, change, key):
    """Each crashed (LinAlgError, OverflowError: exit 3) or, for the substeps, hung."""
    assert status("simulate", demo(plant_file, change)) == 2
    err = capsys.readouterr().err
    assert f": {key}: " in err and "Traceback" not in err and "internal error" not in err


def test_the_largest_substeps_are_accepted(plant_file, capsys):
    change = ("duration: 0.05", f"duration: 0.001\n  integrator: rk4\n  substeps: {MAX_SUBSTEPS}")
    assert status("simulate", demo(plant_file, change), "--json") == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 1


@pytest.mark.parametrize("where", ["file", "option"])
def test_a_noise_amplitude_of_minus_zero_is_no_noise(plant_file, capsys, where):
    """-0.0 passes 0 <= A; numpy's uniform(0.0, -0.0) raised "high - low < 0" (exit 3; found by
    tests/test_fuzz_cli.py)."""
    if where == "file":
        path = demo(plant_file, ("duration: 0.05", "duration: 0.05\n  noise: {amplitude: -0.0}"))
        assert status("simulate", path) == 0
    else:
        assert status("simulate", demo(plant_file), "--noise", "-0") == 0
    assert "50 samples" in capsys.readouterr().out


@pytest.mark.parametrize("plant", ["demo", "two_link_arm"])
def test_the_largest_noise_amplitude_the_file_takes_is_checked_and_simulated(plant_file, tmp_path, capsys, plant):
    """gaussian noise of 1e300 (the file takes up to MAX_NOISE_AMPLITUDE): the design checks' noise std squared
    each part (1e600: OverflowError, exit 3 in generate and simulate, one input and MIMO); it is hypot now."""
    noise = "  noise: {kind: gaussian, amplitude: 1.0e+300, seed: 1}"
    if plant == "demo":
        path = demo(plant_file, ("duration: 0.05", "duration: 0.05\n" + noise))
    else:
        text = (ROOT / "plants" / "two_link_arm.yaml").read_text()
        assert "  duration: 2.0\n" in text
        path = str(plant_file(text.replace("  duration: 2.0\n", "  duration: 0.01\n" + noise + "\n")))
    assert measurement_noise_std(toolchain.load_plant(path)) == 1e300
    assert status("generate", path, "-o", str(tmp_path / "out")) in (0, 2)
    assert status("simulate", path) in (0, 2)
    assert "internal error" not in capsys.readouterr().err


# ---------------------------------------------------------------- the simulation's work

@pytest.mark.parametrize("where", ["file", "option"])
def test_a_huge_duration_is_refused_before_anything_is_allocated(plant_file, capsys, where):
    """duration 1e12 was a MemoryError (7 PiB of noise), --duration inf an OverflowError (exit 3)."""
    if where == "file":
        path = demo(plant_file, ("duration: 0.05", "duration: 1e12"))
        assert status("simulate", path) == 2
    else:
        assert status("simulate", demo(plant_file), "--duration", "1e300") == 2
    err = capsys.readouterr().err
    assert ": simulation.duration: " in err and "more than the bound of 1000000 integration steps" in err
    assert "--max-steps" in err


def test_a_duration_of_infinitely_many_samples_is_refused_by_the_same_bound(plant_file, capsys):
    """1.7e308 s / 1 ms overflows to inf samples: compared, never converted to an int."""
    assert status("simulate", demo(plant_file), "--duration", "1.7e308") == 2
    err = capsys.readouterr().err
    assert "is about inf samples" in err and "more than the bound of 1000000 integration steps" in err


@pytest.mark.parametrize("integrator, steps_per_sample", [("cvodes", 1), ("rk4", 10)])
def test_max_steps_counts_samples_times_substeps(plant_file, capsys, integrator, steps_per_sample):
    """50 samples; rk4 with its default 10 substeps is 500 integration steps."""
    path = demo(plant_file, ("duration: 0.05", f"duration: 0.05\n  integrator: {integrator}"))
    work = 50 * steps_per_sample
    assert status("simulate", path, "--max-steps", str(work - 1)) == 2
    assert f"more than the bound of {work - 1} integration steps" in capsys.readouterr().err
    assert status("simulate", path, "--max-steps", str(work), "--json") == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 50


def test_verify_has_the_same_bound(plant_file, capsys):
    assert status("verify", demo(plant_file), "--max-steps", "49") == 2
    assert "more than the bound of 49 integration steps" in capsys.readouterr().err


# ---------------------------------------------------------------- JSON

def test_json_text_writes_undefined_numbers_as_null():
    text = json_text({"a": float("nan"), "b": [float("inf"), -float("inf"), 1.5], "c": {"d": (float("nan"),)}})
    assert json.loads(text) == {"a": None, "b": [None, None, 1.5], "c": {"d": [None]}}
    assert "NaN" not in text and "Infinity" not in text


def test_a_tracking_error_that_overflows_is_null_without_a_warning(plant_file, capsys):
    """A command of 1e200: the tracking error squared overflows (the rms is undefined: null in strict
    JSON); the run printed a RuntimeWarning with a line of toolchain/simulate.py (now simulation.py) on stderr."""
    path = demo(plant_file, ("duration: 0.05", "duration: 0.05\n  reference: {value: 1e200}"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert status("simulate", path, "--json") == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda name: pytest.fail(f"{name} in the JSON"))
    assert out["tracking_rms"] is None
    assert not [w for w in caught if "toolchain" in Path(w.filename).parts]


def test_summary_json_is_strict_json_whatever_the_summary_holds(plant_file, monkeypatch, tmp_path):
    """summary.json was json.dumps with NaN allowed: a NaN in the summary (here injected into the
    checks) would be written as NaN, which is not JSON."""
    import toolchain.pipeline as pipeline
    real = pipeline.checks_json
    monkeypatch.setattr(pipeline, "checks_json", lambda design: {**real(design), "injected": float("nan")})
    assert status("generate", demo(plant_file), "-o", str(tmp_path / "out")) == 0
    summary = (tmp_path / "out" / "summary.json").read_text(encoding="utf-8")
    checks = json.loads(summary, parse_constant=lambda name: pytest.fail(f"{name} in summary.json"))["checks"]
    assert checks["injected"] is None


# ---------------------------------------------------------------- reading the plant file

@pytest.mark.parametrize("path, kind", [("/dev/zero", "a character device"), ("/", "a folder")])
def test_only_regular_files_are_read(capsys, path, kind):
    """/dev/zero was read whole (gigabytes) before the 1 MB limit was checked."""
    assert status("analyze", path) == 2
    assert f"cannot read the file: it is {kind}" in capsys.readouterr().err


def test_a_fifo_is_refused_without_blocking(tmp_path):
    """open() of a FIFO without a writer blocked forever; a subprocess, so that the old code fails the
    test by its timeout instead of hanging the suite."""
    fifo = tmp_path / "plant.yaml"
    os.mkfifo(fifo)
    result = subprocess.run([sys.executable, "-m", "toolchain", "analyze", str(fifo)], capture_output=True,
                            text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2 and "it is a FIFO (named pipe)" in result.stderr


def test_a_file_over_the_limit_is_refused(tmp_path, capsys):
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (MAX_FILE_BYTES + 1))
    assert status("analyze", str(big)) == 2
    assert f"more than {MAX_FILE_BYTES} bytes" in capsys.readouterr().err


def test_read_bounded_reads_at_most_the_limit_plus_one(tmp_path, monkeypatch):
    """A file that grows while it is read (or whose size fstat gets wrong) cannot make the read longer."""
    from toolchain import spec
    requested = []
    real_fdopen = os.fdopen

    class Counting:
        def __init__(self, handle):
            self.handle = handle

        def read(self, size=-1):
            requested.append(size)
            return self.handle.read(size)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.__exit__(*exc)

    monkeypatch.setattr(spec.os, "fdopen", lambda fd, mode, **options: Counting(real_fdopen(fd, mode, **options)))
    path = tmp_path / "plant.yaml"
    path.write_bytes(b"x" * 100)
    with pytest.raises(spec.PlantError, match="more than 10 bytes"):
        spec.read_bounded(path, 10, str(path))
    assert requested == [11]


# ---------------------------------------------------------------- output and interrupts

def _plant(tmp_path) -> str:
    path = tmp_path / "demo.yaml"
    path.write_text(DEMO, encoding="utf-8")
    return str(path)


def test_a_closed_output_pipe_ends_quietly_with_141(tmp_path):
    """`iol-gen analyze --json | head -c1` was an internal error (BrokenPipeError, exit 3)."""
    process = subprocess.Popen([sys.executable, "-m", "toolchain", "analyze", "--json", _plant(tmp_path)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    process.stdout.close()                   # before the command writes anything: every write fails
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 141 and err == ""


def test_a_full_disk_on_stdout_is_one_error_line(tmp_path):
    with open("/dev/full", "w") as full:
        result = subprocess.run([sys.executable, "-m", "toolchain", "analyze", _plant(tmp_path)], stdout=full,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 2
    assert result.stderr == "iol-gen: error: cannot write to <stdout>: No space left on device\n"


def test_ctrl_c_while_the_command_line_loads_is_one_line_and_130(monkeypatch, capsys):
    """A real SIGINT during the import of toolchain.cli (SymPy, CasADi: the start-up) printed a traceback."""
    import toolchain.__main__ as launcher

    class InterruptOnImport:
        def find_spec(self, name, path=None, target=None):
            if name == "toolchain.cli":
                os.kill(os.getpid(), signal.SIGINT)       # Python raises KeyboardInterrupt right here
            return None

    monkeypatch.delitem(sys.modules, "toolchain.cli")
    monkeypatch.delattr("toolchain.cli", raising=False)
    monkeypatch.setattr(sys, "meta_path", [InterruptOnImport(), *sys.meta_path])
    assert launcher.main() == 130
    assert capsys.readouterr().err == "iol-gen: interrupted\n"


def test_ctrl_c_while_the_arguments_are_parsed_is_one_line_and_130(monkeypatch, capsys):
    import toolchain.cli as cli

    def interrupted():
        raise KeyboardInterrupt
    monkeypatch.setattr(cli, "_parser", interrupted)
    assert cli.main(["analyze", "x.yaml"]) == 130
    assert capsys.readouterr().err == "iol-gen: interrupted\n"
