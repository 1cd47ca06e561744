"""The design report (toolchain.design_report, `iol-gen report`): the page without a browser (tests/
test_report_browser.py opens it in one). The HTML is read by a strict checker built on html.parser: tags
nest and close, ids are unique, every #anchor exists, nothing outside the page is referenced, every equation
is MathML of MathML Core's elements and no TeX or escaped markup shows as text. The numbers shown are those of
the stages computed independently here."""
from __future__ import annotations

import html
import re
from html.parser import HTMLParser

import numpy as np
import pytest
import sympy as sp

import toolchain
from toolchain.api import EXAMPLE_PLANT, simulate_worst
from toolchain.cli import main
from toolchain.dag import Graph
from toolchain.design_report import ANALYSIS_NAMES, MAX_DEFINITIONS, readable_expressions, unused_name
from toolchain.mathml import WRAP_CHARS, equation_rows, math_markup, terms
from toolchain.normal_form import READABLE_TREE_SIZE

from conftest import PLANTS

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}
FOREIGN = {"svg", "math"}                 # inside them a tag may close itself (<path ... />)
MATHML_CORE = set("math annotation annotation-xml maction merror mfrac mi mmultiscripts mn mo mover mpadded mphantom "
                  "mprescripts mroot mrow ms mspace msqrt mstyle msub msubsup msup mtable mtd mtext mtr munder "
                  "munderover none semantics".split())
TEX = ("\\frac", "\\begin", "\\left", "$$", "\\(", "\\[", "\\mathrm")


class StrictPage(HTMLParser):
    """Every problem of a page, one line each: nesting, ids, anchors, outside references, math, raw markup."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.problems: list[str] = []
        self.ids: list[str] = []
        self.anchors: list[str] = []
        self.maths = 0
        self.svgs = 0
        self.text: list[str] = []            # what a reader sees outside equations, figures and code
        self.doctype = None

    def handle_decl(self, decl):
        self.doctype = decl

    def handle_starttag(self, tag, attrs):
        self._attributes(tag, dict(attrs))
        if any(t in FOREIGN for t in self.stack) or tag in FOREIGN:
            if tag == "math":
                self.maths += 1
            if tag == "svg" and "svg" not in self.stack:
                self.svgs += 1
            if "math" in self.stack + [tag] and "svg" not in self.stack and tag not in MATHML_CORE:
                self.problems.append(f"<{tag}> is not MathML Core")
        if tag in ("script", "link", "iframe", "object", "embed", "base"):
            self.problems.append(f"<{tag}> in the page")
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self._attributes(tag, dict(attrs))
        if tag not in VOID and not any(t in FOREIGN for t in self.stack):
            self.problems.append(f"<{tag}/> closes itself outside svg and math")

    def handle_endtag(self, tag):
        if tag in VOID:
            self.problems.append(f"</{tag}> of a void element")
        elif not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes <{self.stack[-1] if self.stack else 'nothing'}>")
        else:
            self.stack.pop()

    def handle_data(self, data):
        if not any(t in ("math", "svg", "pre", "code", "style", "title") for t in self.stack):
            self.text.append(data)

    def _attributes(self, tag, attrs):
        if "id" in attrs:
            self.ids.append(attrs["id"])
        for name in ("href", "xlink:href", "src"):
            value = attrs.get(name)
            if value is None:
                continue
            if value.startswith("#"):
                self.anchors.append(value[1:])
            elif not value.startswith("data:"):
                self.problems.append(f"{name}={value!r} on <{tag}> points outside the page")
        if re.search(r"url\((?!#|['\"]?data:)", attrs.get("style") or ""):
            self.problems.append(f"an outside url() in the style of <{tag}>")

    def finish(self) -> list[str]:
        self.close()
        problems = list(self.problems)
        if self.doctype != "DOCTYPE html":
            problems.append(f"doctype {self.doctype!r}")
        if self.stack:
            problems.append(f"not closed: {self.stack}")
        problems += [f"id {i!r} twice" for i in sorted({i for i in self.ids if self.ids.count(i) > 1})]
        problems += [f"#{a} names no id" for a in sorted(set(self.anchors) - set(self.ids))]
        seen = html.unescape("".join(self.text))
        problems += [f"raw markup {mark!r} shown as text" for mark in ("<mi>", "<mrow", "<math", "</", *TEX)
                     if mark in seen]
        return problems


def checked(page: str) -> StrictPage:
    parser = StrictPage()
    parser.feed(page)
    problems = parser.finish()
    style = "".join(re.findall(r"<style[^>]*>(.*?)</style>", page, flags=re.DOTALL))
    problems += [f"style sheet refers outside: {m}" for m in re.findall(r"@import|url\((?!#|['\"]?data:)[^)]*\)", style)]
    assert problems == [], "\n".join(problems)
    return parser


@pytest.fixture(scope="module")
def paper():
    """The paper's plant and design (which fails two checks), its report and the generation to compare with."""
    plant = toolchain.load_plant(PLANTS / "third_order.yaml")
    analysis = toolchain.analyze(plant)
    return plant, toolchain.report(plant, analysis=analysis), toolchain.generate(plant, analysis=analysis, force=True)


@pytest.fixture(scope="module")
def spring():
    return toolchain.report(toolchain.plant_from_dict(EXAMPLE_PLANT))


def test_the_page_is_strict_html_with_every_section_in_order(paper):
    _, page, _ = paper
    parser = checked(page.html)
    assert page.sections == ("plant", "analysis", "design", "checks", "simulation", "code", "provenance")
    at = [page.html.index(f'<section id="{key}">') for key in page.sections]
    assert at == sorted(at)
    assert set(page.sections) <= set(parser.anchors)            # the table of contents links each
    assert parser.svgs == 3 and parser.maths >= 10
    assert "@media print" in page.html


def test_nothing_outside_the_page_is_referenced(paper, spring):
    for page in (paper[1], spring):
        assert not re.search(r"<(script|link|iframe|img)\b", page.html)
        assert not re.search(r"(src|href)\s*=\s*[\"'](?!#|data:)", page.html)
        assert "http://" not in re.sub(r'xmlns(:\w+)?="[^"]*"', "", page.html)       # SVG namespaces only
        assert "https://" not in page.html


def test_a_failing_design_shows_its_failures_first(paper):
    plant, page, generation = paper
    failures = generation.checks.failures
    assert len(failures) == 2 and page.failures == failures
    banner = page.html.index('id="failures"')
    assert banner < page.html.index('id="contents"') < page.html.index('id="plant"')
    for failure in failures:
        assert failure in html.unescape(page.html[banner:page.html.index('id="contents"')])
    assert "--force" in page.html                     # the command that reproduces the design says so
    checks = page.html[page.html.index('<section id="checks">'):page.html.index('<section id="simulation">')]
    verdicts = re.findall(r'<tr><td>(\d)\. [^<]*</td><td class="status-(\w+)">', checks)
    assert verdicts == [("1", "passed"), ("2", "failed"), ("3", "failed"), ("4", "passed")]   # the nominal and plant loops


def test_the_numbers_are_those_of_the_stages(paper):
    plant, page, generation = paper
    text = page.html
    design = generation.design
    assert "<strong>r = 2</strong>" in text
    assert math_markup(3 * sp.Symbol("x2") ** 2 + 1) in text                       # b(x), the corrected Eq. (28)
    assert f"<td class=\"num\">{design.b_hat:g}</td>" in text
    assert f"d = {design.tdc_delay_samples} samples" in text and "ds = 1 sample<" in text
    summary = generation.summary
    counts = summary["operations_per_step"]
    assert f"One step: {counts['additions']} additions, {counts['multiplications']} multiplications" in text
    assert f"State: {summary['state_bytes']} bytes" in text
    assert plant.sha256 in text and toolchain.__version__ in text
    assert "(29)" in text and "(30)" in text
    run = toolchain.simulate(plant, analysis=generation.analysis)
    assert f"<td class=\"num\">{run.tracking_rms:.6g}</td>" in text


def test_a_plant_without_a_design_gets_the_analysis_and_says_what_is_missing():
    data = {key: value for key, value in EXAMPLE_PLANT.items() if key != "design"}
    page = toolchain.report(toolchain.plant_from_dict(data), sweep_runs=4)
    checked(page.html)
    assert page.sections == ("plant", "analysis", "provenance") and page.failures == ()
    assert any("no design block" in item for item in page.missing)
    assert any(item.startswith("Sweep: not run") for item in page.missing)
    assert 'id="missing"' in page.html and "no design block" in page.html
    assert "<strong>r = 2</strong>" in page.html


def test_a_plant_whose_input_never_reaches_the_output():
    data = {**EXAMPLE_PLANT, "f": ["-p", "-v"], "g": [0, 1]}             # p' = -p: u never reaches y = p
    page = toolchain.report(toolchain.plant_from_dict(data))
    checked(page.html)
    assert page.sections == ("plant", "analysis", "provenance")
    assert any("never reaches the output" in item for item in page.missing)
    assert "Relative degree: none" in page.html


def test_a_passing_design_has_no_failure_banner_and_the_same_page_twice(spring):
    checked(spring.html)
    assert spring.failures == () and 'id="failures"' not in spring.html
    assert toolchain.report(toolchain.plant_from_dict(EXAMPLE_PLANT)).html == spring.html   # deterministic


def test_text_from_the_plant_file_is_escaped(tmp_path):
    description = '<script>alert("x") & <img src="http://example.com/a.png"> <style>'          # shown as text
    page = toolchain.report(toolchain.plant_from_dict({**EXAMPLE_PLANT, "description": description}, file=str(
        tmp_path / "a <b>.yaml")), duration=0.2)
    checked(page.html)
    assert description in html.unescape(page.html) and description not in page.html
    assert "a <b>.yaml" in html.unescape(page.html) and "a <b>.yaml" not in page.html


def test_a_loop_that_diverges_is_reported_as_diverged():
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    page = toolchain.report(plant, tdc_b_hat=0.05, duration=1.0)     # b/b_hat = 10: far outside the stable range
    checked(page.html)
    run = toolchain.simulate(plant, tdc_b_hat=0.05, duration=1.0)
    assert run.diverged and page.failures
    assert '<tr><td>tdo</td>' in page.html and '<td class="status-failed">diverged</td>' in page.html
    assert page.html.index('id="failures"') < page.html.index('id="contents"')


def test_a_sweep_adds_its_envelope():
    plant = toolchain.plant_from_dict(EXAMPLE_PLANT)
    page = toolchain.report(plant, sweep_runs=8, sweep_parameters={"m": (1.5, 2.5)}, workers=1, duration=0.5)
    parser = checked(page.html)
    assert "sweep" in page.sections and parser.svgs == 4
    result = toolchain.sweep(plant, runs=8, parameters={"m": (1.5, 2.5)}, workers=1, duration=0.5)
    assert result.reproduce_command() in html.unescape(page.html)
    assert "--sweep-runs 8 --sweep-param=m=1.5:2.5" in page.html


def test_the_comparison_controllers_the_file_defines_are_simulated():
    page = toolchain.report(toolchain.load_plant(PLANTS / "pneumatic_servo.yaml"), duration=0.2)
    checked(page.html)
    for controller in ("tdo", "numdiff", "pid"):
        assert f"<tr><td>{controller}</td>" in page.html
        assert f"--controller {controller} --json" in page.html


def test_long_sums_are_wrapped_and_keep_every_term():
    x = sp.symbols("x1:31")
    expr = sum((k + 1) * xk ** 2 for k, xk in enumerate(x))
    rows = equation_rows("<mi>y</mi>", expr)
    assert len(rows) > 1
    widths = [len(str(term)) for term in expr.as_ordered_terms()]
    assert len(rows) >= sum(widths) // WRAP_CHARS
    shown = "".join(rows)
    assert all(part[1] in shown for part in terms(expr))
    assert shown.count("<mo>+</mo>") == len(x) - 1


def test_shared_subexpressions_stand_for_the_expressions():
    """Both ways (sympy.cse for readable sizes, the DAG's own sharing for huge ones) give definitions that,
    substituted back, are the expressions."""
    x1, x2 = sp.symbols("x1 x2")
    graph = Graph()
    medium = graph.from_sympy(sum(sp.sin(x1 + x2) ** k * sp.exp(x1 * x2 + k) / (x1 ** 2 + k) for k in range(1, 9)))
    node = graph.from_sympy(x1 * x2 + sp.sin(x1))
    for _ in range(14):                                           # a tree of some 30,000 nodes, a DAG of 60
        node = graph.mul(graph.add(node, graph.symbol(x1)), graph.add(node, graph.symbol(x2)))
    points = np.random.default_rng(1).uniform(-0.5, 0.5, (5, 2))
    for roots in ([medium], [medium, node]):
        shown = readable_expressions(graph, roots, {"x1": x1, "x2": x2})
        assert shown.definitions and not shown.omitted
        exact = graph.numeric_function(roots, (x1, x2), {})(points)
        for point, values in zip(points, exact):
            known = {x1: point[0], x2: point[1]}
            for symbol, value in shown.definitions:           # each uses only those before it
                known[symbol] = float(value.evalf(subs=known))
            mine = [float(e.evalf(subs=known)) for e in shown.expressions]
            assert mine == pytest.approx(list(values), rel=1e-12)
    assert MAX_DEFINITIONS >= 14


def test_a_plant_whose_derivatives_are_too_large_to_write_out_gets_them_shared():
    """A chain x_i' = x_(i+1) + sin(x_i) x_(i+1)^2: a(x) is a tree of some 900,000 nodes, printed from the DAG."""
    n = 7
    plant = toolchain.plant_from_dict({
        "name": "chain", "states": [f"x{i}" for i in range(1, n + 1)], "inputs": ["u"], "outputs": ["y"],
        "f": [f"x{i + 1} + sin(x{i})*x{i + 1}**2" for i in range(1, n)] + ["-x1"], "g": [0] * (n - 1) + [1],
        "h": ["x1"]})
    analysis = toolchain.analyze(plant)
    assert analysis.graph.tree_size(analysis.a) > 100 * READABLE_TREE_SIZE
    page = toolchain.report(plant, analysis=analysis)
    checked(page.html)
    definitions = re.findall(r"<mtr><mtd><msub><mi>&#964;</mi><mi>(\d+)</mi></msub></mtd><mtd><mo>=</mo>", page.html)
    assert 0 < len(definitions) <= MAX_DEFINITIONS and definitions == [str(k) for k in range(1, len(definitions) + 1)]


def test_command_line(tmp_path, capsys):
    out = tmp_path / "page.html"
    assert main(["report", str(PLANTS / "third_order_tuned.yaml"), "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    checked(out.read_text(encoding="utf-8"))


@pytest.mark.parametrize("arguments, message", [
    (["MISSING.yaml", "-o", "OUT"], "MISSING.yaml"),
    ([str(PLANTS / "third_order.yaml"), "-o", str(PLANTS / "third_order.yaml")], "--output"),
    ([str(PLANTS / "third_order.yaml"), "-o", "OUT", "--sweep-param", "x1=0:1"], "--sweep-runs"),
    ([str(PLANTS / "third_order.yaml"), "-o", "OUT", "--sweep-runs", "4", "--sweep-param", "nope=0:1"], "nope"),
    ([str(PLANTS / "third_order.yaml"), "-o", "NOFOLDER/deeper/OUT"], "NOFOLDER"),
])
def test_user_errors_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, arguments, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "NOFOLDER").write_text("a file, not a folder")
    assert main(["report", *arguments]) == 2
    error = capsys.readouterr().err
    assert error.startswith("iol-gen: error: ") and error.count("\n") == 1 and message in error
    assert not (tmp_path / "OUT").exists()


# ---------------------------------------------------------------- MIMO plants

@pytest.fixture(scope="module")
def arm():
    plant = toolchain.load_plant(PLANTS / "two_link_arm.yaml")
    analysis = toolchain.analyze(plant)
    return plant, analysis, toolchain.report(plant, analysis=analysis)


def test_a_mimo_report_has_every_section_and_the_vector_numbers(arm):
    plant, analysis, page = arm
    checked(page.html)
    assert page.sections == ("plant", "analysis", "design", "checks", "simulation", "code", "provenance")
    assert "Vector relative degree <strong>r = (2, 2)</strong>" in page.html
    generation = toolchain.generate(plant, analysis=analysis, force=True)
    for row in generation.design.b_hat:
        for value in row:
            assert f"<mn>{value:.6g}</mn>" in page.html                   # B_hat, as a matrix
    run = toolchain.simulate(plant, analysis=analysis)
    assert f"<td class=\"num\">{', '.join(f'{v:.6g}' for v in run.tracking_rms_per_output)}</td>" in page.html
    assert "(29)" in page.html and "(30)" in page.html
    assert page.failures == generation.checks.failures


def test_a_mimo_report_shows_the_checks_margins_and_noise_gains_per_input(arm):
    plant, analysis, page = arm
    checks = toolchain.generate(plant, analysis=analysis, force=True).design.checks      # computed apart
    part = html.unescape(page.html[page.html.index('<section id="checks">'):page.html.index('<section id="simulation">')])
    assert "not computed" not in part.lower()
    factor = lambda value, limited: f'<td class="num">{"at least " if limited else ""}{value:.4g}</td>'
    margin = lambda m: factor(m.down, m.down_to_scan_limit) + factor(m.up, m.up_to_scan_limit)
    per_input = lambda values: ", ".join(f"{u} {v:.6g}" for u, v in zip(plant.inputs, values))
    assert checks.b_margin is not None and checks.b_margin_method == "shared law" and len(checks.plant_loops) == 2
    assert (f"<tr><td>the nominal loop over the check region ({checks.b_margin_method})</td>{margin(checks.b_margin)}"
            "</tr>") in part
    for loop in checks.plant_loops:
        assert loop.margin is not None and len(loop.noise_to_inputs) == len(plant.inputs)
        assert f"<tr><td>the loop around the plant at the {loop.label}</td>{margin(loop.margin)}</tr>" in part
        intervals = ", ".join(f"({lo:.4g}, {hi:.4g})" for lo, hi in loop.stable_gain_intervals)
        assert f'<td>{intervals}</td><td class="num">{per_input(loop.noise_to_inputs)}</td></tr>' in part
    assert f"<p>The smallest factor: {checks.margin:.6g}.</p>" in part
    assert checks.margin == min(m.smallest for m in (checks.b_margin, *(loop.margin for loop in checks.plant_loops)))
    noise = " ".join(part[part.index("<h3>Noise to input</h3>"):].split())
    assert all(np.isfinite(checks.noise_to_input)) and all(np.isfinite(checks.noise_to_input_at_b_hat))
    assert f"the largest over the loops around the plant: {per_input(checks.noise_to_input)};" in noise
    assert f"at b(x) = B_hat: {per_input(checks.noise_to_input_at_b_hat)};" in noise
    assert checks.noise_to_input == tuple(max(gains) for gains in zip(*(l.noise_to_inputs for l in checks.plant_loops)))


def test_a_failing_mimo_design_names_the_checks_it_fails(arm):
    plant, analysis, _ = arm
    page = toolchain.report(plant, analysis=analysis, tdc_b_hat=[[0.5, 0.0], [0.0, 0.5]], duration=0.5)
    checked(page.html)
    assert page.failures and page.html.index('id="failures"') < page.html.index('id="contents"')
    checks = page.html[page.html.index('<section id="checks">'):page.html.index('<section id="simulation">')]
    verdicts = re.findall(r'<tr><td>(\d)\. [^<]*</td><td class="status-(\w+)">', checks)
    assert verdicts == [("1", "passed"), ("2", "failed"), ("3", "failed"), ("4", "passed")]


def test_shared_subexpressions_take_no_name_of_the_plant(arm):
    plant, _, page = arm
    assert {"tau1", "tau2"} <= {str(u) for u in plant.inputs}
    assert unused_name(plant, *ANALYSIS_NAMES) != "tau"
    defined = set(re.findall(r"<mtr><mtd><msub><mi>([^<]+)</mi><mi>\d+</mi></msub></mtd><mtd><mo>=</mo>", page.html))
    assert defined == {"&#963;", "&#968;"}               # sigma_k in the plant, psi_k in the analysis; no tau_k


def test_a_mimo_plant_whose_decoupling_matrix_is_singular_gets_the_analysis():
    page = toolchain.report(toolchain.load_plant(PLANTS / "unicycle.yaml"))
    checked(page.html)
    assert page.sections == ("plant", "analysis", "provenance")
    assert any("singular at the operating point" in item for item in page.missing)


def test_a_mimo_sweep_has_a_row_per_output_and_per_input(arm):
    plant, analysis, without = arm
    ranges = {"m2": (1.0, 2.0), "I2": (0.0075, 0.01875)}
    sweep = dict(runs=4, parameters=ranges, workers=1, duration=0.3)
    page = toolchain.report(plant, analysis=analysis, sweep_runs=4, sweep_parameters=ranges, workers=1, duration=0.3)
    parser = checked(page.html)
    assert "sweep" in page.sections and parser.svgs == checked(without.html).svgs + 1
    text = html.unescape(page.html[page.html.index('<section id="sweep">'):page.html.index('<section id="code">')])
    figure = text[text.index("<svg"):text.index("</svg>")]
    assert len(re.findall(r'<g id="sweep-axes_\d+"', figure)) == 2 * len(plant.outputs) + len(plant.inputs)
    for label in (*plant.outputs, *(f"{y} - {y}_m" for y in plant.outputs), *map(str, plant.inputs)):
        assert f">{label}<" in figure
    result = toolchain.sweep(plant, analysis=analysis, **sweep)
    again = simulate_worst(result, analysis=analysis)                    # sample by sample, each output's rms
    assert max(again.tracking_rms_per_output) == pytest.approx(float(np.max(result.tracking_rms)), rel=1e-9)
    assert f"largest over the outputs): median" in text and f"largest {np.max(result.tracking_rms):.4g}." in text
    assert f"The worst run ({result.worst}):" in text and result.reproduce_command() in text
    assert ", ".join(f"{k} = {v:.6g}" for k, v in result.worst_parameters().items()) in text
    assert "--sweep-runs 4 --sweep-param=m2=1.0:2.0 --sweep-param=I2=0.0075:0.01875" in page.html   # provenance
