"""The design report (`iol-gen report PLANT.yaml -o report.html`): one self-contained HTML page for a reviewer.

In the order a reviewer reads: the plant as equations, the analysis (normal form, zero dynamics), the design
numbers and the discrete law, the checks with their figures and what each covers, the simulated responses, the
sweep envelope (when asked for), the generated code and the provenance (file, SHA-256, version, the commands
that reproduce every number). Equations are MathML printed by SymPy, figures inline SVG from matplotlib, the
style sheet inline: the page fetches nothing and needs no script (docs/report.md).

Everything is computed once: the analysis, the generation (design and checks, with force semantics: a design
that fails its checks is reported, its failures first), one run per controller, the sweep.
"""
from __future__ import annotations

import io
import math
import re
import shlex
import shutil
import subprocess
import tempfile
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Mapping, Sequence

import casadi
import jinja2
import numpy as np
import sympy as sp
from markupsafe import Markup, escape

from . import __version__, terminal
from .analysis import Analysis
from .c_flags import CORTEX_M4F_FLAGS, STRICT_FLAGS
from .dag import shared_form
from .design import (NON_MINIMUM_PHASE, NOT_COVERED, RATIO_SCAN, Design, code_constants, integrator_chain,
                     loop_spectrum, point_text, sampled_loop, stability_text)
from .errors import PlantError
from .expr import Limits, parse_expression
from .loop import plant_linearization
from .mathml import (SAMPLE_TIME, TIMES, complex_text, derivative, dotted, equation_rows, hat, inline_math, math_block,
                     math_markup, matrix_math, mfrac, mi, mn, mo, mrow, msub, mtext, number_text, over_dot, signed, terms)
from .mimo.analysis import MimoAnalysis
from .mimo.design import (Channel, MimoDesign, channel_design, channel_key, integrator_chains, mimo_code_constants,
                          mimo_loop, shares_one_law)
from .mimo.loop import mimo_plant_linearization
from .mimo.simulation import MimoSimulationResult
from .normal_form import READABLE_TREE_SIZE, readable
from .output import write_file
from .pipeline import Generation, generate
from .region import region_text
from .render import BUILT_IN
from .simulation import MAX_STEPS, SimulationResult, simulate
from .spec import PlantSpec
from .sweeps import MAX_SWEEP_STEPS, ParameterRange, SweepResult, run_sweep, sweep_job

# matplotlib takes over a second to import, and every command imports this module (through the API): the
# functions that draw import it
if TYPE_CHECKING:
    from matplotlib.figure import Figure

TEMPLATE = ("report", "report.html.jinja")   # under templates/ (the package toolchain.templates)
SPECTRUM_POINTS = 200          # b/b_hat values of the spectral-radius figure (log-spaced over RATIO_SCAN)
PLOT_POINTS = 1500             # a trace longer than this is thinned to its extremes per bucket for the figure
SHARED_OPS = 40                # expressions of more operations than this get shared subexpressions (sympy.cse)
MAX_DEFINITIONS = 300          # more shared subexpressions than this are not printed (the JSON has them)
MAX_EIGENVALUE_PANELS = 4      # sampled loops whose eigenvalues are drawn
M4F_SECONDS = 60               # the cross compiler's time for one file
SURROGATE = re.compile("[\ud800-\udfff]")    # lone surrogates: no characters, UTF-8 cannot hold them
# shared_form's text is the tool's own, as large as the analysis's DAG: the bounds of a plant file's text do not apply
GENERATED_TEXT = Limits(max_chars=10 ** 9, max_nodes=10 ** 9, max_depth=10 ** 6, max_exponent=10 ** 6)
SECTIONS = (("plant", "The plant"), ("analysis", "Analysis"), ("design", "Design"), ("checks", "Checks"),
            ("simulation", "Simulated responses"), ("sweep", "Sweep"), ("code", "Generated code"),
            ("provenance", "Provenance"))


@dataclass(frozen=True)
class SweepRequest:
    """A sweep to show: `runs` closed loops with the simulated plant's parameters drawn from `parameters`."""
    runs: int
    parameters: tuple[ParameterRange, ...]
    seed: int = 0
    noise: float | None = None
    workers: int | None = None
    scheduler: str | None = None
    max_steps: int = MAX_SWEEP_STEPS        # integration steps of the whole sweep (sweep --max-sweep-steps)


@dataclass(frozen=True)
class Report:
    """The page and what it holds: `sections` (anchors, in order), what is `missing` and why, the `failures`."""
    plant: PlantSpec
    html: str
    sections: tuple[str, ...]
    missing: tuple[str, ...]
    failures: tuple[str, ...]

    def write(self, path: str | Path) -> None:
        """Write the page to `path` atomically (a temporary sibling, then renamed)."""
        write_file(self.html, path)


def make_report(plant: PlantSpec, analysis: Analysis | MimoAnalysis, sweep: SweepRequest | None = None,
                max_steps: int = MAX_STEPS, output: str | Path | None = None,
                progress: Callable[[str], None] | None = None) -> Report:
    """The report of `plant` and its `analysis`, the sweep shown when asked for. `output`: where the page goes
    (the provenance's report command names it); `progress(stage)` before each long stage."""
    say = progress or (lambda stage: None)
    missing: list[str] = []
    context: dict = {"plant": plant_context(plant), "analysis": analysis_context(analysis)}
    generation = _generation(plant, analysis, missing)
    runs: list[SimulationResult | MimoSimulationResult] = []
    swept = None
    if generation is not None:
        design = generation.design
        job = None if sweep is None else sweep_job(plant, design, sweep.runs, sweep.parameters, sweep.seed, sweep.noise,
                                                   max_steps, sweep.max_steps)
        say("checks")
        context["design"] = design_context(plant, design)
        context["checks"] = checks_context(plant, design, analysis)
        if plant.simulation is None:
            missing.append("Simulated responses: the plant file has no simulation block (duration, reference), so "
                           "nothing was simulated; add one to see the closed loop.")
        else:
            for controller in controllers(plant):
                say(f"simulating ({controller})")
                runs.append(simulate(plant, design, controller, max_steps=max_steps))
            context["simulation"] = simulation_context(analysis, runs)
        if job is not None:                     # checked before anything ran: a sweep it cannot run stops here
            say("sweeping")
            swept = run_sweep(job, sweep.workers, sweep.scheduler)
            context["sweep"] = sweep_context(swept, runs[0])
        else:
            missing.append("Sweep: not run (give --sweep-runs N and --sweep-param NAME=LOW:HIGH to show the "
                           "envelope of N runs over the plant's parameters).")
        say("code")
        context["code"] = code_context(generation)
    elif sweep is not None:
        missing.append("Sweep: not run: a sweep runs the designed controller, and there is none.")
    context["provenance"] = provenance_context(plant, generation, runs, swept, sweep,
                                               report_command(plant, output, sweep, max_steps))
    sections = tuple((key, title) for key, title in SECTIONS if key in context)
    failures = generation.design.checks.failures if generation is not None else ()
    page = encodable(_render(title=f"{plant.name}: design report", name=plant.name, sections=sections,
                             missing=missing, failures=failures, **context))
    return Report(plant, page, tuple(key for key, _ in sections), tuple(missing), tuple(failures))


def _generation(plant: PlantSpec, analysis: Analysis | MimoAnalysis, missing: list[str]) -> Generation | None:
    """The generation with force semantics, or None (and why in `missing`) where the analysis leaves no design to
    show: no design block, no relative degree, a MIMO decoupling matrix singular at the operating point."""
    absent = "Design, checks, simulated responses and generated code: "
    if plant.design is None:
        missing.append(absent + "the plant file has no design block (sample_time, reference_model, tdc, tdo); "
                                "add one to have the controller designed, checked and generated.")
        return None
    try:
        return generate(plant, analysis, force=True)
    except PlantError as refusal:
        if analysis.relative_degree is not None and (analysis.well_defined or not plant.is_mimo):
            raise                               # a mistake in the design block: the user's to correct
        missing.append(absent + refusal.message + ".")          # the design stage's own reason
        return None


def controllers(plant: PlantSpec) -> list[str]:
    """tdo, and the comparison controllers the plant file defines (design.numdiff, design.pid)."""
    listed = ["tdo"]
    if "design.numdiff" in plant.lines:        # (a plant read from a mapping has no lines: numdiff is not run)
        listed.append("numdiff")
    if plant.design.pid is not None:
        listed.append("pid")
    return listed


# ---------------------------------------------------------------- expressions people read

@dataclass(frozen=True)
class Readable:
    """Expressions to print: `definitions` (tau_k = ...) shared by `expressions`, or none."""
    definitions: tuple[tuple[sp.Symbol, sp.Expr], ...]
    expressions: tuple[sp.Expr, ...]
    omitted: int = 0           # definitions too many to print (then the expressions are not printed either)


def readable_expressions(graph, roots: Sequence[int], symbols: Mapping[str, sp.Symbol], name: str = "tau") -> Readable:
    """SymPy expressions of DAG nodes (in `symbols`, name -> Symbol): written out where small, with shared
    subexpressions (name_1, name_2, ...) where large."""
    if all(graph.tree_size(node) <= READABLE_TREE_SIZE for node in roots):
        return shared_subexpressions([readable(graph.to_sympy(node)) for node in roots], name)
    return _shared_nodes(graph, roots, name, symbols)


def shared_subexpressions(expressions: Sequence[sp.Expr], name: str) -> Readable:
    """The expressions as they are, or, where they have more than SHARED_OPS operations, with the subexpressions
    they share named once (sympy.cse)."""
    if sum(sp.count_ops(e) for e in expressions) <= SHARED_OPS:
        return Readable((), tuple(expressions))
    definitions, reduced = sp.cse(list(expressions), symbols=sp.numbered_symbols(name, start=1))
    return Readable(tuple(definitions), tuple(reduced))


def plant_symbols(plant: PlantSpec) -> dict[str, sp.Symbol]:
    """Name -> symbol of every state, input and parameter."""
    return {str(s): s for s in (*plant.states, *plant.inputs, *plant.parameters)}


def unused_name(plant: PlantSpec, *candidates: str) -> str:
    """The first candidate whose numbered names (tau1, tau_1 ...) no name of the plant takes."""
    names = set(plant_symbols(plant)) | set(plant.outputs)
    taken = lambda base: any(re.fullmatch(rf"{base}_?\d*", other) for other in names)
    return next((base for base in candidates if not taken(base)), candidates[-1] + "_")


def _shared_nodes(graph, roots: Sequence[int], name: str, symbols: Mapping[str, sp.Symbol]) -> Readable:
    """Each DAG node used more than once named name_k once, in order (the DAG's shared_form, linear in its size),
    its text read back by the plant file's own expression reader."""
    definitions, texts = shared_form(graph, roots, prefix=name)
    if len(definitions) > MAX_DEFINITIONS:
        return Readable((), (), omitted=len(definitions))
    known = dict(symbols)
    shared = []
    for temporary, text in definitions:
        shared.append((sp.Symbol(temporary), parse_expression(text, known, GENERATED_TEXT)))
        known[temporary] = shared[-1][0]
    return Readable(tuple(shared), tuple(parse_expression(text, known, GENERATED_TEXT) for text in texts))


def definition_rows(shown: Readable) -> list[str]:
    """The rows name_k = ... of the shared subexpressions."""
    return [row for symbol, expr in shown.definitions for row in equation_rows(math_markup(symbol), expr)]


# ---------------------------------------------------------------- the plant

PLANT_NAMES = ("sigma", "kappa", "chi")     # the plant's shared subexpressions (the analysis's: ANALYSIS_NAMES)
ANALYSIS_NAMES = ("tau", "psi", "omega")


def _value_rows(values: Mapping[sp.Symbol, float]) -> list[tuple[Markup, str]]:
    """(the symbol as math, its value) of each entry: the rows of a parameter or operating-point table."""
    return [(inline_math(math_markup(symbol)), number_text(value)) for symbol, value in values.items()]


def plant_context(plant: PlantSpec) -> dict:
    """The design model's equations (shared subexpressions where large), parameters, operating point and the
    simulated plant of simulation.plant."""
    columns = plant.g_columns or (plant.g,)
    n, m = len(plant.states), len(columns)
    shown = shared_subexpressions([*plant.f, *(column[i] for column in columns for i in range(n)), *plant.h],
                                  unused_name(plant, *PLANT_NAMES))
    f, gains, h = shown.expressions[:n], shown.expressions[n:n + n * m], shown.expressions[n + n * m:]
    definitions = definition_rows(shown)
    rows = []
    for i, x in enumerate(plant.states):
        parts = terms(f[i]) if f[i] != 0 else []
        for j, u in enumerate(plant.inputs):
            gain = gains[j * n + i]
            if gain == 0:
                continue
            negative, magnitude = signed(gain)
            factor = "" if magnitude == 1 else (mrow(mo("("), math_markup(magnitude), mo(")"))
                                                if isinstance(magnitude, sp.Add) else math_markup(magnitude))
            parts.append((negative, mrow(factor, TIMES if factor else "", math_markup(u)), len(str(magnitude)) + 2))
        rows += equation_rows(dotted(x), parts or [(False, mn(0), 1)])
    for name, output in zip(plant.outputs, h):
        rows += equation_rows(mi(name), output)
    simulated = plant.simulation.plant if plant.simulation is not None else None
    true_rows = []
    if simulated is not None and simulated.f:
        for x, f in zip(plant.states, simulated.f):
            true_rows += equation_rows(dotted(x), f)
    return {
        "name": plant.name, "file": plant.file, "description": plant.description,
        "states": [str(x) for x in plant.states], "inputs": [str(x) for x in plant.inputs],
        "outputs": list(plant.outputs),
        "equations": math_block(rows, "the plant equations"),
        "definitions": math_block(definitions, "shared subexpressions of the plant") if definitions else None,
        "parameters": _value_rows(plant.parameters),
        "operating_point": _value_rows({x: plant.operating_point[x] for x in plant.states}),
        "simulated": None if simulated is None else {
            "equations": math_block(true_rows, "the simulated plant") if true_rows else None,
            "parameters": _value_rows(simulated.parameters),
            "input_limits": simulated.input_limits, "quantization": simulated.quantization,
            "end_stops": [f"{stop.state} in [{stop.low:g}, {stop.high:g}]" for stop in simulated.end_stops]},
    }


# ---------------------------------------------------------------- the analysis

@dataclass(frozen=True)
class OutputRows:
    """Output i of the analysis as DAG nodes: y_i, ..., y_i^(r_i - 1), a_i and the row b_i1 ... b_im."""
    name: str
    derivatives: tuple[int, ...]
    a: int
    b: tuple[int, ...]


def output_rows(analysis: Analysis | MimoAnalysis) -> list[OutputRows]:
    """Every output's nodes; a single-input plant is the case m = 1."""
    plant = analysis.plant
    if isinstance(analysis, MimoAnalysis):
        return [OutputRows(name, tuple(z), a, tuple(b))
                for name, z, a, b in zip(plant.outputs, analysis.output_derivatives, analysis.a, analysis.b)]
    return [OutputRows(plant.outputs[0], tuple(analysis.output_derivatives), analysis.a, (analysis.b,))]


def degrees(analysis: Analysis | MimoAnalysis) -> tuple[int, ...] | None:
    """Each output's relative degree (one for a single-input plant), or None where there is none."""
    r = analysis.relative_degree
    return None if r is None else tuple(r) if isinstance(r, tuple) else (r,)


def _indexed(name: str, *indices: int | str) -> str:
    """name_i, name_i,j (MathML): the indices that are given."""
    shown = [mn(i) if isinstance(i, int) else mi(i) for i in indices]
    between = [part for k, index in enumerate(shown) for part in ((mo(","), index) if k else (index,))]
    return msub(mi(name), mrow(*between)) if shown else mi(name)


def _of_x(base: str) -> str:
    return mrow(base, mo("("), mi("x"), mo(")"))


def _of_output(name: str, mimo: bool, i: int, *indices: int) -> str:
    """`name` with output i's index (MIMO plants only, from 1), then `indices`: z_i,k or z_k, a_i or a."""
    return _indexed(name, *((i + 1,) if mimo else ()), *indices)


def _b_entry(mimo: bool, i: int, j: int) -> str:
    """b_ij(x), the decoupling matrix's entry of output i and input j (b(x) of a single-input plant)."""
    return _of_x(_indexed("b", i + 1, j + 1) if mimo else mi("b"))


def analysis_context(analysis: Analysis | MimoAnalysis) -> dict:
    """The relative degree, b(x0), the normal form, the external dynamics, the internal coordinates and the zero
    dynamics, with the analysis's warnings."""
    plant = analysis.plant
    r = degrees(analysis)
    n = len(plant.states)
    mimo = isinstance(analysis, MimoAnalysis)
    at_x0 = analysis.b_at_operating_point
    out: dict = {"relative_degree": None if r is None else ", ".join(map(str, r)), "n": n, "mimo": mimo,
                 "well_defined": analysis.well_defined, "full": r is not None and sum(r) == n,
                 "b_at_operating_point": None if at_x0 is None else
                 matrix_math(at_x0) if mimo else number_text(at_x0),
                 "det_b": number_text(analysis.det_b_at_operating_point)
                 if mimo and analysis.det_b_at_operating_point is not None else None,
                 "warnings": list(analysis.warnings), "not_found": [f"{key}: not found within {budget}"
                                                                    for key, budget in analysis.not_found_within],
                 "omitted": 0, "max_definitions": MAX_DEFINITIONS, "definitions": None, "normal_form": None,
                 "chain": None, "internal": None, "internal_source": analysis.internal_coordinates_source,
                 "zero_dynamics": None, "zero_output": None, "eigenvalues": [], "classification": None}
    if r is None:
        return out
    rows_of = output_rows(analysis)
    roots = [node for row in rows_of for node in (*row.derivatives, row.a, *row.b)]
    shown = readable_expressions(analysis.graph, roots, plant_symbols(plant), unused_name(plant, *ANALYSIS_NAMES))
    out["omitted"] = shown.omitted
    if not shown.omitted:
        rows = definition_rows(shown)
        out["definitions"] = math_block(rows, "shared subexpressions") if rows else None
        out["normal_form"] = math_block(_normal_form_rows(rows_of, shown.expressions, mimo), "normal form")
    out["chain"] = math_block(_chain_rows(rows_of, r, plant.inputs, mimo), "the external dynamics")
    if analysis.internal_coordinates is not None:
        rows = [row for j, eta in enumerate(analysis.internal_coordinates)
                for row in equation_rows(msub(mi("η"), mn(j + 1)), eta)]
        if analysis.jacobian_det is not None:
            rows += equation_rows(mtext("det ∂(z, η)/∂x"), analysis.jacobian_det)
        out["internal"] = math_block(rows, "internal coordinates")
    zd = analysis.zero_dynamics
    if zd is not None and sum(r) < n:
        if zd.equations is not None:
            rows = [row for j, e in enumerate(zd.equations)
                    for row in equation_rows(dotted(sp.Symbol(f"eta{j + 1}")), e)]
            out["zero_dynamics"] = math_block(rows, "zero dynamics")
        out["zero_output"] = ", ".join(number_text(v) for v in _each(zd.output_value_nominal))
        out["eigenvalues"] = [complex_text(v) for v in zd.eigenvalues]
        out["classification"] = zd.classification.replace("_", " ")
    return out


def _normal_form_rows(rows_of: Sequence[OutputRows], expressions: Sequence[sp.Expr], mimo: bool) -> list[str]:
    """z_i,k = L_f^(k-1) h_i, a_i(x) and b_ij(x) of every output, from `expressions` in the order of the nodes."""
    expressions = iter(expressions)
    rows = []
    for i, row in enumerate(rows_of):
        for k in range(len(row.derivatives)):
            rows += equation_rows(_of_output("z", mimo, i, k + 1), next(expressions),
                                  f"{row.name}" + "'" * k if k < 4 else f"{row.name}^({k})")
        rows += equation_rows(_of_x(_of_output("a", mimo, i)), next(expressions), "(6)")
        for j in range(len(row.b)):
            rows += equation_rows(_b_entry(mimo, i, j), next(expressions), "(6)")
    return rows


def _chain_rows(rows_of: Sequence[OutputRows], r: Sequence[int], inputs: Sequence[sp.Symbol], mimo: bool) -> list[str]:
    """The external dynamics of every output: z_i,1' = z_i,2, ..., y_i^(r_i) = a_i(x) + sum_j b_ij(x) u_j."""
    rows = []
    for i, (row, ri) in enumerate(zip(rows_of, r)):
        dot = lambda k: over_dot(_of_output("z", mimo, i, k))
        for k in range(1, ri):
            rows += equation_rows(dot(k), [(False, _of_output("z", mimo, i, k + 1), 2)])
        rows += equation_rows(dot(ri), [(False, derivative(mi(row.name), ri), 2)])
        input_terms = [(False, mrow(_b_entry(mimo, i, j), TIMES, math_markup(u)), 6) for j, u in enumerate(inputs)]
        rows += equation_rows(derivative(mi(row.name), ri), [(False, _of_x(_of_output("a", mimo, i)), 4), *input_terms],
                              "(2), (6)")
    return rows


# ---------------------------------------------------------------- the design

def channels_of(plant: PlantSpec, design: Design | MimoDesign) -> tuple[Channel, ...]:
    """Each output's reference model and observer; a single-input design is the one channel."""
    if isinstance(design, MimoDesign):
        return design.channels
    return (Channel(plant.outputs[0], design.relative_degree, design.reference_coefficients, design.reference_gain,
                    design.tdo_gains, design.alpha, design.tdo_delay_samples),)


def _poles_text(tail: Iterable[float]) -> str:
    """The roots of s^r + tail[0] s^(r-1) + ... + tail[r-1], sorted."""
    roots = np.roots([1.0, *tail])
    return ", ".join(map(complex_text, sorted(roots, key=lambda p: (p.real, p.imag))))


def _limits_text(pair: tuple[float, float] | None) -> str:
    return "none" if pair is None else f"[{number_text(pair[0])}, {number_text(pair[1])}]"


def design_context(plant: PlantSpec, design: Design | MimoDesign) -> dict:
    """Every design number with its plant-file key, the generated code's constants, the reference model and the
    discrete law."""
    spec = plant.design
    mimo = isinstance(design, MimoDesign)
    channels = channels_of(plant, design)
    numbers = [("sample time Ts", f"{design.sample_time:g} s", "design.sample_time"),
               ("B_hat" if mimo else "b_hat", matrix_math(design.b_hat) if mimo else number_text(design.b_hat),
                "design.tdc.b_hat"),
               ("TDC delay L", _delay_text(design.tdc_delay_samples, design.sample_time, "d"), "design.tdc.delay")]
    for i, channel in enumerate(channels):
        where = f"output {channel.output}: " if mimo else ""
        model = channel_key(plant, "design.reference_model", i) if mimo else "design.reference_model"
        tdo = channel_key(plant, "design.tdo", i) if mimo else "design.tdo"
        ds = "ds" if not mimo else f"ds_{i + 1}"
        numbers += [
            (f"{where}reference model a_m1 ... a_mr", ", ".join(map(number_text, channel.reference_coefficients)), model),
            (f"{where}reference model poles", _poles_text([-a for a in reversed(channel.reference_coefficients)]), model),
            (f"{where}reference model gain b_m", number_text(channel.reference_gain), f"{model}.gain"),
            (f"{where}observer gains K_1 ... K_r", ", ".join(map(number_text, channel.tdo_gains)), tdo),
            (f"{where}observer poles", _poles_text([-k for k in channel.tdo_gains]), tdo),
            (f"{where}alpha", number_text(channel.alpha), f"{tdo}.alpha"),
            (f"{where}TDO delay L*", _delay_text(channel.tdo_delay_samples, design.sample_time, ds), f"{tdo}.delay")]
    if mimo:
        numbers += [(f"input limits of {u}", _limits_text(design.input_limits[j] if design.input_limits else None),
                     f"design.input_limits[{j}]") for j, u in enumerate(design.inputs)]
    else:
        numbers.append(("input limits", _limits_text(design.input_limits), "design.input_limits"))
    numbers += [("precision", design.precision, "design.precision"),
                ("check region", "default" if spec.check_region is None else region_text(spec.check_region),
                 "design.check_region"),
                ("numerical differentiation cutoff", f"{spec.numdiff_cutoff:g} rad/s", "design.numdiff.cutoff")]
    pids = spec.pid if mimo else (spec.pid,)
    for output, pid in zip(plant.outputs, pids or ()):
        if pid is not None:
            numbers.append((f"PID{f' of {output}' if mimo else ''} kp, ki, kd; derivative cutoff",
                            f"{pid.kp:g}, {pid.ki:g}, {pid.kd:g}; {pid.cutoff:g} rad/s", "design.pid"))
    constants = mimo_code_constants(plant, design) if mimo else code_constants(design)
    reference = [row for channel in channels for row in reference_rows(channel, mimo)]
    return {"numbers": numbers,
            "constants": [(name, meaning, number_text(value), key) for name, meaning, value, key in constants],
            "law": math_block(mimo_law_rows(design) if mimo else law_rows(design), "the discrete law"),
            "r": ", ".join(str(channel.relative_degree) for channel in channels),
            "reference_model": math_block(reference, "the reference model")}


def _delay_text(samples: int, sample_time: float, name: str) -> str:
    return f"{samples * sample_time:g} s = {name} = {samples} sample{'s' if samples > 1 else ''}"


def _zhat(i: int, later: bool = False) -> str:
    """zhat_i,k (zhat_i,k+1 when `later`)."""
    sample = mrow(mi("k"), mo("+"), mn(1)) if later else mi("k")
    return msub(hat("z"), mrow(mn(i), mo(","), sample))


def _signal(name: str, index: str) -> str:
    return msub(mi(name), mrow(*[mi(c) if c.isalpha() else mo(c) if c in "+-" else mn(c) for c in index.split()]))


def law_rows(design: Design) -> list[str]:
    """The discrete law of docs/algorithm.md for this r, with the paper's equation numbers (29), (30)."""
    r = design.relative_degree
    b_hat = hat("b")
    e, y = _signal("e", "k"), _signal("y", "k")
    rows = equation_rows(e, [(False, _zhat(1), 4), (True, y, 2)], "observer error")
    model = "".join((mo("+") if i else "") + mrow(msub(mi("a"), mrow(mi("m"), mn(i + 1))), TIMES, _zhat(i + 1))
                    for i in range(r))
    correction = mrow(mfrac(mn(1), b_hat), TIMES,
                      mrow(mo("("), mo("−"), _signal("w", "k - d"), mo("+"), model, mo("+"),
                           msub(mi("b"), mi("m")), TIMES, _signal("r", "k"), mo(")")))
    rows += equation_rows(_signal("u", "k"), [(False, _signal("u", "k - d"), 4), (False, correction, 40)], "(30)")
    if design.input_limits is not None:
        rows += equation_rows(_signal("u", "k"), [(False, mrow(mi("clip"), mo("("), _signal("u", "k"), mo(","),
                                                               mn(design.input_limits[0]), mo(","),
                                                               mn(design.input_limits[1]), mo(")")), 20)],
                              "input_limits")
    bracket = mrow(mo("("), _signal("w", "k - ds"), mo("−"), b_hat, TIMES, _signal("u", "k - ds"),
                   mo("+"), b_hat, TIMES, _signal("u", "k"), mo(")"))
    rows += equation_rows(_signal("w", "k"), [(False, mrow(mi("α"), TIMES, bracket), 30),
                                              (False, mrow(msub(mi("K"), mn(r)), TIMES, e), 4)], "(29)")
    for i in range(1, r):
        step = mrow(SAMPLE_TIME, TIMES, mo("("), _zhat(i + 1), mo("+"), msub(mi("K"), mn(i)), TIMES, e, mo(")"))
        rows += equation_rows(_zhat(i, later=True), [(False, _zhat(i), 4), (False, step, 20)], "(29)")
    rows += equation_rows(_zhat(r, later=True),
                          [(False, _zhat(r), 4), (False, mrow(SAMPLE_TIME, TIMES, _signal("w", "k")), 6)], "(29)")
    return rows


def reference_rows(channel: Channel, indexed: bool) -> list[str]:
    """y_m^(r) = sum_i a_mi y_m^(i-1) + b_m r with the design's numbers, (7)-(8)."""
    name = msub(mi(channel.output), mi("m"))
    command = msub(mi("r"), mi(channel.output)) if indexed else mi("r")
    parts = [(a < 0, mrow(mn(abs(a)), TIMES, derivative(name, i)), 8)
             for i, a in enumerate(channel.reference_coefficients) if a != 0]
    parts.append((channel.reference_gain < 0, mrow(mn(abs(channel.reference_gain)), TIMES, command), 8))
    return equation_rows(derivative(name, channel.relative_degree), parts, "(7), (8)")


def mimo_law_rows(design: MimoDesign) -> list[str]:
    """The MIMO law (docs/mimo.md), vectors of m, output i's channel with its own r_i, K_i, alpha_i, ds_i."""
    b_hat = hat("B")
    k = mi("k")
    signal = lambda name, *index: msub(mi(name), mrow(*index))
    comma = mo(",")
    zhat = lambda j, at: msub(hat("z"), mrow(mi("i"), comma, j, comma, at))
    e = signal("e", mi("i"), comma, k)
    later = mrow(mi("k"), mo("+"), mn(1))
    ds = msub(mi("ds"), mi("i"))
    rows = equation_rows(e, [(False, zhat(mn(1), k), 4), (True, signal("y", mi("i"), comma, k), 2)], "observer error")
    rows += equation_rows(signal("v", mi("i"), comma, k), [
        (False, mrow("<munderover><mo>&#x2211;</mo>" + mrow(mi("j"), mo("="), mn(1)) + msub(mi("r"), mi("i"))
                     + "</munderover>", signal("a", mi("m"), mi("i"), comma, mi("j")), TIMES, zhat(mi("j"), k)), 12),
        (False, mrow(signal("b", mi("m"), mi("i")), TIMES, signal("r", mi("i"), comma, k)), 6)])
    rows += equation_rows(signal("u", k), [(False, signal("u", mi("k"), mo("−"), mi("d")), 4), (False, mrow(
        f"<msup>{b_hat}{mrow(mo('−'), mn(1))}</msup>", TIMES,
        mrow(mo("("), mo("−"), signal("w", mi("k"), mo("−"), mi("d")), mo("+"), signal("v", k), mo(")"))), 20)], "(30)")
    if design.input_limits is not None:
        rows += equation_rows(signal("u", mi("j"), comma, k), [(False, mrow(
            mi("clip"), mo("("), signal("u", mi("j"), comma, k), mo(","), mtext("input_limits[j]"), mo(")")), 20)],
            "input_limits")
    bracket = mrow(mo("("), signal("w", mi("i"), comma, mi("k"), mo("−"), ds), mo("−"),
                   msub(mrow(mo("("), b_hat, signal("u", mi("k"), mo("−"), ds), mo(")")), mi("i")), mo("+"),
                   msub(mrow(mo("("), b_hat, signal("u", k), mo(")")), mi("i")), mo(")"))
    rows += equation_rows(signal("w", mi("i"), comma, k), [
        (False, mrow(msub(mi("α"), mi("i")), TIMES, bracket), 30),
        (False, mrow(signal("K", mi("i"), comma, msub(mi("r"), mi("i"))), TIMES, e), 6)], "(29)")
    rows += equation_rows(zhat(mi("j"), later), [(False, zhat(mi("j"), k), 4), (False, mrow(
        SAMPLE_TIME, TIMES, mo("("), zhat(mrow(mi("j"), mo("+"), mn(1)), k), mo("+"), signal("K", mi("i"), comma, mi("j")),
        TIMES, e, mo(")")), 20)], "(29), j < r_i")
    rows += equation_rows(zhat(msub(mi("r"), mi("i")), later), [
        (False, zhat(msub(mi("r"), mi("i")), k), 4), (False, mrow(SAMPLE_TIME, TIMES, signal("w", mi("i"), comma, k)), 6)],
        "(29)")
    return rows


# ---------------------------------------------------------------- the checks

CHECKS_COVER = {
    "region": ("b(x)/b_hat over the check region",
               "how the input gain b(x) varies over the check region, at the points sampled; b(x) finite and of "
               "one sign there",
               "a narrow bad spot between the samples; states outside the region; the simulated plant's own b"),
    "nominal": ("the nominal loop y^(r) = b u",
                "the sampled law exactly (delay lines, Euler observer, zero-order hold) on the chain of integrators "
                "for every b/b_hat of the region",
                "a(x): every dynamic of the plant besides the chain of integrators (check 3 is for that)"),
    "plant": ("the loop around the plant's linearization",
              "the plant's own dynamics, small signals around each point (exact for a linear plant)",
              "input limits, large signals between the points, the simulated plant, other parameter values"),
    "mimo_region": ("b(x) over the check region",
                    "the decoupling matrix b(x) over the check region, at the points sampled: finite, det b(x) of "
                    "one sign",
                    "a narrow bad spot between the samples; states outside the region; the simulated plant's own b"),
    "mimo_nominal": ("the nominal loop y_i^(r_i) = sum_j b_ij(x) u_j",
                     "the sampled MIMO law exactly (delay lines, Euler observers, zero-order hold) on the chains of "
                     "integrators, with b = b(x) at every sampled point of the region",
                     "a(x): every dynamic of the plant besides the chains of integrators (check 3 is for that)"),
    "zero_dynamics": ("the zero dynamics",
                      "the internal dynamics linearized at the operating point (not non-minimum-phase)",
                      "their behaviour away from the operating point; inconclusive passes"),
}


def checks_context(plant: PlantSpec, design: Design | MimoDesign, analysis: Analysis | MimoAnalysis) -> dict:
    """Each check's verdict and what it covers, the plant loops' table, the figures, the margins."""
    checks = design.checks
    mimo = isinstance(design, MimoDesign)
    part, loops = _mimo_checks(plant, design, analysis) if mimo else _siso_checks(plant, design)
    return {
        "mimo": mimo, "passed": checks.passed, "failures": list(checks.failures), "warnings": list(checks.warnings),
        "plant_loops": [(loop.label, point_text(loop.state, loop.input), number_text(loop.spectral_radius),
                         f"{loop.frequency:.4g}" if math.isfinite(loop.frequency) else "", loop.verdict,
                         ", ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in loop.stable_gain_intervals) or "none",
                         per_input_text(plant, loop.noise_to_inputs) if mimo else number_text(loop.noise_to_input))
                        for loop in checks.plant_loops],
        "plant_notes": list(checks.plant_notes), "not_covered": list(NOT_COVERED),
        "eigenvalue_figure": eigenvalue_figure(loops[:MAX_EIGENVALUE_PANELS]),
        "eigenvalue_panels": len(loops[:MAX_EIGENVALUE_PANELS]), "eigenvalue_loops": len(loops), **part}


def _status(failures: Sequence[str], *words: str) -> str:
    """failed where a failure sentence holds one of `words` (each check's sentences have their own words)."""
    return "failed" if any(word in failure for failure in failures for word in words) else "passed"


def _plant_verdict(checks) -> tuple:
    return (*CHECKS_COVER["plant"],
            _status(checks.failures, "around the plant's linearization") if checks.plant_loops else "not done",
            "; ".join(f"{loop.label}: spectral radius {number_text(loop.spectral_radius)}, {loop.verdict}"
                      for loop in checks.plant_loops) or "; ".join(checks.plant_notes))


def _zero_dynamics_verdict(checks) -> tuple:
    return (*CHECKS_COVER["zero_dynamics"], _status(checks.failures, NON_MINIMUM_PHASE),
            checks.zero_dynamics.replace("_", " "))


def _siso_checks(plant: PlantSpec, design: Design) -> tuple[dict, list[tuple[str, np.ndarray]]]:
    """The single-input checks' verdicts, margins, noise gain and spectral-radius figure; the loops to draw."""
    checks = design.checks
    nominal = sampled_loop(design, integrator_chain(design))
    verdicts = [
        (*CHECKS_COVER["region"], _status(checks.failures, "b(x) is not finite", "b(x) vanishes"),
         f"b(x)/b_hat in [{number_text(checks.b_ratio_min)}, {number_text(checks.b_ratio_max)}] over "
         f"{region_text(checks.region)} ({checks.region_source})"),
        (*CHECKS_COVER["nominal"], _status(checks.failures, "b(x)/b_hat ranges over"),
         f"{stability_text(checks.stable_ratio_intervals)}; worst spectral radius over the region "
         f"{number_text(checks.spectral_radius_max)}; at b = b_hat {number_text(checks.spectral_radius_at_b_hat)}"),
        _plant_verdict(checks), _zero_dynamics_verdict(checks)]
    margins = _margin_rows(checks, "the nominal loop over the check region")
    loops = [(f"nominal, b/b_hat = {q:.4g} ({where})", nominal.matrix(q)) for q, where in
             ((checks.b_ratio_min, "smallest of the region"), (checks.b_ratio_max, "largest of the region"))
             if math.isfinite(q)]
    linearization = plant_linearization(plant, design) if checks.plant_loops else None
    loops += [(f"around the plant at the {point.label}", sampled_loop(design, point.sampled).matrix(1.0))
              for point in (linearization.points if linearization else ())]
    shaded = (checks.b_ratio_min, checks.b_ratio_max) if math.isfinite(checks.b_ratio_min) else None
    return {"verdicts": verdicts, "margins": margins, "margin": number_text(checks.margin),
            "noise_to_input": number_text(checks.noise_to_input), "input_noise_std": number_text(checks.input_noise_std),
            "spectrum_figure": spectral_radius_figure(nominal, checks.stable_ratio_intervals, shaded,
                                                      "check region: b/b_hat in"),
            "spectrum_note": ""}, loops


def _mimo_checks(plant: PlantSpec, design: MimoDesign, analysis: MimoAnalysis
                 ) -> tuple[dict, list[tuple[str, np.ndarray]]]:
    """The MIMO checks' verdicts, margins and noise gains per input and, where every output shares one law, the
    shared loop's figure; the loops to draw."""
    checks = design.checks
    m = design.num_outputs
    low, high = checks.ratio_moduli
    verdicts = [
        (*CHECKS_COVER["mimo_region"], _status(checks.failures, "det b(x)"),
         f"{checks.sampled_points} points of {region_text(checks.region)} ({checks.region_source}); the eigenvalues "
         f"of b(x) B_hat^-1 have moduli in [{number_text(low)}, {number_text(high)}], imaginary parts up to "
         f"{number_text(checks.ratio_imaginary_max)}"),
        (*CHECKS_COVER["mimo_nominal"], _status(checks.failures, "exact sampled loop on y_i^(r_i)"),
         f"{checks.method}: worst spectral radius {number_text(checks.spectral_radius_max)} at "
         f"{', '.join(f'{x} = {v:.4g}' for x, v in checks.worst_state.items())}; at b(x) = B_hat "
         f"{number_text(checks.spectral_radius_at_b_hat)}; beside it, max || I - b(x) B_hat^-1 ||_2 = "
         f"{number_text(checks.decoupling_norm_max)} (the textbook condition, sufficient only, asks < 1)"),
        _plant_verdict(checks), _zero_dynamics_verdict(checks)]
    nominal = mimo_loop(design, integrator_chains(design))
    loops = [("nominal, b(x) = B_hat", nominal.matrix(np.array(design.b_hat)))]
    if checks.worst_state:
        worst = np.array([[checks.worst_state[str(x)] for x in plant.states]])
        loops.append(("nominal at the worst point of the region", nominal.matrix(analysis.b_function()(worst)[0])))
    linearization = mimo_plant_linearization(plant, design) if checks.plant_loops else None
    loops += [(f"around the plant at the {point.label}", mimo_loop(design, point.sampled).matrix(np.eye(m)))
              for point in (linearization.points if linearization else ())]
    figure, note = None, ("The outputs do not share one law, so the loop's gain is the matrix b(x) B_hat^-1, not one "
                          "number: the eigenvalues below stand for the figure of the single-input report.")
    if shares_one_law(design):
        shared = channel_design(design, 0)
        figure = spectral_radius_figure(sampled_loop(shared, integrator_chain(shared)), checks.shared_stable_intervals,
                                        (low, high) if math.isfinite(low) else None, "moduli of eig b(x) B_hat^-1 in")
        note = ("Every output shares one law, so the loop decouples: it is the single-input loop at each eigenvalue "
                "of b(x) B_hat^-1. The shaded range holds their moduli"
                + (" (all real)." if checks.ratio_imaginary_max == 0 else
                   f"; some are complex (imaginary parts up to {checks.ratio_imaginary_max:.4g}), where the real "
                   f"axis of this figure is only a guide."))
    margins = _margin_rows(checks, f"the nominal loop over the check region ({checks.b_margin_method})")
    return {"verdicts": verdicts, "margins": margins, "margin": number_text(checks.margin),
            "noise_to_input": per_input_text(plant, checks.noise_to_input),
            "noise_to_input_at_b_hat": per_input_text(plant, checks.noise_to_input_at_b_hat),
            "input_noise_std": per_input_text(plant, checks.input_noise_std),
            "spectrum_figure": figure, "spectrum_note": note}, loops


def per_input_text(plant: PlantSpec, values: Sequence[float]) -> str:
    """One number per input, each after the input's name."""
    return ", ".join(f"{u} {number_text(v)}" for u, v in zip(plant.inputs, values))


def _margin_rows(checks, nominal: str) -> list[tuple[str, str, str]]:
    """The margins' table: the nominal loop over the region (labelled `nominal`), then each stable plant loop."""
    rows = [(nominal, *_margin_texts(checks.b_margin))] if checks.b_margin is not None else []
    return rows + [(f"the loop around the plant at the {loop.label}", *_margin_texts(loop.margin))
                   for loop in checks.plant_loops if loop.margin is not None]


def _margin_texts(margin) -> tuple[str, str]:
    at_least = lambda limited: "at least " if limited else ""
    return (f"{at_least(margin.down_to_scan_limit)}{margin.down:.4g}", f"{at_least(margin.up_to_scan_limit)}{margin.up:.4g}")


# ---------------------------------------------------------------- figures

def svg_figure(figure, key: str, label: str) -> Markup:
    """A matplotlib figure as inline SVG: no XML prolog or metadata, every id prefixed with `key` (unique)."""
    import matplotlib                # slow: see the top
    buffer = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": key}):
        figure.savefig(buffer, format="svg", metadata={"Date": None, "Creator": None})
    text = buffer.getvalue()
    text = text[text.index("<svg"):]
    text = re.sub(r"<metadata>.*?</metadata>\s*", "", text, flags=re.DOTALL)
    text = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{key}-{m[1]}"', text)
    text = re.sub(r'(href="#|url\(#)([^")]+)', lambda m: f"{m[1]}{key}-{m[2]}", text)
    text = re.sub(r'<svg ([^>]*?)width="([\d.]+)pt" height="([\d.]+)pt"',
                  lambda m: f'<svg {m[1]}width="{m[2]}pt" height="{m[3]}pt" role="img" aria-label="{escape(label)}"',
                  text, count=1)
    return Markup(text.strip())


def _figure(width: float, height: float) -> Figure:
    """A figure of `width` x `height` inches drawn by Agg (no pyplot, no global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg      # slow: see the top
    from matplotlib.figure import Figure
    figure = Figure(figsize=(width, height))
    FigureCanvasAgg(figure)
    return figure


def thinned(t: np.ndarray, trace: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t and a trace at most about 2 PLOT_POINTS samples: each bucket's smallest and largest value kept (its
    extremes, so that noise and spikes stay visible)."""
    n = len(t)
    if n <= 2 * PLOT_POINTS:
        return t, trace
    bucket = math.ceil(n / PLOT_POINTS)
    keep = {0, n - 1}
    values = np.asarray(trace, dtype=float)
    for start in range(0, n, bucket):
        part = values[start:start + bucket]
        finite = np.where(np.isfinite(part), part, 0.0)
        keep.update((start + int(np.argmin(finite)), start + int(np.argmax(finite))))
    index = np.array(sorted(keep))
    return t[index], values[index]


def spectral_radius_figure(loop, intervals: Sequence[tuple[float, float]], shaded: tuple[float, float] | None,
                           label: str) -> Markup:
    """The spectral radius of a sampled loop against its gain (b/b_hat), where it is stable, the `shaded` range."""
    from matplotlib.ticker import FuncFormatter, NullFormatter      # slow: see the top
    ends = [q for q in (shaded or ()) if math.isfinite(q) and q > 0]
    span = (min(RATIO_SCAN[0], *(q / 1.25 for q in ends)), max(RATIO_SCAN[1], *(q * 1.25 for q in ends)))
    ratios = np.unique(np.concatenate((np.geomspace(*span, SPECTRUM_POINTS), [1.0], ends,
                                       [q for interval in intervals for q in interval])))
    radius = np.array([loop_spectrum(loop, q).spectral_radius for q in ratios])
    figure = _figure(8, 3.6)
    axis = figure.subplots()
    for lo, hi in intervals:
        axis.axvspan(lo, hi, color="tab:green", alpha=0.12, linewidth=0)
    if shaded is not None:
        axis.axvspan(shaded[0], max(shaded[1], shaded[0] * 1.001), color="tab:orange", alpha=0.35, linewidth=0,
                     label=f"{label} [{shaded[0]:.4g}, {shaded[1]:.4g}]")
    axis.plot(ratios, radius, color="tab:blue", label="spectral radius of the exact sampled loop")
    axis.axhline(1.0, color="tab:red", linewidth=0.9, linestyle="--", label="1 (the unit circle)")
    axis.axvline(1.0, color="0.4", linewidth=0.8, linestyle=":", label="b = b_hat")
    axis.plot([], [], color="tab:green", alpha=0.3, linewidth=8, label="stable")
    axis.set_xscale("log")
    axis.xaxis.set_major_formatter(FuncFormatter(lambda value, position: f"{value:g}"))
    axis.xaxis.set_minor_formatter(NullFormatter())
    finite = radius[np.isfinite(radius)]
    top = min(float(finite.max()) if finite.size else 2.0, 1.5)
    low = float(finite.min()) if finite.size else 0.0
    axis.set_ylim(max(0.0, min(low, 1.0) - 0.02), max(top, 1.0) + 0.02)
    axis.set_xlim(*span)
    axis.set_xlabel("b / b_hat")
    axis.set_ylabel("spectral radius")
    axis.grid(True, which="both", alpha=0.25)
    axis.legend(loc="best", fontsize="small")
    figure.subplots_adjust(left=0.09, right=0.98, bottom=0.14, top=0.97)
    return svg_figure(figure, "spectrum", "spectral radius of the sampled loop against b/b_hat")


def eigenvalue_figure(loops: Sequence[tuple[str, np.ndarray]]) -> Markup | None:
    """The eigenvalues of each sampled loop against the unit circle."""
    if not loops:
        return None
    figure = _figure(3.3 * len(loops), 3.6)
    axes = figure.subplots(1, len(loops), squeeze=False)[0]
    circle = np.exp(1j * np.linspace(0, 2 * math.pi, 361))
    for axis, (label, matrix) in zip(axes, loops):
        with np.errstate(all="ignore"):
            values = np.linalg.eigvals(matrix) if np.all(np.isfinite(matrix)) else np.array([])
        values = np.sort_complex(np.round(values, 9))      # drawn in one order on every machine (toolchain.figures)
        radius = float(np.max(np.abs(values))) if values.size else math.inf
        axis.plot(circle.real, circle.imag, color="0.5", linewidth=0.8)
        outside = np.abs(values) >= 1
        axis.plot(values.real[~outside], values.imag[~outside], "x", color="tab:blue", markersize=5)
        axis.plot(values.real[outside], values.imag[outside], "x", color="tab:red", markersize=7)
        reach = max(1.1, min(radius * 1.05, 3.0)) if math.isfinite(radius) else 1.1
        axis.set_xlim(-reach, reach)
        axis.set_ylim(-reach, reach)
        axis.set_aspect("equal")
        axis.grid(True, alpha=0.25)
        axis.set_title("\n".join([*textwrap.wrap(label, 34), f"spectral radius {radius:.6g}"]), fontsize="small")
        axis.set_xlabel("Re z")
    axes[0].set_ylabel("Im z")
    figure.subplots_adjust(left=0.06, right=0.99, bottom=0.14, top=0.8, wspace=0.3)
    return svg_figure(figure, "eigenvalues", "eigenvalues of the sampled loops against the unit circle")


# ---------------------------------------------------------------- the simulated responses

def _columns(values) -> np.ndarray:
    """A run's signal with one column per output or input ((N,) for a single one becomes (N, 1))."""
    values = np.asarray(values, dtype=float)
    return values.reshape(len(values), -1)


def _each(values) -> tuple[float, ...]:
    """A MIMO run's tuple of per-output numbers as it is, a single-input run's number as a tuple of one."""
    return tuple(values) if isinstance(values, tuple) else (values,)


def simulation_context(analysis: Analysis | MimoAnalysis, runs: Sequence[SimulationResult | MimoSimulationResult]) -> dict:
    """The table of each run's numbers (per output for MIMO), how the runs started, the response figure."""
    plant = analysis.plant
    first = runs[0]
    simulation = plant.simulation
    listed = lambda values: ", ".join(number_text(v) for v in _each(values))
    rms = lambda run: listed(getattr(run, "tracking_rms_per_output", run.tracking_rms))
    largest = lambda run: listed(getattr(run, "tracking_max_per_output", run.tracking_max))
    table = [(run.controller, rms(run), largest(run), listed(run.final_output), listed(run.max_abs_input),
              f"{run.saturated_fraction:.1%}", "diverged" if run.diverged else "settled" if run.settled else "not settled")
             for run in runs]
    vector = (lambda text: f"({text})") if plant.is_mimo else (lambda text: text)
    start = f"y0 = {vector(listed(first.start_output))}, u0 = {vector(listed(first.start_input))}"
    return {"table": table, "duration": f"{simulation.duration:g}", "samples": first.samples,
            "reference": simulation.reference_kind, "noise": f"{simulation.noise_kind} {simulation.noise_amplitude:g}",
            "simulated_plant": simulation.plant is not None, "per_output": plant.is_mimo,
            "start": start + (f" ({first.start_note})" if first.start_note else ""),
            "figure": response_figure(analysis, runs)}


def true_derivatives(analysis: Analysis | MimoAnalysis, run) -> list[np.ndarray]:
    """Per output, y_i, y_i', ..., y_i^(r_i) of the design model at the simulated states and inputs (nominal
    parameters): the derivatives the observer estimates."""
    plant = analysis.plant
    u = _columns(run.u)
    out = []
    for row in output_rows(analysis):
        values = analysis.graph.numeric_function([*row.derivatives, row.a, *row.b], plant.states,
                                                 plant.parameters)(run.x)
        r = len(row.derivatives)
        with np.errstate(all="ignore"):
            top = values[:, r] + np.sum(values[:, r + 1:] * u, axis=1)
        out.append(np.column_stack((values[:, :r], top)))
    return out


def response_figure(analysis: Analysis | MimoAnalysis, runs: Sequence) -> Markup:
    """Per output y against y_m and r and y - y_m, per input u, and each estimated derivative against the design
    model's."""
    plant = analysis.plant
    first = runs[0]
    outputs, inputs = list(plant.outputs), [str(u) for u in plant.inputs]
    r = degrees(analysis)
    offsets = np.concatenate(([0], np.cumsum([ri + 1 for ri in r])))         # each output's estimates: r_i + 1
    panels = 2 * len(outputs) + len(inputs) + sum(r)
    figure = _figure(8, 1.8 * panels)
    axes = iter(figure.subplots(panels, 1, sharex=True, squeeze=False)[:, 0])
    used = []

    def panel(label: str):
        axis = next(axes)
        axis.set_ylabel(label, fontsize="small")
        used.append(axis)
        return axis

    colour = {run.controller: f"C{k}" for k, run in enumerate(runs)}
    for i, out in enumerate(outputs):
        axis = panel(out)
        axis.plot(*thinned(first.t, _columns(first.y_m)[:, i]), "k--", linewidth=0.9, label="reference model")
        axis.plot(*thinned(first.t, _columns(first.r)[:, i]), color="0.6", linewidth=0.8, label="command")
        error = panel(f"{out} - {out}_m")
        for run in runs:
            axis.plot(*thinned(run.t, _columns(run.y)[:, i]), color=colour[run.controller], linewidth=0.9,
                      label=run.controller)
            error.plot(*thinned(run.t, _columns(run.y)[:, i] - _columns(run.y_m)[:, i]), color=colour[run.controller],
                       linewidth=0.9)
    for j, name in enumerate(inputs):
        axis = panel(name)
        for run in runs:
            axis.plot(*thinned(run.t, _columns(run.u)[:, j]), color=colour[run.controller], linewidth=0.9)
    truth = true_derivatives(analysis, first)
    for i, out in enumerate(outputs):
        for order in range(1, r[i] + 1):
            axis = panel(f"{out}^({order})")
            axis.plot(*thinned(first.t, truth[i][:, order]), "k", linewidth=0.8,
                      label="design model's derivative at the states")
            for run in runs:
                estimates = run.derivative_estimates
                if estimates.shape[1] > offsets[i] + order:
                    axis.plot(*thinned(run.t, estimates[:, offsets[i] + order]), color=colour[run.controller],
                              linewidth=0.8)
    legend = {}
    for axis in used:
        axis.grid(True, alpha=0.3)
        legend.update(zip(*reversed(axis.get_legend_handles_labels())))
    used[-1].set_xlabel("t [s]")
    height = figure.get_figheight()
    figure.legend(list(legend.values()), list(legend), loc="upper center", ncol=min(len(legend), 4), fontsize="small",
                  frameon=False)
    figure.subplots_adjust(left=0.11, right=0.98, bottom=0.5 / height, top=1 - 0.45 / height, hspace=0.12)
    return svg_figure(figure, "response", "simulated responses")


# ---------------------------------------------------------------- the sweep

def sweep_context(result: SweepResult, nominal: SimulationResult | MimoSimulationResult) -> dict:
    """The sweep's ranges, statistics (a MIMO run's tracking rms is its largest output's), worst run and figure."""
    summary = result.to_json()
    rms = summary["tracking_rms"]
    shown = lambda v: "infinite (diverged)" if v is None else f"{v:.4g}"
    return {"runs": result.runs, "diverged": summary["diverged"], "settled": summary["settled"],
            "ranges": [(span.name, f"{span.low:g}", f"{span.high:g}") for span in result.ranges],
            "seed": result.seed, "noise": f"{result.noise_amplitude:g}", "per_output": result.plant.is_mimo,
            "rms": (shown(rms["median"]), shown(rms["p95"]), shown(rms["max"])),
            "worst": ", ".join(f"{k} = {v:.6g}" for k, v in summary["worst"]["parameters"].items()),
            "worst_run": summary["worst"]["run"], "worst_command": summary["worst"]["command"],
            "figure": sweep_figure(result, nominal)}


def sweep_figure(result: SweepResult, nominal: SimulationResult | MimoSimulationResult) -> Markup:
    """The envelopes over the runs that did not diverge, with the nominal run: a row for each output's y_i and
    y_i - y_m,i, then one for each input (y, y - y_m and u for a single-input plant)."""
    plant = result.plant
    t = np.arange(result.envelope.shape[2]) * result.design.sample_time
    bands = result.envelope if plant.is_mimo else result.envelope[..., None]          # (3, 2, N, m)
    y, y_m, u = (_columns(values) for values in (nominal.y, nominal.y_m, nominal.u))
    rows = []                                                                      # (label, band, nominal trace)
    for i, out in enumerate(plant.outputs):
        rows += [(out, bands[0, :, :, i], y[:, i]), (f"{out} - {out}_m", bands[1, :, :, i], y[:, i] - y_m[:, i])]
    for j, name in enumerate([str(s) for s in plant.inputs] if plant.is_mimo else ["u"]):
        rows.append((name, bands[2, :, :, j], u[:, j]))
    height = 2.0 * len(rows)
    figure = _figure(8, height)
    axes = figure.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    counted = result.runs - int(result.diverged.sum())
    for axis, (label, band, line) in zip(axes, rows):
        low_t, low = thinned(t, band[0])
        high_t, high = thinned(t, band[1])
        axis.fill_between(low_t, low, np.interp(low_t, high_t, high), color="tab:blue", alpha=0.3, linewidth=0,
                          label=f"envelope of {counted} runs")
        axis.plot(*thinned(nominal.t, line), color="k", linewidth=0.8, label="nominal parameters")
        axis.set_ylabel(label)
        axis.grid(True, alpha=0.3)
        axis.legend(loc="best", fontsize="x-small")
    axes[-1].set_xlabel("t [s]")
    figure.subplots_adjust(left=0.11, right=0.98, bottom=0.54 / height, top=(height - 0.12) / height, hspace=0.12)
    return svg_figure(figure, "sweep", "envelope of the sweep")


# ---------------------------------------------------------------- the generated code

def code_context(generation: Generation) -> dict:
    """The generated files, the operation counts of one step (and the paper's), the state size, the M4F size."""
    summary = generation.summary
    counts = summary["operations_per_step"]
    r = generation.design.relative_degree            # a tuple for a MIMO design: the paper counts one observer
    files = [(name, len(text.encode("utf-8")), text.count("\n"), text) for name, text in sorted(generation.files.items())]
    return {"files": files, "counts": counts, "state_bytes": summary["state_bytes"], "precision": summary["precision"],
            "paper_counts": None if isinstance(r, tuple) else (3 * r + 2, 2 * r + 3), "m4f": cortex_m4f_size(generation),
            "start_note": generation.start_note}


def cortex_m4f_size(generation: Generation) -> dict:
    """Section sizes of NAME.c built for a Cortex-M4F (arm-none-eabi-gcc, -size), or why they are not known."""
    name = generation.plant.name
    flags = [*CORTEX_M4F_FLAGS, *STRICT_FLAGS]
    command = f"arm-none-eabi-gcc {' '.join(flags)} -c {name}.c && arm-none-eabi-size {name}.o"
    if shutil.which("arm-none-eabi-gcc") is None or shutil.which("arm-none-eabi-size") is None:
        return {"command": command, "note": "not measured: arm-none-eabi-gcc (and -size) are not installed"}
    with tempfile.TemporaryDirectory(prefix="iol-gen-report-") as scratch:
        folder = Path(scratch)
        for file in (f"{name}.c", f"{name}.h"):
            (folder / file).write_text(generation.files[file], encoding="utf-8")
        try:
            subprocess.run(["arm-none-eabi-gcc", *flags, "-c", f"{name}.c", "-o", f"{name}.o"], cwd=folder,
                           check=True, capture_output=True, text=True, timeout=M4F_SECONDS)
            sizes = subprocess.run(["arm-none-eabi-size", f"{name}.o"], cwd=folder, check=True, capture_output=True,
                                   text=True, timeout=M4F_SECONDS).stdout
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            return {"command": command, "note": f"not measured: the cross compiler failed ({detail.strip()[:300]})"}
    text, data, bss = (int(v) for v in sizes.splitlines()[1].split()[:3])
    return {"command": command, "text": text, "data": data, "bss": bss}


# ---------------------------------------------------------------- provenance

def provenance_context(plant: PlantSpec, generation: Generation | None,
                       runs: Sequence[SimulationResult | MimoSimulationResult],
                       swept: SweepResult | None, sweep: SweepRequest | None, command: str | None) -> dict:
    """The plant file's name and SHA-256, the versions, and the command that reproduces each number shown."""
    import matplotlib                # slow: see the top (here for its version)
    file = shlex.quote(plant.file)
    commands = [("the analysis", f"iol-gen analyze {file} --json")]
    if generation is not None:
        force = "" if generation.design.checks.passed else " --force"
        commands.append(("the design, its checks, the generated files and their counts (summary.json)",
                         f"iol-gen generate {file} -o DIR{force} --json"))
        commands += [(f"the simulated run ({run.controller})", f"iol-gen simulate {file} --controller {run.controller} --json")
                     for run in runs]
    if swept is not None:
        words = [f"iol-gen sweep {file} --runs {swept.runs}", *(f"--param {_range_text(s)}" for s in swept.ranges),
                 f"--seed {swept.seed}"]
        if sweep.noise is not None:
            words.append(f"--noise {sweep.noise!r}")
        commands.append(("the sweep", " ".join(words + ["--json"])))
        commands.append(("the sweep's worst run", swept.reproduce_command()))
    if command:
        commands.append(("this report", command))
    return {"file": plant.file, "sha256": plant.sha256, "version": __version__,
            "libraries": f"SymPy {sp.__version__}, CasADi {casadi.__version__}, NumPy {np.__version__}, "
                         f"matplotlib {matplotlib.__version__}, Jinja2 {jinja2.__version__}",
            "changed": plant.sha256 is None,
            "commands": commands}


def _range_text(span: ParameterRange) -> str:
    """NAME=LOW:HIGH, the numbers exact (repr), as --param and --sweep-param read it."""
    return f"{span.name}={span.low!r}:{span.high!r}"


def report_command(plant: PlantSpec, output: str | Path | None, sweep: SweepRequest | None, max_steps: int) -> str:
    """The `iol-gen report` command line that makes this report."""
    words = ["iol-gen", "report", plant.file, "-o", str(output or "report.html")]
    if sweep is not None:
        words += ["--sweep-runs", str(sweep.runs), *(f"--sweep-param={_range_text(s)}" for s in sweep.parameters),
                  "--sweep-seed", str(sweep.seed)]
        if sweep.noise is not None:
            words += ["--sweep-noise", repr(sweep.noise)]
        if sweep.max_steps != MAX_SWEEP_STEPS:
            words += ["--max-sweep-steps", str(sweep.max_steps)]
    if max_steps != MAX_STEPS:
        words += ["--max-steps", str(max_steps)]
    return " ".join(map(shlex.quote, words))


# ---------------------------------------------------------------- the page

def encodable(text: str) -> str:
    """`text` with every lone surrogate written as the terminal writes it (terminal.escape): an undecodable byte of
    a file name as that byte, `\\xff`, one from the plant file's YAML (`"\\ud800"`) as `\\ud800`; the page is UTF-8."""
    return SURROGATE.sub(lambda match: terminal.escape(match.group(), keep=""), text)


def _render(**context) -> str:
    """The page from templates/report/report.html.jinja, every value autoescaped (Markup passes as it is)."""
    environment = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined, trim_blocks=True,
                                     lstrip_blocks=True, keep_trailing_newline=True)
    text = (BUILT_IN / TEMPLATE[0] / TEMPLATE[1]).read_text(encoding="utf-8")
    return environment.from_string(text).render(context)
