"""Outputs lose nothing: iol-gen replaces only folders and files it wrote, whole or not at all.

Each reported failure has a test here that failed on the earlier code (one temporary sibling swapped in
by two renames, the folder's previous contents deleted whatever they were)."""
from __future__ import annotations

import errno
import multiprocessing
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from toolchain import output
from toolchain.errors import OutputError
from toolchain.output import MANIFEST, check_not_input, write_file, write_folder

from conftest import ROOT


def snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry below `folder`: file bytes, link targets, '<dir>' for folders."""
    found = {}
    for path in sorted(folder.rglob("*")):
        key = path.relative_to(folder).as_posix()
        found[key] = os.readlink(path) if path.is_symlink() else "<dir>" if path.is_dir() else path.read_bytes()
    return found


def leftovers(parent: Path, name: str = "gen") -> list[str]:
    """Staging folders and the lock of `name` left in `parent`."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))


# ---------------------------------------------------------------- what is replaced, what is refused

def test_write_replaces_its_own_folder_and_lists_what_it_wrote(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n", "b.h": "2\n"}, target)
    write_folder({"a.c": "3\n"}, target)
    assert sorted(p.name for p in target.iterdir()) == [MANIFEST, "a.c"]
    assert (target / "a.c").read_text() == "3\n"
    # the manifest is sha256sum's format: `sha256sum -c` checks the folder
    check = subprocess.run(["sha256sum", "-c", MANIFEST], cwd=target, capture_output=True, text=True)
    assert check.returncode == 0 and check.stdout == "a.c: OK\n"
    assert leftovers(tmp_path) == []


def test_a_folder_iol_gen_did_not_write_is_refused_and_left_as_it_was(tmp_path):
    """Reported: `generate -o DIR` on a project folder deleted its sources and the plant file (exit 0)."""
    project = tmp_path / "project"
    (project / "src").mkdir(parents=True)
    (project / "plant.yaml").write_text("name: demo\n")
    (project / "src" / "main.c").write_text("int main(void) { return 0; }\n")
    (project / "link").symlink_to("src/main.c")
    before = snapshot(project)
    with pytest.raises(OutputError) as refused:
        write_folder({"demo.c": "x\n"}, project)
    assert refused.value.file == str(project)
    assert "did not write" in refused.value.message and "link, plant.yaml, src" in refused.value.message
    assert snapshot(project) == before
    assert leftovers(tmp_path, "project") == []


def test_an_empty_folder_is_written_into(tmp_path):
    target = tmp_path / "gen"
    target.mkdir()
    write_folder({"a.c": "1\n"}, target)
    assert (target / "a.c").read_text() == "1\n"


def test_files_a_user_added_to_an_iol_gen_folder_are_kept(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n", "b.h": "2\n"}, target)
    (target / "NOTES.md").write_text("mine\n")
    (target / "build" / "obj").mkdir(parents=True)
    (target / "build" / "obj" / "a.o").write_bytes(b"\x7fELF")
    (target / "latest").symlink_to("a.c")
    inode = (target / "NOTES.md").stat().st_ino
    write_folder({"a.c": "3\n"}, target)
    assert snapshot(target) == {MANIFEST: snapshot(target)[MANIFEST], "a.c": b"3\n", "NOTES.md": b"mine\n",
                                "build": "<dir>", "build/obj": "<dir>", "build/obj/a.o": b"\x7fELF",
                                "latest": "a.c"}
    assert (target / "NOTES.md").stat().st_ino == inode          # carried over as a hard link, not copied
    assert leftovers(tmp_path) == []


def test_a_generated_file_changed_since_is_refused(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n", "b.h": "2\n"}, target)
    (target / "a.c").write_text("my fix\n")
    before = snapshot(target)
    with pytest.raises(OutputError, match=r"a\.c changed since iol-gen wrote it"):
        write_folder({"a.c": "3\n"}, target)
    assert snapshot(target) == before
    (target / "b.h").unlink()                    # deleting a generated file loses nothing: not refused
    (target / "a.c").write_text("1\n")
    write_folder({"a.c": "3\n"}, target)
    assert (target / "a.c").read_text() == "3\n"


def test_a_user_file_with_the_name_of_a_new_file_is_refused(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n"}, target)
    (target / "b.h").write_text("mine\n")
    with pytest.raises(OutputError, match=r"b\.h was not written by iol-gen"):
        write_folder({"a.c": "1\n", "b.h": "2\n"}, target)
    assert (target / "b.h").read_text() == "mine\n"


def test_a_folder_written_before_manifests_counts_when_summary_lists_exactly_its_files(tmp_path):
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "a.c").write_text("old\n")
    (legacy / "summary.json").write_text('{"files": ["a.c"]}\n')
    write_folder({"a.c": "new\n", "summary.json": '{"files": ["a.c"]}\n'}, legacy)
    assert (legacy / "a.c").read_text() == "new\n" and (legacy / MANIFEST).is_file()
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.c").write_text("old\n")
    (other / "main.c").write_text("mine\n")
    (other / "summary.json").write_text('{"files": ["a.c"]}\n')
    with pytest.raises(OutputError, match="did not write"):
        write_folder({"a.c": "new\n"}, other)


def test_a_file_at_the_output_path_is_refused(tmp_path):
    target = tmp_path / "gen"
    target.write_text("data\n")
    with pytest.raises(OutputError, match="not a folder"):
        write_folder({"a.c": "1\n"}, target)
    assert target.read_text() == "data\n"


@pytest.mark.parametrize("where", [".", ".."])
def test_the_current_folder_and_those_above_it_are_refused(tmp_path, monkeypatch, where):
    """Reported: `-o .` failed with an internal error and left a lock file."""
    here = tmp_path / "work"
    here.mkdir()
    monkeypatch.chdir(here)
    with pytest.raises(OutputError, match="current folder"):
        write_folder({"a.c": "1\n"}, where)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"] and not list(here.iterdir())


def test_an_output_that_is_or_holds_an_input_is_refused(tmp_path):
    plant = tmp_path / "project" / "plant.yaml"
    plant.parent.mkdir()
    plant.write_text("name: demo\n")
    check_not_input(tmp_path / "project" / "gen", [plant, None])
    with pytest.raises(OutputError, match="is the input"):
        check_not_input(plant, [plant], "--csv")
    with pytest.raises(OutputError, match="holds the input"):
        check_not_input(tmp_path / "project", [plant])
    (tmp_path / "alias").symlink_to(tmp_path / "project")
    with pytest.raises(OutputError, match="holds the input"):
        check_not_input(tmp_path / "alias", [plant])


# ---------------------------------------------------------------- symbolic links

def test_a_symlinked_output_folder_is_written_through(tmp_path):
    """Reported: the link was replaced by a new folder while its target kept the stale code."""
    real = tmp_path / "real"
    link = tmp_path / "link"
    link.symlink_to(real)                         # dangling at first: the folder is made at its target
    write_folder({"a.c": "1\n"}, link)
    write_folder({"a.c": "2\n"}, link)
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert (real / "a.c").read_text() == "2\n"
    assert leftovers(tmp_path, "real") == [] and leftovers(tmp_path, "link") == []


def test_write_file_writes_through_a_symlink_and_refuses_a_folder(tmp_path):
    real, link = tmp_path / "real.csv", tmp_path / "run.csv"
    link.symlink_to(real)
    write_file("a,b\r\n", link)
    assert link.is_symlink() and real.read_bytes() == b"a,b\r\n"
    with pytest.raises(OutputError, match="is a folder"):
        write_file("x", tmp_path)


# ---------------------------------------------------------------- the swap

class Boom(Exception):
    pass


def watch_target(monkeypatch, target: Path, allowed: list[dict]) -> list[dict]:
    """Snapshot `target` before and after every rename, exchange and removal; each must be in `allowed`."""
    seen = []

    def look():
        state = snapshot(target) if target.is_dir() else None
        seen.append(state)
        assert state in allowed, f"the target was neither the old nor the new folder: {state}"

    def watched(function):
        def call(*args, **kwargs):
            look()
            result = function(*args, **kwargs)
            look()
            return result
        return call

    for name in ("rename", "rmdir", "unlink"):
        monkeypatch.setattr(output.os, name, watched(getattr(os, name)))
    monkeypatch.setattr(output.shutil, "rmtree", watched(output.shutil.rmtree))
    monkeypatch.setattr(output, "_exchange", watched(output._exchange))
    return seen


def test_the_target_is_at_every_step_the_old_or_the_new_folder(tmp_path, monkeypatch):
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n", "b.h": "old\n"}, target)
    (target / "NOTES.md").write_text("mine\n")
    old = snapshot(target)
    exchanges = []
    real_exchange = output._exchange
    monkeypatch.setattr(output, "_exchange", lambda a, b: exchanges.append(real_exchange(a, b)) or exchanges[-1])
    write_folder({"a.c": "new\n"}, tmp_path / "probe")            # what the new folder will look like
    new = {**snapshot(tmp_path / "probe"), "NOTES.md": b"mine\n"}
    seen = watch_target(monkeypatch, target, [old, new])
    write_folder({"a.c": "new\n"}, target)
    assert exchanges == [True], "this filesystem has no RENAME_EXCHANGE (the fallback is tested below)"
    assert seen[0] == old and seen[-1] == new and snapshot(target) == new


def test_without_exchange_two_renames_are_used_and_a_failed_second_one_restores(tmp_path, monkeypatch):
    """The fallback where the kernel or filesystem has no RENAME_EXCHANGE (documented window)."""
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n"}, target)
    monkeypatch.setattr(output, "_exchange", lambda a, b: False)
    write_folder({"a.c": "new\n"}, target)
    assert (target / "a.c").read_text() == "new\n" and leftovers(tmp_path) == []
    real_rename = os.rename
    failed = []

    def rename(source, destination):
        if Path(destination) == target and not failed:          # the new folder into place
            failed.append(source)
            raise Boom("rename failed")
        real_rename(source, destination)

    monkeypatch.setattr(output.os, "rename", rename)
    with pytest.raises(Boom):
        write_folder({"a.c": "newer\n"}, target)
    assert failed and (target / "a.c").read_text() == "new\n" and leftovers(tmp_path) == []


def test_a_failure_midway_leaves_the_previous_folder(tmp_path, monkeypatch):
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n", "b.h": "old\n"}, target)
    before = snapshot(target)
    real_fsync = os.fsync
    calls = []

    def failing_fsync(fd):
        calls.append(fd)
        if len(calls) == 3:                      # the manifest and a.c were written
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(output.os, "fsync", failing_fsync)
    with pytest.raises(OutputError, match="cannot write: No space left on device") as failed:
        write_folder({"a.c": "new\n", "b.h": "new\n"}, target)
    assert failed.value.file == str(target)
    assert snapshot(target) == before and leftovers(tmp_path) == []


KILLED = textwrap.dedent("""\
    import os, sys
    sys.path.insert(0, {root!r})
    from toolchain import output
    real = output._exchange
    def exchange_then_die(a, b):
        if {after}:
            real(a, b)
        os._exit(9)                    # like SIGKILL: no cleanup runs
    output._exchange = exchange_then_die
    output.write_folder({{"a.c": "new\\n"}}, {target!r})
""")


@pytest.mark.parametrize("after", [False, True], ids=["before-the-exchange", "after-the-exchange"])
def test_a_run_killed_at_the_swap_leaves_a_whole_folder_and_the_next_run_cleans_up(tmp_path, after):
    """Reported: a kill between the two renames left no output folder; a reused PID blocked later runs."""
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n"}, target)
    (target / "NOTES.md").write_text("mine\n")
    killed = subprocess.run([sys.executable, "-c", KILLED.format(root=str(ROOT), after=after, target=str(target))])
    assert killed.returncode == 9
    assert (target / "a.c").read_text() == ("new\n" if after else "old\n")
    assert (target / "NOTES.md").read_text() == "mine\n"
    assert len([name for name in leftovers(tmp_path) if "iol-gen-" in name and not name.endswith("lock")]) == 1
    write_folder({"a.c": "next\n"}, target)
    assert (target / "a.c").read_text() == "next\n" and (target / "NOTES.md").read_text() == "mine\n"
    assert leftovers(tmp_path) == []


def test_a_leftover_staging_folder_does_not_block_and_what_a_user_put_there_moves_in(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n"}, target)
    stale = tmp_path / ".gen.iol-gen-stale_01"    # as a killed run leaves it: a manifest, our files
    stale.mkdir()
    (stale / "a.c").write_text("half")
    (stale / MANIFEST).write_text(f"{'0' * 64}  a.c\n")
    (stale / "rescued.txt").write_text("mine\n")
    old_code = tmp_path / f".gen.old-{os.getpid()}"    # the earlier code's name: not ours to touch
    old_code.mkdir()
    (old_code / "a.c").write_text("older\n")
    write_folder({"a.c": "2\n"}, target)
    assert (target / "a.c").read_text() == "2\n" and (target / "rescued.txt").read_text() == "mine\n"
    assert not stale.exists() and (old_code / "a.c").read_text() == "older\n"
    other = tmp_path / ".gen.iol-gen-x.iol-gen-abcdefgh"    # the staging of a folder named gen.iol-gen-x
    other.mkdir()
    (other / "a.c").write_text("theirs\n")
    write_folder({"a.c": "3\n"}, target)
    assert (other / "a.c").read_text() == "theirs\n"


def _writer(target, tag, rounds):
    for _ in range(rounds):
        write_folder({f"f{i}.txt": f"{tag}\n" * 2000 for i in range(8)}, target)


def test_concurrent_writers_do_not_interleave(tmp_path):
    target = tmp_path / "gen"
    processes = [multiprocessing.Process(target=_writer, args=(target, tag, 15)) for tag in ("A", "B")]
    for p in processes:
        p.start()
    for p in processes:
        p.join(60)
        assert p.exitcode == 0
    contents = {(target / f"f{i}.txt").read_text() for i in range(8)}
    assert len(contents) == 1                     # all files from the same run
    assert leftovers(tmp_path) == []


# ---------------------------------------------------------------- the lock

def test_the_lock_does_not_follow_a_planted_symlink(tmp_path):
    """Reported: the lock file followed a planted symlink and truncated its target."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (tmp_path / ".gen.iol-gen-lock").symlink_to(victim)
    with pytest.raises(OutputError, match="symbolic link"):
        write_folder({"a.c": "1\n"}, tmp_path / "gen")
    assert victim.read_text() == "precious\n" and not (tmp_path / "gen").exists()


def test_the_lock_does_not_truncate_a_planted_hard_link_and_is_removed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    os.link(victim, tmp_path / ".gen.iol-gen-lock")
    write_folder({"a.c": "1\n"}, tmp_path / "gen")
    assert victim.read_text() == "precious\n"
    assert leftovers(tmp_path) == []


# ---------------------------------------------------------------- modes, errors, single files

MODES = textwrap.dedent("""\
    import os, stat, sys
    sys.path.insert(0, {root!r})
    os.umask({umask})
    from toolchain.output import write_file, write_folder
    write_folder({{"a.c": "1\\n"}}, "deep/gen")
    write_file("x", "one.txt")
    print(" ".join(oct(stat.S_IMODE(os.stat(p).st_mode)) for p in ("deep", "deep/gen", "deep/gen/a.c", "one.txt")))
""")


@pytest.mark.parametrize("umask, modes", [(0o022, "0o755 0o755 0o644 0o644"), (0o077, "0o700 0o700 0o600 0o600"),
                                          (0o002, "0o775 0o775 0o664 0o664")])
def test_modes_follow_the_umask(tmp_path, umask, modes):
    """Reported: folders came out 0700 and files 0600 whatever the umask."""
    result = subprocess.run([sys.executable, "-c", MODES.format(root=str(ROOT), umask=umask)], cwd=tmp_path,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == modes.split()


def test_a_path_that_cannot_be_a_folder_is_an_output_error_with_the_reason(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="cannot write: Not a directory") as failed:
        write_folder({"a.c": "1\n"}, tmp_path / "file" / "gen")
    assert failed.value.file == str(tmp_path / "file" / "gen")
    with pytest.raises(OutputError, match="cannot write: No such file or directory"):
        write_file("x", tmp_path / "no" / "such.csv")
    with pytest.raises(OutputError, match="cannot write"):
        write_file("x", "/proc/iol-gen-test.csv")          # /proc refuses new files, also to root


def test_write_file_replaces_atomically(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    write_file("old", target)
    monkeypatch.setattr(output.os, "replace", lambda *a: (_ for _ in ()).throw(OSError(errno.EBUSY, "busy")))
    with pytest.raises(OutputError, match="busy"):
        write_file(b"new", target)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


# ---------------------------------------------------------------- through the command line

PAPER = ROOT / "plants" / "third_order.yaml"


def cli(*args: str, cwd: Path = ROOT, umask: int | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toolchain.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)},
                          preexec_fn=None if umask is None else (lambda: os.umask(umask)))


def test_generate_into_a_project_folder_is_refused_and_loses_nothing(tmp_path):
    project = tmp_path / "project"
    (project / "src").mkdir(parents=True)
    (project / "src" / "main.c").write_text("int main(void) { return 0; }\n")
    (project / "notes.md").write_text("mine\n")
    before = snapshot(project)
    result = cli("generate", str(PAPER), "-o", str(project), "--force")
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.splitlines() == [f"iol-gen: error: {project}: --output: is a folder iol-gen did not write "
                                          "(it holds notes.md, src); iol-gen replaces its output folder as a whole, "
                                          "so give a new or empty folder, or one iol-gen wrote"]
    assert snapshot(project) == before and leftovers(tmp_path, "project") == []


def test_generate_into_the_folder_of_the_plant_file_or_the_current_one_is_refused(tmp_path):
    """Reported: `-o .` failed with an internal error and left a lock file."""
    plant = tmp_path / "third_order.yaml"
    plant.write_bytes(PAPER.read_bytes())
    holds = cli("generate", str(plant), "-o", ".", "--force", cwd=tmp_path)
    assert holds.returncode == 2 and f"--output: the output holds the input {plant}" in holds.stderr
    here = tmp_path / "empty"
    here.mkdir()
    current = cli("generate", str(plant), "-o", ".", "--force", cwd=here)
    assert current.returncode == 2 and "is the current folder" in current.stderr, current.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "third_order.yaml"] and not list(here.iterdir())
    assert plant.read_bytes() == PAPER.read_bytes()


@pytest.mark.parametrize("option", ["--csv", "--plot"])
def test_simulate_output_onto_the_plant_file_is_refused(tmp_path, option):
    """Reported: `simulate --csv PLANT.yaml` overwrote the plant file."""
    plant = tmp_path / "third_order.yaml"
    plant.write_bytes(PAPER.read_bytes())
    result = cli("simulate", str(plant), option, str(plant), "--duration", "0.01")
    assert result.returncode == 2 and f"{option}: the output is the input {plant}" in result.stderr
    assert plant.read_bytes() == PAPER.read_bytes()


def test_an_unwritable_output_is_exit_2_with_the_path_and_the_reason(tmp_path):
    """Reported: write errors were internal errors. (Root ignores mode bits: a path under a file instead.)"""
    (tmp_path / "file").write_text("x")
    target = tmp_path / "file" / "gen"
    result = cli("generate", str(PAPER), "-o", str(target), "--force")
    assert result.returncode == 2
    assert result.stderr.startswith(f"iol-gen: error: {target}: --output: cannot write: Not a directory")


def test_generate_modes_follow_the_umask_and_the_main_job_keeps_the_rules(tmp_path):
    plant = tmp_path / "third_order.yaml"
    plant.write_bytes(PAPER.read_bytes())
    result = cli("generate", str(plant), "-o", str(tmp_path / "out"), "--force", umask=0o027)
    assert result.returncode == 0, result.stderr
    assert {oct(p.stat().st_mode & 0o777) for p in (tmp_path / "out").iterdir()} == {"0o640"}
    assert oct((tmp_path / "out").stat().st_mode & 0o777) == "0o750"
    mine = tmp_path / "generated" / "third_order"
    mine.mkdir(parents=True)
    (mine / "third_order.c").write_text("/* my own */\n")
    main_job = cli(str(plant), "--force", cwd=tmp_path)
    assert main_job.returncode == 2 and "generated/third_order: is a folder iol-gen did not write" in main_job.stderr
    assert (mine / "third_order.c").read_text() == "/* my own */\n"


def test_an_os_error_outside_the_outputs_is_exit_2_with_the_path(monkeypatch, capsys):
    """A temporary folder that cannot be made (here: no space) is the machine's refusal, not a bug."""
    from toolchain.cli import main
    import toolchain.verification as verify_stage

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/tmp/iol-gen-verify-x")

    monkeypatch.setattr(verify_stage.tempfile, "TemporaryDirectory", no_space)
    monkeypatch.chdir(ROOT)
    assert main(["verify", "plants/third_order.yaml"]) == 2
    assert capsys.readouterr().err == "iol-gen: error: /tmp/iol-gen-verify-x: No space left on device\n"


def test_the_umask_is_read_without_being_changed(monkeypatch):
    """Setting the umask to read it back applies, for a moment, to every thread's files: where the
    kernel reports it (/proc/self/status), it is only read."""
    import toolchain.output as output_module
    if not Path("/proc/self/status").read_text(encoding="ascii").count("Umask:"):
        pytest.skip("this kernel does not report the umask in /proc/self/status")
    calls = []
    monkeypatch.setattr(output_module.os, "umask", lambda mask: calls.append(mask) or 0o022)
    assert output_module._umask() == int(
        next(line for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines()
             if line.startswith("Umask:")).split()[1], 8)
    assert calls == []


def test_a_missing_folder_is_named_not_the_staging_file(tmp_path):
    """The error names the folder that is missing, not the hidden staging name inside it."""
    target = tmp_path / "nodir" / "run.csv"
    with pytest.raises(output.OutputError) as info:
        output.write_file("t\n", target)
    message = str(info.value)
    assert f"({tmp_path / 'nodir'})" in message and ".iol-gen-" not in message
