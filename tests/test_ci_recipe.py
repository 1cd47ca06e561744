"""docs/ci.md's recipe: its GitHub Actions and GitLab CI examples are valid YAML, and their iol-gen commands, as
written there, run and pass on this repository (from its root, as a CI job runs them)."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import ROOT

RECIPE = ROOT / "docs" / "ci.md"
IOL_GEN = Path(sys.executable).parent / "iol-gen"


def _blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```$", RECIPE.read_text(), re.M | re.S)


def _recipe_commands() -> dict[str, list[str]]:
    """The iol-gen command lines of each CI example, in their order."""
    github, gitlab = (yaml.safe_load(block) for block in _blocks("yaml"))
    steps = github["jobs"]["current"]["steps"]
    return {"github": [step["run"] for step in steps if step.get("run", "").startswith("iol-gen ")],
            "gitlab": [line for line in gitlab["controller"]["script"] if line.startswith("iol-gen ")]}


def test_the_recipe_has_both_examples_with_check_and_verify():
    commands = _recipe_commands()
    assert commands["github"] == commands["gitlab"]
    assert [shlex.split(line)[1] for line in commands["github"]] == ["generate", "verify"]
    assert "--check" in commands["github"][0] and "--generated" in commands["github"][1]
    # the commands of the prose above the examples are the same two
    assert _blocks("")[0].splitlines() == commands["github"]


@pytest.mark.parametrize("line", _recipe_commands()["github"])
def test_each_recipe_command_passes_on_this_repository(line):
    argv = shlex.split(line)
    done = subprocess.run([str(IOL_GEN), *argv[1:]], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    if argv[1] == "generate":
        assert done.stdout == f"{argv[argv.index('-o') + 1]}: current\n"
    else:
        assert done.stdout.rstrip().endswith("PASSED")


def test_the_recipe_check_goes_red_on_a_stale_folder(tmp_path):
    """The same command on a copy of the folder with one figure moved beyond the tolerance: exit 1, the diff."""
    line = _recipe_commands()["github"][0]
    argv = shlex.split(line)
    folder = ROOT / argv[argv.index("-o") + 1]
    copy = tmp_path / folder.name
    copy.mkdir()
    for item in folder.iterdir():
        copy.joinpath(item.name).write_bytes(item.read_bytes())
    summary = copy / "summary.json"
    summary.write_text(summary.read_text().replace('"iol_gen_version": "', '"iol_gen_version": "0.0.0-', 1))
    argv[argv.index("-o") + 1] = str(copy)
    done = subprocess.run([str(IOL_GEN), *argv[1:]], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 1 and "summary.json: edited by hand" in done.stdout
    assert f"update it with: iol-gen generate {argv[2]} -o {copy}" in done.stdout
