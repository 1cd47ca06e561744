"""The checked-in generated code is what a fresh generation gives (the golden files CI compares),
and it traces back to its plant file by name and SHA-256 wherever the file lies."""
from __future__ import annotations

import difflib
import hashlib
import json
import re
import shutil
from importlib.metadata import version

import pytest

import toolchain
from toolchain.errors import PlantError
from toolchain.pipeline import generate, load_and_analyze

from conftest import PLANTS, ROOT

DESIGNED = sorted(p for p in PLANTS.glob("*.yaml") if "\ndesign:" in p.read_text())


@pytest.mark.parametrize("plant_path", DESIGNED, ids=[p.stem for p in DESIGNED])
def test_checked_in_generated_code_is_current(plant_path):
    plant, analysis = load_and_analyze(plant_path)
    folder = ROOT / "generated" / plant.name
    if plant.is_mimo and not analysis.well_defined:     # the unicycle: generate refuses it, with the reason
        with pytest.raises(PlantError, match="decoupling matrix b\\(x\\) is singular") as refusal:
            generate(plant, analysis, force=True)
        assert refusal.value.key == "h" and not folder.exists()
        assert re.search(rf"^REFUSED *:=.*\bplants/{plant_path.name}\b", (ROOT / "Makefile").read_text(), re.M)
        return
    fresh = generate(plant, analysis, force=True).files
    # .iol-gen-manifest is the output folder's bookkeeping (toolchain.output), not generated code
    checked_in = {p.name: p.read_text() for p in folder.iterdir()
                  if not p.name.startswith(".")} if folder.is_dir() else {}
    problems = []
    for name in sorted(set(fresh) | set(checked_in)):
        diff = difflib.unified_diff(checked_in.get(name, "").splitlines(keepends=True),
                                    fresh.get(name, "").splitlines(keepends=True),
                                    f"generated/{plant.name}/{name} (checked in)", f"{name} (fresh)")
        problems.extend(diff)
    assert not problems, ("the checked-in generated code is out of date; update it with `make generate`:\n"
                          + "".join(problems[:200]))


def test_generation_is_byte_identical_twice():
    plant, analysis = load_and_analyze(PLANTS / "third_order.yaml")
    assert generate(plant, analysis, force=True).files == generate(plant, analysis, force=True).files


def test_the_plant_file_is_named_by_its_name_and_sha256_wherever_it_lies(tmp_path, monkeypatch):
    original = PLANTS / "third_order.yaml"
    copy = tmp_path / "somewhere" / "else" / "third_order.yaml"
    copy.parent.mkdir(parents=True)
    shutil.copy(original, copy)
    monkeypatch.chdir(copy.parent)
    plant, analysis = load_and_analyze("third_order.yaml")
    here = generate(plant, analysis, force=True).files
    plant, analysis = load_and_analyze(original)
    assert generate(plant, analysis, force=True).files == here      # the golden files do not move
    digest = hashlib.sha256(original.read_bytes()).hexdigest()
    for name in ("third_order.c", "third_order.h", "third_order.py"):
        assert re.search(rf"plant file: third_order\.yaml, SHA-256\n[ *]+{digest}\n", here[name])
        assert str(tmp_path) not in here[name] and "plants/" not in here[name]
        # no version in the sources: an upgrade of iol-gen changes only summary.json
        assert not re.search(r"\bversion\b|\b(19|20)\d\d-\d\d-\d\d\b", here[name], re.I)
    summary = json.loads(here["summary.json"])
    assert (summary["plant_file"], summary["plant_sha256"]) == ("third_order.yaml", digest)
    assert summary["iol_gen_version"] == toolchain.__version__ == version("iol-gen")


def test_a_changed_plant_file_changes_the_sha256(tmp_path):
    changed = tmp_path / "third_order.yaml"
    changed.write_text((PLANTS / "third_order.yaml").read_text() + "# a comment changes the bytes, not the design\n")
    plant, analysis = load_and_analyze(changed)
    files = generate(plant, analysis, force=True).files
    assert re.search(rf"SHA-256\n[ *]+{hashlib.sha256(changed.read_bytes()).hexdigest()}\n", files["third_order.c"])
    assert hashlib.sha256((PLANTS / "third_order.yaml").read_bytes()).hexdigest() not in files["third_order.c"]
