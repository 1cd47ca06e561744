"""Outputs, third round (issue 21): no output replaces any file a command reads, a FIFO, a device or
/dev/stdout is written into and stays what it is, a replaced file keeps its mode, and `tune --write`
keeps an alias's own comment and a CRLF file's line ends.

Each test failed on the earlier code: only the plant file was protected (the reference samples CSV
was replaced, exit 0), write_file renamed a regular file over whatever the path reached (a FIFO, a
device node, the file behind /dev/stdout) with mode 0666 less the umask."""
from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from toolchain import output
from toolchain.cli import main
from toolchain.errors import OutputError
from toolchain.output import write_file, write_folder
from toolchain.tuning import tuned_text

from conftest import PLANTS, ROOT

PAPER = (PLANTS / "third_order.yaml").read_text()
SAMPLES = "t, r\n0, 0\n0.01, 1\n"
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="making a device node needs root")


def samples_plant(folder: Path, csv_name: str = "r.csv") -> tuple[Path, Path]:
    """The paper's plant, 50 samples long, its command read from the CSV `csv_name` (relative to it)."""
    plant = folder / "third_order.yaml"
    csv_path = folder / csv_name
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    csv_path.write_text(SAMPLES)
    plant.write_text(PAPER.replace("duration: 10", "duration: 0.05").replace(
        "reference: {kind: step, value: 1.0}", f"reference: {{kind: samples, file: {csv_name}}}"))
    return plant, csv_path


def cli(*args: str, cwd: Path = ROOT, stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toolchain.cli", *args], cwd=cwd, stdout=stdout,
                          stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})


def null_device(path: Path) -> Path:
    """A character device like /dev/null (1, 3) at `path`."""
    os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    return path


# ---------------------------------------------------------------- every input is protected (High 2)

@pytest.mark.parametrize("command, option", [
    (["simulate", "{plant}", "--csv", "{csv}"], "--csv"),
    (["simulate", "{plant}", "--plot", "{csv}"], "--plot"),
    (["report", "{plant}", "-o", "{csv}"], "--output"),
    (["sweep", "{plant}", "--runs", "2", "--workers", "1", "--plot", "{csv}"], "--plot"),
    (["tune", "{plant}", "--free", "tdo.alpha", "--write", "{csv}"], "--write"),
])
def test_no_output_replaces_the_reference_samples(tmp_path, capsys, command, option):
    """Reported: simulate --csv, --plot, report -o, tune --write and sweep --plot onto the plant's reference
    samples CSV replaced it, exit 0."""
    plant, csv_path = samples_plant(tmp_path)
    argv = [part.format(plant=plant, csv=csv_path) for part in command]
    assert main(argv) == 2
    assert capsys.readouterr().err == (f"iol-gen: error: {csv_path}: {option}: the output is the input {csv_path}: "
                                       "give another path\n")
    assert csv_path.read_text() == SAMPLES


def test_a_hard_link_to_the_samples_is_the_input_too(tmp_path, capsys):
    """Found by the review: the check compared resolved paths only; the same file under another name (here a
    hard link; a bind mount likewise) was not told from it."""
    plant, csv_path = samples_plant(tmp_path)
    other = tmp_path / "elsewhere.csv"
    os.link(csv_path, other)
    assert main(["simulate", str(plant), "--csv", str(other)]) == 2
    assert capsys.readouterr().err == (f"iol-gen: error: {other}: --csv: the output is the input {csv_path}: "
                                       "give another path\n")
    assert csv_path.read_text() == SAMPLES


@as_root
def test_the_samples_through_a_bind_mount_are_the_input(tmp_path, capsys):
    """Reported by the review: `mount --bind p pb; simulate p/plant.yaml --csv pb/r.csv` replaced the CSV, exit 0.
    The output (a file, or a folder holding the input) is compared by device and inode as well."""
    plant, csv_path = samples_plant(tmp_path / "p")
    mirror = tmp_path / "pb"
    mirror.mkdir()
    if subprocess.run(["mount", "--bind", str(tmp_path / "p"), str(mirror)], capture_output=True).returncode != 0:
        pytest.skip("mount --bind is not allowed here")
    try:
        assert main(["simulate", str(plant), "--csv", str(mirror / "r.csv")]) == 2
        assert "--csv: the output is the input" in capsys.readouterr().err
        assert main(["generate", str(plant), "-o", str(mirror)]) == 2
        assert "--output: the output holds the input" in capsys.readouterr().err
        assert csv_path.read_text() == SAMPLES
    finally:
        subprocess.run(["umount", str(mirror)], check=True)


def test_no_output_folder_holds_the_reference_samples(tmp_path, capsys, monkeypatch):
    """generate -o, the main job's generated/NAME/ and firmware's OUTDIR/NAME/ on the folder of the samples:
    refused, naming the input (these folders were refused before only as folders iol-gen did not write)."""
    plant, csv_path = samples_plant(tmp_path, "data/r.csv")
    assert main(["generate", str(plant), "-o", str(tmp_path / "data"), "--force"]) == 2
    assert capsys.readouterr().err == (f"iol-gen: error: {tmp_path / 'data'}: --output: the output holds the input "
                                       f"{csv_path}: give another path\n")
    monkeypatch.chdir(tmp_path)
    plant, csv_path = samples_plant(tmp_path, "generated/third_order/r.csv")
    assert main([str(plant), "--force"]) == 2
    assert f"generated/third_order: the output holds the input {csv_path}" in capsys.readouterr().err
    plant, csv_path = samples_plant(tmp_path, "firmware/third_order/r.csv")
    assert main(["firmware", "--plants", str(plant), "--force"]) == 2
    assert f"firmware/third_order: the output holds the input {csv_path}" in capsys.readouterr().err
    assert csv_path.read_text() == SAMPLES
    assert [p.name for p in (tmp_path / "firmware" / "third_order").iterdir()] == ["r.csv"]


# ---------------------------------------------------------------- streams stay streams (High 3)

def regular_csv(plant: Path, capsys) -> bytes:
    """The CSV simulate --csv writes to a regular file."""
    out = plant.parent / "regular.csv"
    assert main(["simulate", str(plant), "--csv", str(out)]) == 0
    capsys.readouterr()
    return out.read_bytes()


def read_in_thread(path: Path) -> tuple[threading.Thread, list[bytes]]:
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(path.read_bytes()), daemon=True)
    reader.start()
    return reader, got


def test_simulate_csv_onto_a_fifo_writes_the_stream_and_leaves_the_fifo(tmp_path, capsys):
    """Reported: a FIFO given as output became a regular file (its reader got nothing)."""
    plant, _ = samples_plant(tmp_path)
    fifo = tmp_path / "run.csv"
    os.mkfifo(fifo)
    reader, got = read_in_thread(fifo)
    assert main(["simulate", str(plant), "--csv", str(fifo)]) == 0
    reader.join(timeout=60)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert capsys.readouterr().out.endswith(f"wrote {fifo}\n")
    assert got == [regular_csv(plant, capsys)]


@as_root
def test_an_output_onto_a_device_node_writes_into_it_and_keeps_the_device(tmp_path):
    device = null_device(tmp_path / "null")
    write_file("t,r\n0,1\n", device)
    info = os.lstat(device)
    assert stat.S_ISCHR(info.st_mode) and info.st_rdev == os.makedev(1, 3)


@as_root
def test_simulate_csv_to_dev_stdout_leaves_the_device_behind_it(tmp_path):
    """Reported: `simulate --csv /dev/stdout > /dev/null` as root replaced /dev/null with a regular file.
    Here stdout is a device node like /dev/null made in tmp_path; /dev/null itself is checked after."""
    plant, _ = samples_plant(tmp_path)
    device = null_device(tmp_path / "null")
    with open(device, "w") as stdout:
        result = cli("simulate", str(plant), "--csv", "/dev/stdout", stdout=stdout)
    assert result.returncode == 0, result.stderr
    assert stat.S_ISCHR(os.lstat(device).st_mode) and os.lstat(device).st_rdev == os.makedev(1, 3)
    with open(os.devnull, "w") as stdout:
        assert cli("simulate", str(plant), "--csv", "/dev/stdout", stdout=stdout).returncode == 0
    assert stat.S_ISCHR(os.lstat(os.devnull).st_mode)


def test_dev_stdout_appended_to_a_log_is_written_at_its_end(tmp_path, capsys):
    """`--csv /dev/stdout >> log`: the CSV goes after what the log held, before the lines printed after
    it; the log is the same file (nothing renamed over it)."""
    plant, _ = samples_plant(tmp_path)
    log = tmp_path / "log"
    log.write_text("earlier\n")
    inode = log.stat().st_ino
    with open(log, "a") as stdout:
        result = cli("simulate", str(plant), "--csv", "/dev/stdout", stdout=stdout)
    assert result.returncode == 0, result.stderr
    assert log.stat().st_ino == inode
    earlier, csv_bytes, printed = log.read_bytes().partition(regular_csv(plant, capsys))
    assert earlier == b"earlier\n" and csv_bytes
    assert printed.startswith(b"simulate third_order:") and printed.endswith(b"\nwrote /dev/stdout\n")


def test_dev_stdout_into_a_closed_pipe_ends_quietly_as_printing_does(tmp_path):
    """`--csv /dev/stdout | head -c1`: exit 141 without a message, as any output into a closed pipe."""
    plant, _ = samples_plant(tmp_path)
    run = subprocess.run(f"{sys.executable} -m toolchain.cli simulate {plant} --csv /dev/stdout "
                         f"--duration 2 | head -c1 >/dev/null; echo \"${{PIPESTATUS[0]}}\"",
                         shell=True, executable="/bin/bash", cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.stdout == "141\n" and "error" not in run.stderr


def test_descriptor_paths_are_told_from_files(tmp_path):
    pid = os.getpid()
    for path in ("/dev/stdout", "/dev/fd/1", "/proc/self/fd/1", f"/proc/{pid}/fd/1", "/proc/thread-self/fd/1"):
        assert output._descriptor_link(path) == (pid, 1), path
    (tmp_path / "out").symlink_to("/dev/stderr")
    assert output._descriptor_link(tmp_path / "out") == (pid, 2)
    (tmp_path / "fd").mkdir()
    (tmp_path / "fd" / "1").write_text("")
    assert output._descriptor_link(tmp_path / "fd" / "1") is None
    assert output._descriptor_link(tmp_path / "missing") is None


def test_a_folder_or_a_socket_where_a_file_is_expected_is_refused(tmp_path):
    (tmp_path / "folder").mkdir()
    with pytest.raises(OutputError, match="is a folder; give a file name"):
        write_file("x", tmp_path / "folder")
    server = socket.socket(socket.AF_UNIX)
    try:
        server.bind(str(tmp_path / "sock"))
        with pytest.raises(OutputError, match="is a socket"):
            write_file("x", tmp_path / "sock")
    finally:
        server.close()
    assert stat.S_ISSOCK(os.lstat(tmp_path / "sock").st_mode) and (tmp_path / "folder").is_dir()


def test_a_folder_output_on_a_stream_is_refused_before_anything_is_made(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="exists and is not a folder"):
        write_folder({"a.c": "1\n"}, fifo)
    with pytest.raises(OutputError, match="names an open file"):
        write_folder({"a.c": "1\n"}, "/dev/stdout")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo"]        # no lock file left beside it


# ---------------------------------------------------------------- modes (Low 11)

def test_a_replaced_file_keeps_its_permission_bits(tmp_path, capsys):
    """Reported: replacing an existing output reset its mode (0600 became 0644)."""
    plant, _ = samples_plant(tmp_path)
    out = tmp_path / "run.csv"
    out.write_text("old\n")
    out.chmod(0o600)
    assert main(["simulate", str(plant), "--csv", str(out)]) == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o600 and out.read_text().startswith("t,r,")
    out.chmod(0o4750)                                  # set-user-id is not carried over to the new file
    write_file("new\n", out)
    assert stat.S_IMODE(out.stat().st_mode) == 0o750
    write_file("new\n", tmp_path / "fresh.csv")
    assert stat.S_IMODE((tmp_path / "fresh.csv").stat().st_mode) == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ---------------------------------------------------------------- tune --write (Low 13)

ALIASED = """\
name: demo
design:
  sample_time: &ts 0.001    # Ts
  reference_model: {poles: [-2, -2]}
  tdc:
    b_hat: *ts   # b_hat's own
    delay: 0.002
  tdo:
    alpha: &a 0.8
    delay: *a
"""


def test_an_aliased_b_hat_keeps_its_own_comment_not_the_anchors():
    """Reported: b_hat given as *ts was written with sample_time's comment (# Ts), its own comment moved
    to a line of its own."""
    written = tuned_text(ALIASED, {("tdc", "b_hat"): 4.5})
    assert written == ALIASED.replace("b_hat: *ts   # b_hat's own", "b_hat: 4.5   # b_hat's own")
    no_comment = ALIASED.replace("   # b_hat's own", "")
    assert tuned_text(no_comment, {("tdc", "b_hat"): 4.5}) == no_comment.replace("b_hat: *ts", "b_hat: 4.5")


def test_an_aliased_last_key_takes_its_comment_back_from_the_next_block():
    text = ALIASED.replace("    b_hat: *ts   # b_hat's own\n    delay: 0.002\n",
                           "    delay: 0.002\n    b_hat: *ts   # last of tdc\n")
    assert tuned_text(text, {("tdc", "b_hat"): 4.5}) == text.replace("*ts   # last", "4.5   # last")


def test_an_aliased_key_in_a_flow_mapping_or_aliased_gains_get_no_other_comment():
    """In a flow mapping the line's comment is the mapping's (it was written inside the braces, with the
    anchor's comment); gains given as *g and replaced by poles took the anchor's comment too."""
    flow = ALIASED.replace("  tdc:\n    b_hat: *ts   # b_hat's own\n    delay: 0.002\n",
                           "  tdc: {b_hat: *ts, delay: 0.002}   # tdc\n")
    assert tuned_text(flow, {("tdc", "b_hat"): 4.5}) == flow.replace("{b_hat: *ts,", "{b_hat: 4.5,")
    gains = ALIASED.replace("  tdo:\n", "  k: &k [-100, -1000]\n  tdo:\n    gains: *k   # own gains\n")
    written = tuned_text(gains, {("tdo", "poles"): [-5, -5]})
    assert "    poles: [-5, -5] # own gains\n" in written and written.count("#") == gains.count("#")


def test_a_crlf_file_keeps_its_line_ends(tmp_path):
    """Reported: the rewritten design block had LF line ends (and a CR before each comment's end) in a
    CRLF file."""
    plain = (PLANTS / "third_order.yaml").read_text()
    crlf = plain.replace("\n", "\r\n")
    written = tuned_text(crlf, {("tdo", "alpha"): 0.25})
    assert written == tuned_text(plain, {("tdo", "alpha"): 0.25}).replace("\n", "\r\n")
    assert "\r\r" not in written and written.count("\n") == written.count("\r\n")


def test_tune_write_on_a_crlf_file_with_an_aliased_b_hat(tmp_path, capsys):
    """The command line: the written file has CRLF line ends only, and b_hat its value and own comment."""
    text = PAPER.replace("    gain: 4\n", "    gain: &four 4   # b_m\n").replace(
        "    b_hat: 4\n", "    b_hat: *four   # the paper's b_hat\n")
    source = tmp_path / "paper.yaml"
    source.write_bytes(text.replace("\n", "\r\n").encode())
    out = tmp_path / "tuned.yaml"
    assert main(["tune", str(source), "--free", "tdc.b_hat", "--write", str(out), "--json"]) == 0
    b_hat = json.loads(capsys.readouterr().out)["designs"][0]["design"]["tdc"]["b_hat"]
    data = out.read_bytes()
    assert data.count(b"\n") == data.count(b"\r\n") and b"\r\r" not in data
    line = next(line for line in data.decode().splitlines() if "b_hat:" in line)
    assert line.split("#")[0].rstrip() == f"    b_hat: {b_hat:g}" and line.endswith("# the paper's b_hat")
    assert line.index("#") == "    b_hat: *four   # ".index("#")        # the comment stays in its column


@pytest.mark.parametrize("name, shown", [("r\\ud800.csv", r"'r\ud800.csv'"), ("r\\0.csv", r"'r\x00.csv'")])
def test_a_samples_file_name_no_path_can_hold_is_a_located_error(tmp_path, capsys, name, shown):
    """Found by the review: a lone surrogate or a NUL in simulation.reference.file was an internal error (exit 3:
    UnicodeEncodeError, ValueError: embedded null byte) in analyze, simulate and report."""
    plant, _ = samples_plant(tmp_path)
    plant.write_text(plant.read_text().replace("file: r.csv", f'file: "{name}"'))
    for command in (["analyze", str(plant)], ["simulate", str(plant)],
                    ["report", str(plant), "-o", str(tmp_path / "r.html")]):
        assert main(command) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"iol-gen: error: {plant}:") and err.endswith(
            f": simulation.reference.file: {shown} cannot name a file: it holds a NUL character or a lone surrogate, "
            "which no path can hold\n"), err
