"""Static analysis of the generated C with cppcheck: clean under warning, style, performance and portability
checks for C99, on the host, a 32-bit and a 16-bit-int platform; the MISRA C:2012 addon's findings counted
and printed (a report, not a gate)."""
from __future__ import annotations

import collections
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from test_sanitizers import CASES, MIMO_CASES, generated

CPPCHECK = shutil.which("cppcheck")
needs_cppcheck = pytest.mark.skipif(CPPCHECK is None, reason="cppcheck not installed (Debian: cppcheck)")
FLAGS = ["--enable=warning,style,performance,portability", "--std=c99", "--error-exitcode=1", "--inline-suppr",
         "--template={file}:{line}: {severity}: {id}: {message}", "--quiet"]
PLATFORMS = ["native", "unix32", "avr8"]      # avr8: 16-bit int, where integer promotions differ


def accepted_deviations(c_file: Path) -> list[str]:
    """The one finding accepted, with its reason: cppcheck's duplicateExpression on `v <= v`, the NaN test
    of the generated <name>_is_number (NaN is the one value for which v <= v is false; the generated C
    avoids <math.h> and isnan, see its comment). Suppressed on that line only, so the same pattern
    anywhere else is still reported."""
    lines = c_file.read_text().splitlines()
    found = [i + 1 for i, line in enumerate(lines) if re.fullmatch(r"\s*return v <= v;", line)]
    assert len(found) <= 1, f"the NaN test appears on lines {found}"
    return [f"--suppress=duplicateExpression:{c_file}:{line}" for line in found]


def cppcheck(c_file: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [CPPCHECK, *FLAGS, f"-I{c_file.parent}", *accepted_deviations(c_file), *extra, str(c_file)]
    return subprocess.run(command, capture_output=True, text=True, timeout=300)


@needs_cppcheck
@pytest.mark.parametrize("platform", PLATFORMS)
@pytest.mark.parametrize("case", [*CASES.values(), *MIMO_CASES.values()], ids=[*CASES, *MIMO_CASES])
def test_generated_c_is_clean(case, platform, tmp_path):
    name = generated(case, tmp_path).plant.name
    result = cppcheck(tmp_path / f"{name}.c", f"--platform={platform}")
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


@needs_cppcheck
def test_cppcheck_reports_a_defect(tmp_path):
    """The same flags fail a file with an out-of-bounds write."""
    bad = tmp_path / "bad.c"
    bad.write_text("int bad(int k)\n{\n    int a[2];\n    int k2 = k;\n    a[2] = k2;\n    return a[0];\n}\n")
    result = cppcheck(bad)
    assert result.returncode == 1 and "arrayIndexOutOfBounds" in result.stderr


def misra(c_file: Path) -> list[str]:
    """The MISRA C:2012 rule ids the addon reports for `c_file`."""
    result = subprocess.run([CPPCHECK, "--addon=misra", "--std=c99", "--quiet", f"-I{c_file.parent}",
                             "--template={id}", str(c_file)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and "Did not find addon" not in result.stdout, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "Bailing out" not in result.stderr, result.stderr
    ids = result.stderr.split()
    assert all(i.startswith("misra-c2012-") for i in ids), result.stderr
    return ids


@needs_cppcheck
def test_misra_report(tmp_path, capsys):
    """The MISRA C:2012 addon over every case: findings counted by rule and printed (rule texts are not
    shipped with cppcheck, so only the numbers). A report, not a gate: it fails only when the addon does
    not run, which a file breaking rule 15.1 (goto) shows."""
    canary = tmp_path / "goto.c"
    canary.write_text("int f(int k);\nint f(int k)\n{\n    if (k > 0) { goto out; }\n    k = 1;\nout:\n    return k;\n}\n")
    assert "misra-c2012-15.1" in misra(canary)
    counts: collections.Counter = collections.Counter()
    for label, case in CASES.items():
        folder = tmp_path / label
        folder.mkdir()
        name = generated(case, folder).plant.name
        counts.update(misra(folder / f"{name}.c"))
    with capsys.disabled():
        print(f"\nMISRA C:2012 (cppcheck addon) over {len(CASES)} generated controllers:")
        for rule, count in sorted(counts.items(), key=lambda item: [int(p) for p in item[0][12:].split(".")]):
            print(f"  rule {rule[12:]:6s} {count:3d}")
