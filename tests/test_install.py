"""`pip install .` gives a working tool: a wheel built from the source, installed into a fresh
virtual environment, runs `iol-gen` and the Python API from a folder outside the repository, with
its templates and its version taken from the installed package, not from the repository.

No network: the wheel is built without build isolation (the setuptools of the test extras), and
the fresh environment reaches the pinned dependencies through a .pth line naming this
environment's site-packages (whose editable install of iol-gen is not activated there: .pth files
in a folder named by a .pth line are not read).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

from toolchain.pipeline import generate, load_and_analyze

from conftest import PLANTS, ROOT

pytestmark = pytest.mark.slow
TIMEOUT = 600                      # seconds, a bound on a hung pip, not a speed test
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
API_CHECK = """\
import json, sys
from importlib.metadata import distribution
from importlib.resources import files
import toolchain
plant = toolchain.load_plant(sys.argv[1])
generation = toolchain.generate(plant, force=True)
print(json.dumps({"module": toolchain.__file__, "version": toolchain.__version__,
                  "templates": str(files("toolchain.templates")),
                  "metadata": str(distribution("iol-gen").locate_file("")),
                  "files": sorted(generation.files)}))
"""


def run(command: list, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run([str(c) for c in command], cwd=cwd, capture_output=True, text=True,
                            timeout=TIMEOUT, **kwargs)
    assert result.returncode == 0, f"{command}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh virtual environment with the wheel installed; returns its bin folder."""
    top = tmp_path_factory.mktemp("install")
    source = top / "source"                    # a copy: the build writes build/ and *.egg-info
    source.mkdir()
    shutil.copy(ROOT / "pyproject.toml", source)
    shutil.copy(ROOT / "README.md", source)
    for folder in ("toolchain", "templates"):
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", top / "dist", source], top)
    wheel, = (top / "dist").glob("iol_gen-*.whl")
    templates = sorted(p.relative_to(ROOT / "templates").as_posix()
                       for p in (ROOT / "templates").glob("*/*.jinja"))
    in_wheel = sorted(name.removeprefix("toolchain/templates/")
                      for name in zipfile.ZipFile(wheel).namelist() if name.endswith(".jinja"))
    assert in_wheel == templates                # every built-in template ships, and nothing else

    venv = top / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", venv], top)
    run([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install", "--no-deps",
         "--no-index", "-q", wheel], top)
    site = Path(run([venv / "bin" / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                    top).stdout.strip())
    ours = {sysconfig.get_paths()[key] for key in ("purelib", "platlib")}
    (site / "iol_gen_test_dependencies.pth").write_text("".join(f"{path}\n" for path in sorted(ours)))
    return venv / "bin"


def clean_environment() -> dict[str, str]:
    """The environment without anything that would put the repository on the path."""
    return {key: value for key, value in os.environ.items()
            if key not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")}


def test_the_installed_command_generates_what_the_repository_generates(installed, tmp_path):
    work = tmp_path / "elsewhere"                 # outside the repository, no templates/ in sight
    work.mkdir()
    plant = work / "third_order.yaml"
    shutil.copy(PLANTS / "third_order.yaml", plant)
    version = run([installed / "iol-gen", "--version"], work, env=clean_environment())
    assert version.stdout.strip() == f"iol-gen {VERSION}"
    run([installed / "iol-gen", "generate", plant.name, "-o", "out", "--force"], work, env=clean_environment())
    written = {p.name: p.read_text() for p in (work / "out").iterdir() if not p.name.startswith(".")}
    expected = generate(*load_and_analyze(PLANTS / "third_order.yaml"), force=True).files
    assert written == expected


def test_the_installed_api_is_the_wheels(installed, tmp_path):
    shutil.copy(PLANTS / "third_order.yaml", tmp_path)
    report = json.loads(run([installed / "python", "-c", API_CHECK, "third_order.yaml"], tmp_path,
                            env=clean_environment()).stdout)
    venv = installed.parent.resolve()
    for key in ("module", "templates", "metadata"):
        assert Path(report[key]).resolve().is_relative_to(venv), (key, report[key])
        assert not Path(report[key]).resolve().is_relative_to(ROOT), (key, report[key])
    assert report["version"] == VERSION
    assert report["files"] == ["summary.json", "third_order.c", "third_order.h", "third_order.py"]
