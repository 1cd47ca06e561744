"""No string from outside reaches the generated text unescaped, in C, Python or JSON: the plant
file's name and folder (any bytes the file system takes, including `*/`, triple quotes, newlines,
backslash sequences and bytes that are not UTF-8), the --templates folder, the plant's description
and the environment. Each generated C file compiles under the strict flags and defines only what a
clean one defines; each Python module imports with no output and no file written and defines what
a clean one defines; summary.json parses and names the file's original bytes.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from toolchain.analysis import Analysis
from toolchain.lower import printable_file_name
from toolchain.pipeline import generate, load_and_analyze
from toolchain.render import BUILT_IN
from toolchain.spec import load_plant

from conftest import PLANTS
from test_codegen import C_FLAGS, GCC, NM

needs_tools = pytest.mark.skipif(GCC is None or NM is None, reason="gcc or nm not installed")

ATTACKS = [
    "*/ int injected; /*.yaml",                              # ends the C comment, declares a global
    '"""\nimport os; os.system("touch pwned")\n""".yaml',    # ends the docstring, runs on import
    "\\N{bad} \\x \\u12.yaml",                               # a SyntaxError in a plain docstring
    "\udcff\udcfe.yaml",                                     # bytes that are not UTF-8
    "%2A%2F ??/ \r\t\x0b\x1b[2J # {{ spec }} {% raw %}.yaml",
]
# The description is read but never printed: with everything above in it, the code is unchanged.
PLANT_TEXT = yaml.safe_dump({**yaml.safe_load((PLANTS / "third_order.yaml").read_text()),
                             "description": " ".join(ATTACKS[:3]) + " */ /* \\"}, sort_keys=False)
NAME = "third_order"

IMPORT_CHECK = """\
import contextlib, importlib.util, io, json, sys
report = []
for path in sys.argv[1:]:
    output = io.StringIO()
    with contextlib.redirect_stdout(output), contextlib.redirect_stderr(output):
        spec = importlib.util.spec_from_file_location("controller", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    report.append({"printed": output.getvalue(), "doc": module.__doc__,
                   "names": sorted(n for n in vars(module) if not n.startswith("__"))})
print(json.dumps(report))
"""


@dataclass(frozen=True)
class Clean:
    """The plant read from plant.yaml in a plain folder: what every other name is compared with."""
    analysis: Analysis = field(repr=False)
    files: dict[str, str] = field(repr=False)          # generated
    symbols: list[tuple[str, str]] = field(repr=False)  # defined by the compiled C
    module: dict = field(repr=False)                    # what importing the Python prints and defines


@pytest.fixture(scope="module")
def clean() -> Clean:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "plant.yaml"
        path.write_text(PLANT_TEXT)
        plant, analysis = load_and_analyze(path)
        assert plant.description.startswith(ATTACKS[0])
        files = generate(plant, analysis, force=True).files
        module, = imported([write(files, Path(folder) / "out")])
        return Clean(analysis, files, symbols(files, Path(folder)), module)


def write(files: dict[str, str], folder: Path) -> Path:
    folder.mkdir(parents=True)
    for name, text in files.items():
        (folder / name).write_text(text, encoding="ascii")          # every generated file is ASCII
    return folder / f"{NAME}.py"


def symbols(files: dict[str, str], folder: Path) -> list[tuple[str, str]]:
    """(kind, name) of every symbol the C file defines, compiled with the strict flags."""
    source = write(files, folder / "c").with_suffix(".c")
    obj = source.with_suffix(".o")
    subprocess.run([GCC, *C_FLAGS, "-O2", "-c", str(source), "-o", str(obj)], check=True,
                   capture_output=True, text=True)
    listing = subprocess.run([NM, "--defined-only", str(obj)], check=True, capture_output=True, text=True)
    return sorted(tuple(line.split()[-2:]) for line in listing.stdout.splitlines()
                  if not line.split()[-1].startswith(".L"))


def imported(paths: list[Path]) -> list[dict]:
    """What importing each module prints and defines, in a fresh interpreter in an empty folder."""
    with tempfile.TemporaryDirectory() as empty:
        result = subprocess.run([sys.executable, "-I", "-B", "-c", IMPORT_CHECK, *map(str, paths)],
                                cwd=empty, capture_output=True, text=True, check=True)
        assert result.stderr == "" and os.listdir(empty) == []
    return json.loads(result.stdout)


def tree(folder: Path) -> list[str]:
    return sorted(os.fsdecode(p.relative_to(folder)) for p in folder.rglob("*"))


def as_clean(text: str, name: str) -> str:
    """`text` with the plant file's printed name where the clean one's is."""
    printed = printable_file_name(name)
    return text.replace(f"plant file: {printed}, SHA-256", "plant file: plant.yaml, SHA-256")


def the_same_as_clean(files: dict[str, str], name: str, clean_files: dict[str, str]) -> None:
    """The files of a plant file called `name` are the clean ones with its printed name in place
    of plant.yaml, the printed name being plain ASCII that names the original bytes."""
    printed = printable_file_name(name)
    assert printed.isascii() and printed.isprintable()
    assert urllib.parse.unquote_to_bytes(printed) == os.fsencode(name)
    summary = json.loads(files["summary.json"])
    assert summary["plant_file"] == printed
    assert {**summary, "plant_file": "plant.yaml"} == json.loads(clean_files["summary.json"])
    for file_name, text in files.items():
        if file_name != "summary.json":
            assert as_clean(text, name) == clean_files[file_name]


file_names = st.one_of(
    st.text(min_size=1, max_size=40),
    st.binary(min_size=1, max_size=40).map(os.fsdecode),
    st.lists(st.sampled_from(["*/", "/*", '"""', "'''", "\\", "\\N{", "\n", "\r", "\t", "\x0c", "??/",
                              "%", "\u00e9", "\udcff", "#", "{{", "}}", "{%", "*", "'", '"', " ", ".yaml"]),
             min_size=1, max_size=8).map("".join),
)


@needs_tools
@settings(max_examples=max(5, settings().max_examples // 20),    # 10 in make test, 250 in make fuzz
          suppress_health_check=[HealthCheck.too_slow])
@given(names=st.lists(file_names, min_size=1, max_size=4))
@example(names=ATTACKS)
def test_plant_file_names_cannot_inject_anything(clean, names):
    with tempfile.TemporaryDirectory() as top:
        written = []
        for i, name in enumerate(names):
            if "/" in name or name in (".", ".."):
                continue                               # not a file name
            try:                                       # the plant file's folder has the name too
                folder = Path(top) / f"example{i}" / name
                folder.mkdir(parents=True)
                (folder / name).write_text(PLANT_TEXT)
            except (OSError, UnicodeEncodeError, ValueError):
                continue                               # a name this file system refuses
            written.append((name, folder / name))
        assume(written)
        modules = []
        for i, (name, path) in enumerate(written):
            files = generate(load_plant(path), clean.analysis, force=True).files
            the_same_as_clean(files, name, clean.files)
            assert symbols(files, Path(top) / f"build{i}") == clean.symbols
            modules.append(write(files, Path(top) / f"import{i}"))
        before = tree(Path(top))
        for (name, _), module in zip(written, imported(modules)):
            assert {**module, "doc": as_clean(module["doc"], name)} == clean.module
        assert tree(Path(top)) == before               # importing wrote nothing


@needs_tools
@pytest.mark.parametrize("attack", ATTACKS, ids=range(len(ATTACKS)))
def test_the_templates_folder_is_not_copied(clean, tmp_path, attack):
    """--templates DIR: the generated files name a user template by its file name and SHA-256."""
    plant_path = tmp_path / "plant.yaml"
    plant_path.write_text(PLANT_TEXT)
    plain, odd = tmp_path / "templates", tmp_path / attack
    for folder in (plain, odd):
        folder.mkdir(parents=True)
        for target in ("c", "python"):
            for template in (BUILT_IN / target).iterdir():
                if template.name.startswith("controller."):
                    (folder / template.name).write_text(template.read_text())
    files = generate(load_plant(plant_path), clean.analysis, plain, force=True).files
    assert generate(load_plant(plant_path), clean.analysis, odd, force=True).files == files
    assert "from --templates, SHA-256" in files[f"{NAME}.c"]
    assert symbols(files, tmp_path / "build") == clean.symbols
    module, = imported([write(files, tmp_path / "import")])
    assert module["names"] == clean.module["names"] and module["printed"] == ""


IOL_GEN = Path(sys.executable).parent / "iol-gen"


@needs_tools
def test_the_command_line_with_hostile_paths_and_environment(clean, tmp_path):
    """The whole command: a plant file and an output folder whose names are not UTF-8 and end
    comments and docstrings, run with a hostile environment: the files are the clean ones."""
    name = ATTACKS[3] + ATTACKS[1] + ATTACKS[2]
    folder = tmp_path / name
    folder.mkdir()
    (folder / name).write_text(PLANT_TEXT)
    out = tmp_path / ("out " + name)
    environment = {**os.environ, "LC_ALL": "C.UTF-8", "LANG": "C.UTF-8", "TZ": "Pacific/Kiritimati",
                   "HOME": str(tmp_path / "*/ home"), "USER": '"""', "SOURCE_DATE_EPOCH": "1"}
    result = subprocess.run([str(IOL_GEN), "generate", os.fsencode(folder / name), "-o", os.fsencode(out),
                             "--force"], capture_output=True, env=environment, cwd=tmp_path)
    assert result.returncode == 0, result.stderr.decode(errors="replace")
    files = {p.name: p.read_text(encoding="ascii") for p in out.iterdir() if not p.name.startswith(".")}
    the_same_as_clean(files, name, clean.files)
