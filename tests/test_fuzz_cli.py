"""Property-based tests of the command line's numbers: every numeric option, and every number key of
the plant file, written as anything a number may be written as (nan, inf, huge, subnormal, negative,
whole numbers of hundreds of digits, YAML's .nan and 1_000, text that is no number). The command
ends with exit 0, 1 or 2 (3 is a bug), prints strict JSON where --json is asked (and nothing on
stdout when it fails), and integrates the plant for no more samples than --max-steps allows.

Each command runs in-process through toolchain.cli.main. Budgets: tests/conftest.py ("default" runs a
few examples; IOL_GEN_FUZZ=1, `make fuzz`, about 25 times more)."""
from __future__ import annotations

import contextlib
import io
import json
import resource
import string
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from toolchain.cli import main

import toolchain.simulation as simulation_module
import toolchain.fastloop as fastloop_module

BUDGET = max(8, settings().max_examples // 25)     # 8 in make test, 200 in make fuzz
MEMORY_HEADROOM = 3 << 30                          # bytes of address space a command may add

# every number key, with a value that works; one or two are replaced per example
PLANT = string.Template("""\
name: demo
states: [x1, x2]
inputs: [u]
outputs: [y]
parameters: {m: $m}
f: [x2, -x1]
g: [0, 1/m]
h: [x1]
operating_point: {x1: $operating_x1}
design:
  sample_time: $sample_time
  reference_model: {poles: [$reference_pole, -10]}
  tdc: {b_hat: $b_hat, delay: $tdc_delay}
  tdo: {poles: [-100, $observer_pole], alpha: $alpha, delay: $tdo_delay}
  input_limits: [$u_low, $u_high]
  check_region: {x1: [$region_low, $region_high]}
  numdiff: {cutoff: $numdiff_cutoff}
  pid: {kp: $kp, ki: $ki, cutoff: $pid_cutoff}
simulation:
  duration: $duration
  integrator: $integrator
  substeps: $substeps
  reference: {value: $command}
  noise: {amplitude: $noise, seed: $seed}
  initial_state: {x1: $start_x1}
  plant:
    quantization: $quantization
    input_limits: [$actuator_low, $actuator_high]
    end_stops: [{state: x1, rate: x2, limits: [$stop_low, $stop_high]}]
""")
VALUES = dict(m="1.0", operating_x1="0", sample_time="0.001", reference_pole="-10", b_hat="20", tdc_delay="0.001",
              observer_pole="-100", alpha="0.5", tdo_delay="0.001", u_low="-1000", u_high="1000", region_low="-1",
              region_high="1", numdiff_cutoff="100", kp="1", ki="0", pid_cutoff="1000", duration="0.05",
              integrator="rk4", substeps="2", command="1", noise="0", seed="0", start_x1="0", quantization="1e-9",
              actuator_low="-1000", actuator_high="1000", stop_low="-10", stop_high="10")
KEYS = sorted(set(VALUES) - {"integrator"})

SPECIAL = ["nan", "-nan", "inf", "-inf", "Infinity", "1e308", "-1e308", "1.7976931348623157e308", "1e309",
           "1e-320", "4.9e-324", "2.2250738585072014e-308", "1e-400", "0", "-0", "0.0", "-0.0", "1", "-1",
           "1_000", " 7 ", "0x10", "", "abc", "1e", "--1", "\u0663", "9" * 400, "9" * 5000, "-" + "1" * 320]
YAML_ONLY = [".nan", ".inf", "-.inf", ".NaN", "1e5", "1.0e+400", "0o17", "0b101", "'1e3'", "null", "true", "[]",
             "{}", "[1, 2]", "1:2", "'-1+2j'", "'-1e200+1e200j'", "'nan+1j'", "'1e-320j'"]


def numbers() -> st.SearchStrategy[str]:
    """Texts of numbers: every float (subnormals, -0.0, the extremes), whole numbers, special spellings."""
    return st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.floats(min_value=-1e-300, max_value=1e-300).map(repr),
                     st.integers(-(10 ** 30), 10 ** 30).map(str),
                     st.sampled_from(SPECIAL))


def counts() -> st.SearchStrategy[str]:
    return st.one_of(st.integers(-5, 3).map(str), st.integers(1, 10 ** 40).map(str), st.sampled_from(SPECIAL))


# ----------------------------------------------------------------------------- the checks

@contextlib.contextmanager
def bounded_memory():
    """Address space bounded for the command: a runaway allocation is a MemoryError (exit 3, which the
    test reports), not a machine that swaps."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as statm:
        used = int(statm.read().split()[0]) * resource.getpagesize()
    limit = used + MEMORY_HEADROOM if hard == resource.RLIM_INFINITY else min(hard, used + MEMORY_HEADROOM)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@contextlib.contextmanager
def counted_samples():
    """Count the plant's integration steps: a run sample by sample is one call of the function simulate
    builds with sampler per sample; a compiled run (rk4) is runs x samples x substeps of run_loops."""
    calls = [0]
    real, real_loops = simulation_module.sampler, fastloop_module.run_loops

    def sampler(*args, **kwargs):
        sample = real(*args, **kwargs)

        def counted(x, u):
            calls[0] += 1
            return sample(x, u)
        return counted

    def loops(loop, x0, law_states, start_outputs, parameters, commands, noise, progress=None):
        calls[0] += commands.shape[0] * commands.shape[1] * loop.program.substeps
        return real_loops(loop, x0, law_states, start_outputs, parameters, commands, noise, progress)
    simulation_module.sampler, fastloop_module.run_loops = sampler, loops
    try:
        yield calls
    finally:
        simulation_module.sampler, fastloop_module.run_loops = real, real_loops


def run(args: list[str]) -> tuple[int, str, str, int]:
    """(exit status, stdout, stderr, plant samples integrated) of one in-process command."""
    out, err = io.StringIO(), io.StringIO()
    with counted_samples() as samples, bounded_memory(), contextlib.redirect_stdout(out), \
            contextlib.redirect_stderr(err):
        try:
            status = main(args)
        except SystemExit as exit_:            # argparse's usage errors
            status = exit_.code
    return status, out.getvalue(), err.getvalue(), samples[0]


def check(args: list[str], max_steps: int | None) -> None:
    status, out, err, samples = run(args)
    assert status in (0, 1, 2), f"exit {status}: {err[-2000:]}"
    assert "Traceback" not in err and "internal error" not in err, err[-2000:]
    if status == 2:
        assert "error: " in err, err
    if "--json" in args:
        if status in (0, 1):
            result = json.loads(out, parse_constant=lambda name: pytest.fail(f"{name} in the JSON: {out}"))
            if max_steps is not None and "samples" in result:
                assert result["samples"] <= max_steps
        else:
            assert out == "", out
    if max_steps is not None:
        assert samples <= max_steps          # integration steps, sample by sample or compiled


# ----------------------------------------------------------------------------- the properties

OPTIONS = {  # option -> the commands that take it and how its value is written
    "--max-expression-chars": counts, "--max-expression-nodes": counts, "--max-exponent": counts,
    "--max-nodes": counts, "--max-seconds": numbers, "--duration": numbers, "--noise": numbers,
    "--plant-param": lambda: numbers().map(lambda value: f"m={value}"), "--max-steps": counts,
}
SIMULATE_ONLY = ("--duration", "--noise", "--plant-param")
STEPS = ("--max-steps",)


@st.composite
def command_lines(draw) -> tuple[str, list[str]]:
    command = draw(st.sampled_from(["analyze", "analyze", "generate", "simulate", "simulate", "simulate", "verify"]))
    allowed = [o for o in OPTIONS if (o not in SIMULATE_ONLY or command == "simulate")
               and (o not in STEPS or command in ("simulate", "verify"))]
    chosen = draw(st.lists(st.sampled_from(allowed), min_size=1, max_size=3, unique=True))
    options = [word for option in chosen for word in (option, draw(OPTIONS[option]()))]
    if command in ("simulate", "verify") and ("--max-steps" not in chosen or "--duration" in chosen):
        options += ["--max-steps", str(draw(st.integers(1, 500)))]     # the last one counts: a long run stays cheap
    if command != "verify" and draw(st.booleans()):
        options.append("--json")
    return command, options


@settings(max_examples=BUDGET)
@given(command_lines())
def test_numeric_options_end_in_exit_0_1_or_2(command_line):
    command, options = command_line
    with tempfile.TemporaryDirectory() as folder:
        plant = Path(folder) / "demo.yaml"
        plant.write_text(PLANT.substitute(VALUES), encoding="utf-8")
        extra = ["-o", str(Path(folder) / "out"), "--force"] if command == "generate" else []
        steps = [options[i + 1] for i, word in enumerate(options) if word == "--max-steps"]
        bound = int(steps[-1]) if steps and steps[-1].strip().isdigit() and len(steps[-1].strip()) < 100 else None
        check([command, str(plant), *extra, *options], bound)


@st.composite
def plant_files(draw) -> tuple[str, dict[str, str]]:
    keys = draw(st.lists(st.sampled_from(KEYS), min_size=1, max_size=2, unique=True))
    values = dict(VALUES, integrator=draw(st.sampled_from(["rk4", "cvodes"])))
    for key in keys:
        values[key] = draw(st.one_of(numbers(), st.sampled_from(YAML_ONLY)))
    command = draw(st.sampled_from(["analyze", "generate", "simulate", "simulate", "simulate", "verify"]))
    return command, values


@settings(max_examples=BUDGET)
@given(plant_files(), st.integers(1, 500))
def test_numeric_keys_end_in_exit_0_1_or_2(plant, max_steps):
    command, values = plant
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "demo.yaml"
        path.write_text(PLANT.substitute(values), encoding="utf-8")
        steps = ["--max-steps", str(max_steps)]
        extra = {"generate": ["-o", str(Path(folder) / "out"), "--force", "--json"], "simulate": ["--json", *steps],
                 "verify": ["--json", *steps], "analyze": ["--json"]}[command]
        check([command, str(path), *extra], max_steps if command in ("simulate", "verify") else None)


@pytest.mark.parametrize("integrator", ["rk4", "cvodes"])
def test_the_template_plant_runs(integrator):
    """The values the properties start from work: the properties test the numbers, not a broken plant.
    CVODES runs sample by sample, each sample one call of sampler's function; rk4 runs compiled, each
    sample `substeps` steps (the template's 2)."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "demo.yaml"
        path.write_text(PLANT.substitute(VALUES, integrator=integrator), encoding="utf-8")
        status, out, err, samples = run(["simulate", str(path), "--json", "--max-steps", "100"])
    assert status == 0, err
    assert json.loads(out)["samples"] == 50 and samples == (50 if integrator == "cvodes" else 50 * 2)
