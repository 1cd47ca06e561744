"""Snapshots of every plant's outputs: a move of code that changes any of them fails here (issue 22, point 4).

For each plants/NAME.yaml, tests/snapshots/NAME/ holds what the CLI printed, run in-process from the
repository's root with the plant file as `plants/NAME.yaml`:

- analyze.json, analyze_text.json: `iol-gen analyze PLANT --json` and `iol-gen analyze PLANT`;
- simulate.json: `iol-gen simulate PLANT --json --duration D`, D = SIMULATED_SAMPLES sample times;
- verify.json: `iol-gen verify PLANT --json` (the simulation block's whole run; verify has no --duration);
- report.json: `iol-gen report PLANT -o OUT/NAME.html`, the page's sections as text (`page_sections`).

simulate and verify are snapshotted for the plants with a design and a simulation block; a plant the
command refuses gets its message and exit code (plants/unicycle.yaml: exit 2). Each file holds the
command, its exit code, its stdout (the JSON object, or the text's lines) and its stderr's lines.

Compared as the project compares figures (toolchain.figures.differences: floats to 1e-8 relative, or
both within 1e-12 of 0; keys, strings, counts and verdicts exactly). Text is compared exactly: it prints its
figures to 4-6 significant digits. What differs between machines is written the same way everywhere:
- the temporary output folder as OUT, and the progress lines a run longer than 2 s prints left out;
- in verify.json, a u error within its tolerance as "within tolerance_c" ("_python"): rounding noise of
  the C compiler and, for a MIMO plant, of the BLAS kernel (`_verify_normalised`);
- in a text, a number in e-notation within 1e-12 of 0 as 0: a residue of Newton's method or least squares
  that is 0 in exact arithmetic (`_noise_as_zero`);
- in the report, the SVG figures as "[figure]", the versions and the Cortex-M4F sizes (measured only where
  arm-none-eabi-gcc is installed) left out, its summary.json compared as JSON and its size in bytes not
  (`page_sections`).
They pass with numpy's OpenBLAS on other kernels too (OPENBLAS_CORETYPE=Prescott, =Sandybridge).

Regenerate after a change that is meant to change an output (and review `git diff tests/snapshots`):

    make snapshots        # or: .venv/bin/python -m tests.test_snapshots [NAME ...]
"""
from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
import sys
import tempfile
from html import unescape
from html.parser import HTMLParser
from pathlib import Path

import pytest
import yaml

from toolchain.cli import main
from toolchain.figures import FIGURE_FLOOR, differences, settled

ROOT = Path(__file__).resolve().parent.parent
SNAPSHOTS = ROOT / "tests" / "snapshots"
PLANTS = sorted(path.stem for path in (ROOT / "plants").glob("*.yaml"))
SIMULATED_SAMPLES = 300
OUT = "OUT"                       # the temporary output folder, as the snapshots write it
PROGRESS = re.compile(r"iol-gen: .+: \d+% after \d+ s$")   # a long run's progress, printed by wall time


def plant_file(name: str) -> dict:
    """The plant file's YAML, as data."""
    return yaml.safe_load((ROOT / "plants" / f"{name}.yaml").read_text(encoding="utf-8"))


def commands(name: str, plant: str | None = None) -> dict[str, list[str]]:
    """The snapshotted commands of plant `name`, by snapshot name (the output folder written as OUT), run on
    plants/NAME.yaml or on `plant`, a file in its place."""
    plant = plant or f"plants/{name}.yaml"
    listed = {"analyze": ["analyze", plant, "--json"], "analyze_text": ["analyze", plant]}
    data = plant_file(name)
    if "design" in data and "simulation" in data:
        duration = SIMULATED_SAMPLES * float(data["design"]["sample_time"])
        listed["simulate"] = ["simulate", plant, "--json", "--duration", repr(duration)]
        listed["verify"] = ["verify", plant, "--json"]
    listed["report"] = ["report", plant, "-o", f"{OUT}/{name}.html"]
    return listed


def run(argv: list[str]) -> tuple[int, str, str, dict[str, str]]:
    """`iol-gen ARGV` in this process from the repository's root, OUT a fresh temporary folder: the exit
    code, stdout, stderr and the HTML pages written to OUT, by name (the folder's path written as OUT)."""
    with tempfile.TemporaryDirectory(prefix="iol-gen-snapshot-") as scratch, contextlib.chdir(ROOT):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([word.replace(OUT, scratch) for word in argv])
        pages = {path.name: path.read_text(encoding="utf-8").replace(scratch, OUT)
                 for path in Path(scratch).glob("*.html")}
        return code, out.getvalue().replace(scratch, OUT), err.getvalue().replace(scratch, OUT), pages


def snapshot(name: str, command: str, plant: str | None = None) -> dict:
    """What the snapshot file of `command` on plant `name` holds, made fresh (on `plant` in its place)."""
    argv = commands(name, plant)[command]
    code, stdout, stderr, pages = run(argv)
    document = {"command": " ".join(["iol-gen", *argv]), "exit_code": code,
                "stdout": json.loads(stdout) if "--json" in argv and code in (0, 1) else stdout.splitlines(),
                "stderr": [line for line in stderr.splitlines() if not PROGRESS.match(line)]}
    if command == "report" and code == 0:
        document["sections"] = page_sections(pages[f"{name}.html"])
    return normalised(command, document)


def normalised(command: str, document: dict) -> dict:
    """`document` with what differs between machines written the same way everywhere (module docstring)."""
    if command == "verify" and isinstance(document["stdout"], dict):
        document["stdout"] = _verify_normalised(document["stdout"])
    return _noise_as_zero(document)


def _verify_normalised(result: dict) -> dict:
    """A verify result with each u error within its tolerance written "within tolerance_c" ("_python"): rounding
    noise that moves with the C compiler and, for a MIMO plant, with the BLAS kernel (two_link_arm: 2.748e-12
    here, 2.716e-12 with OPENBLAS_CORETYPE=Sandybridge). A MIMO result's top level is within where each
    channel is within its own tolerance. An error beyond its tolerance stays a figure."""
    result = dict(result)
    channels = [_verify_normalised(channel) for channel in result.get("channels", [])]
    for code in ("c", "python"):
        error, tolerance = result.get(f"max_abs_u_error_{code}"), result.get(f"tolerance_{code}")
        within = f"within tolerance_{code}"
        if (isinstance(error, float) and isinstance(tolerance, float) and error <= tolerance) or \
                (error is not None and tolerance is None and channels
                 and all(channel.get(f"max_abs_u_error_{code}") == within for channel in channels)):
            result[f"max_abs_u_error_{code}"] = within
    if channels:
        result["channels"] = channels
    return result


NOISE = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d*)?e-\d+(?![\w.])")


def _noise_as_zero(value):
    """`value` with every number a text writes in e-notation within FIGURE_FLOOR of 0 written as 0: a residue
    that is 0 in exact arithmetic, its digits the BLAS kernel's (the report's u0 = (6.00863, 3.21865e-16) of
    two_link_arm, 3.40879e-16 with OPENBLAS_CORETYPE=Sandybridge). Figures in JSON are compared as figures."""
    if isinstance(value, str):
        return NOISE.sub(lambda match: "0" if abs(float(match.group())) <= FIGURE_FLOOR else match.group(), value)
    if isinstance(value, dict):
        return {key: _noise_as_zero(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_noise_as_zero(item) for item in value]
    return value


# ---------------------------------------------------------------- the report's sections as text

BLOCKS = {"p", "li", "tr", "h1", "h2", "h3", "h4", "figcaption", "summary", "div", "table", "ol", "ul", "figure",
          "details", "section", "header", "nav", "pre", "br"}
CELLS = {"td", "th"}
MATH_LAYOUT = {"msub", "msup", "msubsup", "mfrac", "mover", "munder", "munderover", "msqrt", "mroot", "mtable",
               "mtr", "mtd", "mfenced"}


class SectionText(HTMLParser):
    """The text of a report page by section (`<section id=...>`, the header as "header"): one line per block
    (a paragraph, a list item, a table row with its cells joined by " | "), a <pre> kept line by line, an SVG
    figure as "[figure]", MathML as its tokens with its layout elements spelt out (msub(x, 1))."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.sections: dict[str, list[str]] = {}
        self.current: list[str] | None = None
        self.line: list[str] = []
        self.skip = 0                           # inside <svg>, <style>, <head>
        self.pre = 0
        self.math: list[list[str]] = []         # a stack of MathML layout elements' children

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if self.skip or tag in ("style", "head", "svg"):
            self.skip += tag in ("style", "head", "svg")
            if tag == "svg" and self.skip == 1:
                self.text("[figure]")
            return
        if tag in ("section", "header", "nav"):
            self.current = self.sections.setdefault(dict(attrs).get("id") or tag, [])
        if tag in MATH_LAYOUT | {"math", "mrow"}:
            self.math.append([])
        elif tag in BLOCKS:
            self.end_line()
        elif tag in CELLS and self.line:
            self.line.append(" | ")
        self.pre += tag == "pre"

    def handle_endtag(self, tag: str) -> None:
        if self.skip:
            self.skip -= tag in ("style", "head", "svg")
            return
        if tag in MATH_LAYOUT | {"math", "mrow"} and self.math:
            parts = self.math.pop()
            joined = " ".join(part for part in parts if part)
            self.text(f"{tag}({', '.join(parts)})" if tag in MATH_LAYOUT else f"[{joined}]" if tag == "math"
                      else f"({joined})" if len(parts) > 1 else joined)
        elif tag in BLOCKS:
            self.end_line()
        self.pre -= tag == "pre"
        if tag in ("section", "header", "nav"):
            self.current = None

    def handle_data(self, data: str) -> None:
        if self.skip:
            return
        if self.pre:
            lines = data.split("\n")
            for i, piece in enumerate(lines):
                self.line.append(piece)
                if i < len(lines) - 1:
                    self.end_line(keep_blank=True)
            return
        if data.strip():
            self.text(" ".join(data.split()))
        elif data and self.line and not self.math:
            self.line.append(" ")

    def text(self, piece: str) -> None:
        if self.math:
            self.math[-1].append(piece)
        else:
            if self.line and not self.line[-1].endswith((" ", "(")) and not piece.startswith((" ", ",", ".", ")", ":", ";")):
                self.line.append(" ")
            self.line.append(piece)

    def end_line(self, keep_blank: bool = False) -> None:
        line = "".join(self.line) if self.pre else " ".join("".join(self.line).split())
        if self.current is not None and (line or keep_blank):
            self.current.append(line)
        self.line = []


SUMMARY = re.compile(r"<details><summary><code>summary\.json</code></summary>\s*<pre>(.*?)</pre>", re.DOTALL)
SUMMARY_BYTES = re.compile(r"(<tr><td><code>summary\.json</code></td><td class=\"num\">)\d+(</td>)")


def page_sections(html: str) -> dict[str, list[str] | dict]:
    """The report page's sections as lines of text, and the summary.json it shows as JSON (its figures compared
    as figures, its size in bytes not: a figure's last digit may differ); what differs between machines
    normalised (module docstring): the versions, the Cortex-M4F sizes."""
    summary = SUMMARY.search(html)
    if summary:
        html = html[:summary.start(1)] + "[summary.json: below]" + html[summary.end(1):]
    html = SUMMARY_BYTES.sub(r"\1(not compared)\2", html)
    parser = SectionText()
    parser.feed(html)
    parser.close()
    sections: dict = parser.sections
    if summary:
        sections["summary.json"] = {key: value for key, value in json.loads(unescape(summary.group(1))).items()
                                    if key != "iol_gen_version"}
    sections["header"] = [re.sub(r", iol-gen \S+\.$", ".", line) for line in sections["header"]]
    if "provenance" in sections:
        sections["provenance"] = [line for line in sections["provenance"]
                                  if not line.startswith(("iol-gen |", "libraries |"))]
    if "code" in sections:
        sections["code"] = [re.sub(r"^Cortex-M4F: .*", "Cortex-M4F: (not compared)", line) for line in sections["code"]]
    return sections


# ---------------------------------------------------------------- the tests

CASES = [(name, command) for name in PLANTS for command in commands(name)]


def path_of(name: str, command: str) -> Path:
    """The snapshot file of `command` on plant `name`."""
    return SNAPSHOTS / name / f"{command}.json"


def dumped(document: dict) -> str:
    """A snapshot file's text."""
    return json.dumps(document, indent=2, ensure_ascii=False) + "\n"


@pytest.mark.parametrize("name, command", CASES, ids=[f"{name}-{command}" for name, command in CASES])
def test_snapshot(name: str, command: str):
    path = path_of(name, command)
    assert path.exists(), f"{path.relative_to(ROOT)} is missing: make snapshots"
    old = json.loads(path.read_text(encoding="utf-8"))
    new = snapshot(name, command)
    found = differences(old, new)
    assert not found, (f"{new['command']}: the output differs from {path.relative_to(ROOT)} "
                       f"(make snapshots rewrites it):\n  " + "\n  ".join(found[:40]))


OUTPUTS = ("exit_code", "stdout", "stderr")


def test_every_snapshot_is_a_case():
    """No stale snapshot file lies around for a plant or command that is no longer snapshotted."""
    files = {path.relative_to(SNAPSHOTS).as_posix() for path in SNAPSHOTS.glob("*/*.json")}
    assert files == {f"{name}/{command}.json" for name, command in CASES}


@pytest.mark.parametrize("wider, caught", [
    (False, []), (True, ["stdout.max_abs_input", "stdout.tracking_max", "stdout.tracking_rms"])])
def test_a_changed_constant_is_caught(tmp_path, wider: bool, caught: list[str]):
    """A copy of tank_level.yaml gives its snapshot's simulate output; with the lower tank's cross-section A2
    wider by 1e-6 relative, three figures of the run differ beyond the figures' tolerance."""
    text = (ROOT / "plants" / "tank_level.yaml").read_text(encoding="utf-8")
    assert "\n  A2: 0.02 " in text
    copy = tmp_path / "tank_level.yaml"
    copy.write_text(text.replace("\n  A2: 0.02 ", "\n  A2: 0.02000002 ") if wider else text, encoding="utf-8")
    old = json.loads(path_of("tank_level", "simulate").read_text(encoding="utf-8"))
    new = snapshot("tank_level", "simulate", str(copy))
    found = differences({key: old[key] for key in OUTPUTS}, {key: new[key] for key in OUTPUTS})
    assert [line.split(":")[0] for line in found] == caught


def update(names: list[str]) -> None:
    """Rewrite the snapshot files of the plants `names` (every plant when empty; then the folders of plants
    no longer in plants/ are removed), each file atomically, with the figures it holds where the fresh ones
    agree with them (toolchain.figures.settled): regenerated on another machine, a file changes no byte
    unless an output really changed."""
    unknown = sorted(set(names) - set(PLANTS))
    if unknown:
        print(f"tests.test_snapshots: no plants/{unknown[0]}.yaml (the plants: {', '.join(PLANTS)})", file=sys.stderr)
        sys.exit(2)
    if not names:
        for folder in SNAPSHOTS.glob("*/"):
            if folder.name not in PLANTS:
                shutil.rmtree(folder)
    for name in names or PLANTS:
        folder = SNAPSHOTS / name
        folder.mkdir(parents=True, exist_ok=True)
        wanted = commands(name)
        for stale in folder.glob("*.json"):
            if stale.stem not in wanted:
                stale.unlink()
        for command in wanted:
            path = path_of(name, command)
            partial = path.with_suffix(".json.partial")
            fresh = snapshot(name, command)
            if path.exists():                   # figures that agree keep their digits: no byte changes for nothing
                fresh = settled(json.loads(path.read_text(encoding="utf-8")), fresh)
            partial.write_text(dumped(fresh), encoding="utf-8")
            partial.replace(path)
            print(path.relative_to(ROOT), file=sys.stderr)


if __name__ == "__main__":
    update(sys.argv[1:])
