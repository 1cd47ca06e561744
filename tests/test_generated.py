"""The checked-in generated code is what a fresh generation gives (the golden files CI compares)."""
from __future__ import annotations

import difflib

import pytest

from toolchain.pipeline import generate, load_and_analyze

from conftest import PLANTS, ROOT

DESIGNED = sorted(p for p in PLANTS.glob("*.yaml") if "\ndesign:" in p.read_text())


@pytest.mark.parametrize("plant_path", DESIGNED, ids=[p.stem for p in DESIGNED])
def test_checked_in_generated_code_is_current(plant_path, monkeypatch):
    monkeypatch.chdir(ROOT)                      # the plant path in the header is relative to the repo
    plant, analysis = load_and_analyze(plant_path.relative_to(ROOT))
    fresh = generate(plant, analysis, force=True).files
    folder = ROOT / "generated" / plant.name
    checked_in = {p.name: p.read_text() for p in folder.iterdir()
                  if p.name != ".iol-gen-manifest"} if folder.is_dir() else {}      # the list of what iol-gen wrote
    problems = []
    for name in sorted(set(fresh) | set(checked_in)):
        diff = difflib.unified_diff(checked_in.get(name, "").splitlines(keepends=True),
                                    fresh.get(name, "").splitlines(keepends=True),
                                    f"generated/{plant.name}/{name} (checked in)", f"{name} (fresh)")
        problems.extend(diff)
    assert not problems, ("the checked-in generated code is out of date; update it with `make generate`:\n"
                          + "".join(problems[:200]))


def test_generation_is_byte_identical_twice(monkeypatch):
    monkeypatch.chdir(ROOT)
    plant, analysis = load_and_analyze("plants/third_order.yaml")
    assert generate(plant, analysis, force=True).files == generate(plant, analysis, force=True).files
