"""How small a corruption of the generated code verify detects (docs/verification.md, what verify detects).

One constant of the generated C or Python is multiplied by 1 + eps; the error it gives is proportional to eps.
A change of a few times the tolerance must fail and one well inside it must pass, for C and Python, double and
float, one input (the paper's plant) and two (the two-link arm). A comparison that had lost three orders of
magnitude (DOUBLE_RELATIVE_TOLERANCE or the float model's CONFIDENCE 1000 times larger) passes the failing
cases: each test fails on that planted bug."""
from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import pytest

from toolchain.pipeline import load_and_analyze
from toolchain.controllers import write_fresh
from toolchain.verification import verify

from conftest import PLANTS, ROOT

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler")


@pytest.fixture(autouse=True)
def at_the_root(monkeypatch):
    monkeypatch.chdir(ROOT)          # plant paths (and the generated headers' comments) are relative to it


@pytest.fixture(scope="module")
def plants():
    """(plant, analysis) per (file, precision), analysed once."""
    cache = {}

    def get(name: str, precision: str):
        if (name, precision) not in cache:
            plant, analysis = load_and_analyze(PLANTS / f"{name}.yaml")
            design = dataclasses.replace(plant.design, precision=precision)
            cache[name, precision] = dataclasses.replace(plant, design=design), analysis
        return cache[name, precision]
    return get


def scaled(text: str, pattern: str, factor: float) -> str:
    """`text` with the one number that `pattern` (a regex with groups prefix, number, suffix) finds multiplied by
    `factor` (written in full precision, the suffix such as C's f kept)."""
    found = re.findall(pattern, text, flags=re.MULTILINE)
    assert len(found) == 1, pattern
    return re.sub(pattern, lambda m: f"{m.group(1)}{float(m.group(2)) * factor!r}{m.group(3)}", text,
                  flags=re.MULTILINE)


def corrupted(plant, analysis, folder: Path, language: str, constant: str, eps: float) -> Path:
    """Freshly generated code of `plant` in `folder` with `constant` times (1 + eps) in the C or the Python only."""
    write_fresh(plant, analysis, folder)
    name = plant.name
    if language == "c":
        path, pattern = folder / f"{name}.c", rf"^(#define {name.upper()}_{constant} \(?)(-?[0-9.e+-]+)(f?\)?) "
    else:
        path, pattern = folder / f"{name}.py", rf"^({constant} = )(-?[0-9.e+-]+)( )"
    path.write_text(scaled(path.read_text(), pattern, 1 + eps))
    return folder


def ratios(result, language: str) -> list[float]:
    """Per input, the largest error of `language` over its tolerance."""
    channels = result.channels if hasattr(result, "channels") else [result]
    return [getattr(c, f"max_abs_u_error_{language}") / getattr(c, f"tolerance_{language}") for c in channels]


# eps, the (first) input's error over its tolerance as measured (2 significant digits), per case; the other
# implementation is untouched and stays within its tolerance.
CASES = [
    # the paper's plant, double: K_1 -100 (1 + 1e-8) gives 6.8 times the tolerance 1e-9 max|u_ref| = 4.7e-9
    ("third_order", "double", "c", "K_1", 1e-8, [6.8]),
    ("third_order", "double", "python", "K_1", 1e-8, [6.8]),
    ("third_order", "double", "c", "INV_B_HAT", 1e-8, [9.3]),
    ("third_order", "double", "python", "ALPHA_B_HAT", 1e-8, [1.7]),
    # float: the C runs in float (rounding alone 0.18 of the model's 6 sigma); the Python stays double
    ("third_order", "float", "c", "K_1", 1e-2, [6.6]),
    ("third_order", "float", "c", "ALPHA", 2e-3, [4.8]),
    ("third_order", "float", "python", "K_1", 1e-8, [6.8]),
    # the two-link arm, two inputs: output 1's observer gain reaches both torques through B_hat^-1
    ("two_link_arm", "double", "c", "Y1_K_1", 1e-8, [6.1, 1.2]),
    ("two_link_arm", "double", "python", "Y1_ALPHA_B_HAT_1", 1e-8, [11.0, 0.92]),
    ("two_link_arm", "float", "c", "Y1_K_1", 1e-2, [2.6, 1.2]),
    ("two_link_arm", "float", "python", "Y2_ALPHA", 1e-8, [1.4, 1.4]),
]


def rounding(precision: str, language: str) -> float:
    """What rounding alone gives, over the tolerance: the float C 0.18 (paper) and 0.2 (arm), double 1e-4."""
    return 0.25 if (precision, language) == ("float", "c") else 1e-3


# well inside the tolerance: the same constant changed by 1/100 of that (1/1000 in float, whose rounding
# noise is there anyway)
INSIDE = {"double": 1e-2, "float": 1e-3}


@needs_gcc
@pytest.mark.parametrize("name, precision, language, constant, eps, expected", CASES,
                         ids=[f"{c[0]}-{c[1]}-{c[2]}-{c[3]}" for c in CASES])
def test_a_corruption_a_few_times_the_tolerance_fails_and_one_well_inside_passes(
        plants, tmp_path, name, precision, language, constant, eps, expected):
    plant, analysis = plants(name, precision)
    other = "python" if language == "c" else "c"
    result = verify(plant, analysis, corrupted(plant, analysis, tmp_path / "over", language, constant, eps))
    assert not result.passed and not result.errors
    measured = ratios(result, language)
    assert measured == pytest.approx(expected, rel=0.05)          # proportional to eps, as the docs say
    assert max(ratios(result, other)) <= rounding(precision, other)          # the untouched one

    inside = eps * INSIDE[precision]
    result = verify(plant, analysis, corrupted(plant, analysis, tmp_path / "inside", language, constant, inside))
    assert result.passed
    assert max(ratios(result, language)) <= max(rounding(precision, language), 0.15)


@needs_gcc
def test_an_uncorrupted_copy_is_at_rounding_level():
    """The floor the ratios above stand on: the paper's plant in double, C and Python 6e-5 of the tolerance."""
    plant, analysis = load_and_analyze(PLANTS / "third_order.yaml")
    result = verify(plant, analysis)
    assert result.passed and max(ratios(result, "c") + ratios(result, "python")) < 1e-3
