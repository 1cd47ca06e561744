"""The checked-in generated code is what a fresh generation gives (the golden files CI compares),
and it traces back to its plant file by name and SHA-256 wherever the file lies."""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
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
    check = generate(plant, analysis, force=True).check(folder)       # what `generate --check` answers
    assert check.current, ("the checked-in generated code is out of date; update it with `make generate`:\n"
                           + check.describe() + check.diff)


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


# ---------------------------------------------------------------- on every machine: other BLAS kernels
# numpy's OpenBLAS picks its kernels for the CPU (OPENBLAS_CORETYPE forces them): the figures of the checks
# move in their last digits from one kernel to another. Under each kernel that runs here, in a fresh process,
# the golden comparison and `make generate`'s equivalent (write every plant into a copy of generated/) must
# find generated/ current and leave it byte for byte as it is.
KERNELS = ("", "Prescott", "Nehalem", "Sandybridge")      # "": the kernel autodetection picks here
KERNEL_RUN = r"""
import ctypes, glob, hashlib, json, os, shutil, sys
import numpy as np
from toolchain.pipeline import generate, load_and_analyze
library = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*"))
core = "unknown"
for name in ("scipy_openblas_get_corename64_", "openblas_get_corename64_", "openblas_get_corename"):
    if library and hasattr(ctypes.CDLL(library[0]), name):
        function = getattr(ctypes.CDLL(library[0]), name)
        function.restype = ctypes.c_char_p
        core = function().decode()
        break
matrix = np.random.default_rng(0).standard_normal((200, 200))
fingerprint = hashlib.sha256(np.linalg.eigvals(matrix).tobytes()).hexdigest()
copy, results = sys.argv[2], {}
shutil.copytree(os.path.join(sys.argv[1], "generated"), copy, symlinks=True)
for plant_file in sys.argv[3:]:
    plant, analysis = load_and_analyze(plant_file)
    generation = generate(plant, analysis, force=True)
    check = generation.check(os.path.join(sys.argv[1], "generated", plant.name))
    generation.write(os.path.join(copy, plant.name))
    results[plant.name] = check.describe() + check.diff
print(json.dumps({"core": core, "fingerprint": fingerprint, "results": results}))
"""


@pytest.fixture(scope="module")
def kernel_runs(tmp_path_factory):
    """{OPENBLAS_CORETYPE: (the run's report, the copy of generated/ it wrote into)} for the kernels that run on
    this CPU (one that needs instructions the CPU lacks dies of SIGILL and is left out)."""
    designed = [str(p) for p in DESIGNED if "unicycle" not in p.name]
    runs = {}
    for kernel in KERNELS:
        copy = tmp_path_factory.mktemp("kernel") / "generated"
        env = {**os.environ, "OPENBLAS_CORETYPE": kernel, "OPENBLAS_NUM_THREADS": "1"}
        done = subprocess.run([sys.executable, "-c", KERNEL_RUN, str(ROOT), str(copy), *designed],
                              capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
        if done.returncode == -signal.SIGILL:
            continue
        assert done.returncode == 0, done.stderr[-3000:]
        runs[kernel] = (json.loads(done.stdout.splitlines()[-1]), copy)
    return runs


def test_other_blas_kernels_really_compute_other_bits(kernel_runs):
    """The kernel test below shows something only if the kernels differ: at least three kernels besides the
    autodetected one run here, each under its own name, and their eigenvalues differ in the last bits."""
    assert "" in kernel_runs and len(kernel_runs) >= 3, sorted(kernel_runs)
    cores = {report["core"] for report, _ in kernel_runs.values()}
    fingerprints = {report["fingerprint"] for report, _ in kernel_runs.values()}
    assert len(cores) == len(kernel_runs) and len(fingerprints) >= 3, (cores, fingerprints)


@pytest.mark.slow
def test_generated_is_current_and_make_generate_leaves_it_unchanged_under_every_blas_kernel(kernel_runs):
    checked_in = {p.relative_to(ROOT / "generated"): p.read_bytes()
                  for p in sorted((ROOT / "generated").rglob("*")) if p.is_file()}
    for kernel, (report, copy) in kernel_runs.items():
        stale = {name: text for name, text in report["results"].items() if text}
        assert not stale, f"OPENBLAS_CORETYPE={kernel!r} ({report['core']}): " + "".join(stale.values())[:4000]
        rewritten = {p.relative_to(copy): p.read_bytes() for p in sorted(copy.rglob("*")) if p.is_file()}
        changed = sorted(str(name) for name in set(checked_in) | set(rewritten)
                         if checked_in.get(name) != rewritten.get(name))
        assert not changed, f"OPENBLAS_CORETYPE={kernel!r} ({report['core']}): make generate rewrote {changed}"
