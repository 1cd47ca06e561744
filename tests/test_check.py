"""`generate --check` and `firmware --check`: a folder is current when generating into it would change no
byte; figures agree to toolchain.figures' tolerance; missing, stale, edited and left-over files are told
apart; nothing is ever written. And the figures' own rules (rounding, snapping, agreement, settling)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np
import pytest

import toolchain
from toolchain.cli import main
from toolchain.design import (edge_warning, integrator_chain, loop_spectrum, plant_loop_findings, sampled_loop,
                              stable_ratio_intervals)
from toolchain.figures import (EDGE_DISTANCE, FIGURE_DIGITS, FIGURE_FLOOR, FIGURE_RTOL, agree, at_edge,
                               differences, first_largest, rounded, settled, snapped)
from toolchain.firmware import check_package, package
from toolchain.pipeline import design_for, load_and_analyze

from conftest import PLANTS

TUNED = PLANTS / "third_order_tuned.yaml"


@pytest.fixture(scope="module")
def generation():
    return toolchain.generate(toolchain.load_plant(TUNED))


def _snapshot(folder):
    """Every file's bytes and mode and the folder's entries: what 'writes nothing' must leave alone."""
    return {p.name: (p.read_bytes(), os.lstat(p).st_mode, os.lstat(p).st_mtime_ns)
            for p in sorted(folder.iterdir())}


def _summary(folder):
    return json.loads((folder / "summary.json").read_text())


def _rewrite_summary(folder, change):
    summary = _summary(folder)
    change(summary)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------- the figures

def test_figures_are_rounded_to_their_digits_and_zero_residues_are_zero():
    assert FIGURE_DIGITS == 10
    assert rounded({"a": [0.9990009054008792, 1.7342339402177958], "n": 3, "s": "x", "b": True}) == \
        {"a": [0.9990009054, 1.73423394], "n": 3, "s": "x", "b": True}
    assert rounded(-0.0) == 0.0 and str(rounded(-0.0)) == "0.0" and rounded(1e-300) == 1e-300
    # a steady state of the two-link arm: q1, q2 are figures; Newton left 1e-30 where the velocities are 0
    assert snapped([0.5, -1.2, -4.1e-30, 7.3e-30]) == [0.5, -1.2, 0.0, 0.0]
    assert snapped([-6.8e-41, 7.0e-39]) == [0.0, 0.0]                  # scale at least 1
    assert snapped([1e-11, 1.0]) == [1e-11, 1.0] and snapped([2e-6, 1e6]) == [2e-6, 1e6]     # above the floor
    assert snapped([0.5e-12 * 1e6, 1e6]) == [0.0, 1e6]                 # the floor scales with the point


def test_figures_agree_to_the_stated_tolerance_on_both_sides():
    assert FIGURE_RTOL == 1e-8 and FIGURE_FLOOR == 1e-12
    assert agree(2.2001885, 2.2001885 * (1 + 0.99e-8)) and not agree(2.2001885, 2.2001885 * (1 + 1.01e-8))
    assert agree(0.0, 5.9e-31) and agree(1e-13, -1e-13) and not agree(0.0, 2e-12)
    assert agree(float("nan"), float("nan")) and not agree(1.0, float("inf")) and agree(float("inf"), float("inf"))


def test_differences_compare_figures_to_tolerance_and_the_rest_exactly():
    old = {"passed": True, "margin": 2.2, "verdict": "stable", "n": 3, "intervals": [[0.1, 4.0]]}
    assert differences(old, {**old, "margin": 2.2 * (1 + 1e-9)}) == []
    assert differences(old, {**old, "margin": 2.3}) == ["margin: 2.2 -> 2.3"]
    assert differences(old, {**old, "verdict": "unstable"}) == ["verdict: 'stable' -> 'unstable'"]
    assert differences(old, {**old, "n": 4}) == ["n: 3 -> 4"]            # counts are not figures
    assert differences(old, {**old, "intervals": [[0.1, 4.0], [5.0, 6.0]]}) != []
    assert differences(old, {k: v for k, v in old.items() if k != "n"}) == ["n: removed"]


def test_settled_keeps_the_old_figures_that_agree_and_takes_the_new_ones_that_do_not():
    old = {"a": 1.0000000001, "b": [2.0, 3.0], "c": "text"}
    new = {"a": 1.0, "b": [2.0000000001, 3.5], "c": "text", "d": 4.0}
    assert settled(old, new) == {"a": 1.0000000001, "b": [2.0, 3.5], "c": "text", "d": 4.0}


def test_a_figure_at_its_edge_is_told():
    assert EDGE_DISTANCE == 1e-6
    assert at_edge(1 - 0.5e-6, 1.0) and at_edge(1 + 0.9e-6, 1.0) and not at_edge(1 - 2e-6, 1.0)
    assert not at_edge(float("nan"), 1.0)


# ---------------------------------------------------------------- generate --check

def test_a_fresh_folder_is_current_and_check_writes_nothing(generation, tmp_path, capsys):
    folder = tmp_path / "out"
    generation.write(folder)
    before = _snapshot(folder)
    assert generation.check(folder).current
    assert main(["generate", str(TUNED), "-o", str(folder), "--check"]) == 0
    assert capsys.readouterr().out == f"{folder}: current\n"
    assert _snapshot(folder) == before and sorted(os.listdir(tmp_path)) == ["out"]


def test_figures_within_the_tolerance_are_current_and_beyond_it_stale(generation, tmp_path, capsys):
    folder = tmp_path / "out"
    generation.write(folder)
    digests = (folder / ".iol-gen-manifest").read_text()

    def moved(factor):                    # as another machine's BLAS would move a figure, manifest and all
        _rewrite_summary(folder, lambda s: s["checks"].update(margin=s["checks"]["margin"] * factor))
        data = (folder / "summary.json").read_bytes()
        (folder / ".iol-gen-manifest").write_text(
            "".join(line if not line.endswith("  summary.json\n")
                    else f"{hashlib.sha256(data).hexdigest()}  summary.json\n"
                    for line in digests.splitlines(keepends=True)))

    moved(1 + 3e-9)
    assert generation.check(folder).current
    before = (folder / "summary.json").read_bytes()
    generation.write(folder)                         # make generate there: the file keeps its bytes
    assert (folder / "summary.json").read_bytes() == before

    moved(1 + 1e-6)
    check = generation.check(folder)
    assert not check.current and check.stale == ("summary.json",) and not check.edited
    assert len(check.figures) == 1 and check.figures[0].startswith("checks.margin: ")
    assert main(["generate", str(TUNED), "-o", str(folder), "--check"]) == 1
    out = capsys.readouterr().out
    assert f"{folder}/summary.json: out of date" in out and f"--- {folder}/summary.json\n" in out
    assert out.rstrip().endswith(f"update it with: iol-gen generate {TUNED} -o {folder}")
    generation.write(folder)
    assert generation.check(folder).current


def test_a_file_edited_by_hand_is_reported_as_edited(generation, tmp_path, capsys):
    folder = tmp_path / "out"
    generation.write(folder)
    c_file = folder / "third_order_tuned.c"
    c_file.write_text(c_file.read_text().replace("return u;", "return -u;"))
    check = generation.check(folder)
    assert check.edited == check.stale == ("third_order_tuned.c",) and not check.current
    assert main(["generate", str(TUNED), "-o", str(folder), "--check"]) == 1
    out = capsys.readouterr().out
    assert "third_order_tuned.c: edited by hand since iol-gen wrote it" in out
    assert "-    return -u;\n+    return u;\n" in out


def test_missing_files_a_missing_folder_and_left_over_files(generation, tmp_path, capsys):
    folder = tmp_path / "out"
    assert main(["generate", str(TUNED), "-o", str(folder), "--check"]) == 1
    assert f"{folder}: missing" in capsys.readouterr().out and not folder.exists()
    generation.write(folder)
    (folder / "third_order_tuned.py").unlink()
    check = generation.check(folder)
    assert check.missing == ("third_order_tuned.py",) and not check.current
    generation.write(folder)
    # a file an earlier generation wrote that this one does not: generate would remove it
    manifest = folder / ".iol-gen-manifest"
    (folder / "old.c").write_text("int x;\n")
    digest = hashlib.sha256("int x;\n".encode()).hexdigest()
    manifest.write_text(manifest.read_text() + f"{digest}  old.c\n")
    check = generation.check(folder)
    assert check.left_over == ("old.c",) and not check.current
    (folder / "old.c").unlink()
    manifest.write_text("".join(line for line in manifest.read_text().splitlines(keepends=True)
                                if not line.endswith("old.c\n")))
    # a file a user added is kept by generate: listed, not a difference
    (folder / "notes.txt").write_text("mine\n")
    check = generation.check(folder)
    assert check.current and check.user_files == ("notes.txt",)


def test_a_folder_iol_gen_did_not_write_is_not_current(generation, tmp_path, capsys):
    folder = tmp_path / "theirs"
    folder.mkdir()
    (folder / "main.c").write_text("int main(void) { return 0; }\n")
    check = generation.check(folder)
    assert not check.current and not check.ours
    assert main(["generate", str(TUNED), "-o", str(folder), "--check", "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["current"] is False and report["folders"][0]["ours"] is False
    assert report["update"] == f"iol-gen generate {TUNED} -o {folder}"


def test_check_json_of_a_current_folder(generation, tmp_path, capsys):
    folder = tmp_path / "out"
    generation.write(folder)
    assert main(["generate", str(TUNED), "-o", str(folder), "--check", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == {"current": True, "update": None, "folders": [{
        "folder": str(folder), "current": True, "exists": True, "ours": True, "missing": [], "stale": [],
        "edited": [], "left_over": [], "user_files": [], "figures": [], "diff": ""}]}


def test_a_design_that_fails_its_checks_is_refused_by_check_as_by_generate(tmp_path, capsys):
    assert main(["generate", str(PLANTS / "third_order.yaml"), "-o", str(tmp_path / "p"), "--check"]) == 2
    assert "fails its checks" in capsys.readouterr().err and not (tmp_path / "p").exists()


# ---------------------------------------------------------------- firmware --check

def test_firmware_check_current_stale_and_missing(tmp_path, capsys):
    plants = [TUNED, PLANTS / "two_link_arm.yaml"]
    out = tmp_path / "fw"
    assert main(["firmware", str(out), "--plants", *map(str, plants), "--check"]) == 1
    text = capsys.readouterr().out
    assert f"{out}/third_order_tuned: missing" in text and f"{out}/two_link_arm: missing" in text
    package(plants, out)
    before = {name: _snapshot(out / name) for name in ("third_order_tuned", "two_link_arm")}
    assert all(check.current for check in check_package(plants, out))
    assert main(["firmware", str(out), "--plants", *map(str, plants), "--check"]) == 0
    main_c = out / "two_link_arm" / "main.c"
    main_c.write_text(main_c.read_text() + "/* mine */\n")
    assert main(["firmware", str(out), "--plants", *map(str, plants), "--check"]) == 1
    text = capsys.readouterr().out
    assert f"{out}/third_order_tuned: current" in text and "two_link_arm/main.c: edited by hand" in text
    assert "+/* mine */" not in text and "-/* mine */" in text
    assert f"update it with: iol-gen firmware {out} --plants {TUNED} {PLANTS / 'two_link_arm.yaml'}" in text
    assert _snapshot(out / "third_order_tuned") == before["third_order_tuned"]     # --check wrote nothing


# ---------------------------------------------------------------- verdicts at their edges

def test_ties_are_broken_the_same_way_on_every_machine():
    assert first_largest([0.5, 0.99, 0.99 * (1 - 1e-12), 0.3]) == 1
    assert first_largest([0.5, 0.99 * (1 - 1e-12), 0.99]) == 1             # a tie: the first, not the last bit
    assert first_largest([0.5, 0.99 * (1 - 1e-10), 0.99]) == 2             # not a tie
    assert first_largest([0.9, 0.9], key=lambda i: -i) == 1


def test_a_loop_at_the_edge_of_stability_says_so(generation):
    loop = generation.design.checks.plant_loops[0]
    where = "at the edge of its verdict: the spectral radius"
    for radius, at_the_edge in ((1 - 0.5e-6, True), (1 + 0.5e-6, True), (1 - 2e-6, False), (0.999, False)):
        _, warnings = plant_loop_findings(dataclasses.replace(loop, moved_radius=radius, spectral_radius=radius))
        assert any(where in w for w in warnings) == at_the_edge, (radius, warnings)
    assert edge_warning("the x", "the y", 1 - 1e-7) == [
        "The x is at the edge of its verdict: the y 0.9999999 lies within 1e-06 of 1, so another machine (another "
        "BLAS kernel) may give the other verdict."]
    assert not any("edge of its verdict" in w for w in generation.design.checks.warnings)


def test_a_mode_on_the_unit_circle_for_every_gain_gets_one_verdict_on_every_machine():
    """The paper's plant, tune's grid point d = ds = 2, observer poles -54.8, alpha 0.1: its nominal loop keeps an
    eigenvalue at z = 1 whatever b/b_hat is, computed as 1 +- 1e-12. It was stable on [0.0041, 0.18] with the
    autodetected kernel here and nowhere with OPENBLAS_CORETYPE=Prescott (tune counted 326 and 330 stable grid
    points); on the circle to STABILITY_TOLERANCE is not stable, under every kernel."""
    plant, analysis = load_and_analyze(PLANTS / "third_order.yaml")
    base = design_for(plant, analysis, force=True)
    unit = dataclasses.replace(base, b_hat=1.0, tdc_delay_samples=2, tdo_delay_samples=2, alpha=0.1,
                               tdo_gains=tuple(-float(c) for c in np.poly([-54.8, -54.8])[1:]))
    loop = sampled_loop(unit, integrator_chain(unit))
    spectrum = loop_spectrum(loop, 0.05)
    assert abs(spectrum.moved_radius - 1) < 1e-10 and spectrum.verdict == "unstable"
    assert stable_ratio_intervals(unit) == ()


def test_a_folder_below_a_file_is_missing_and_a_folder_in_place_of_a_file_is_a_missing_file(generation, tmp_path):
    (tmp_path / "file").write_text("x\n")
    below = tmp_path / "file" / "out"
    assert not generation.check(below).exists
    generation_folder = tmp_path / "out"
    generation.write(generation_folder)
    (generation_folder / "summary.json").unlink()
    (generation_folder / "summary.json").mkdir()              # a folder where a file was written
    check = generation.check(generation_folder)
    assert check.missing == ("summary.json",) and not check.current
