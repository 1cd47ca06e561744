"""The compiled-loop cache (toolchain/fastloop.py): what is loaded is what was checked, whoever can write the
folders on the way; a library cut short or under another key is built again; a full or read-only cache
falls back to a folder of the run's own and says why; the cache is pruned; docs/guarantees.md."""
from __future__ import annotations

import ctypes
import errno
import functools
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from toolchain import fastloop
from toolchain.analysis import analyze
from toolchain.cli import main
from toolchain.pipeline import design_for
from toolchain.simulation import simulate
from toolchain.spec import load_plant

ROOT = Path(__file__).resolve().parent.parent
PLANT = "plants/third_order.yaml"
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc")
# a library as someone else would plant it: its constructor runs when it is loaded
PLANTED = """#include <stdio.h>
__attribute__((constructor)) static void planted(void) { FILE *f = fopen("%s", "w"); if (f) fclose(f); }
void iolgen_loop(void) {}
"""


@functools.lru_cache(maxsize=None)
def designed(name: str):
    plant = load_plant(ROOT / "plants" / name)
    return plant, design_for(plant, analyze(plant), force=True)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache below tmp_path/cache, nothing loaded in this process yet, no note said yet."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(fastloop, "_loaded", {})
    monkeypatch.setattr(fastloop, "_noted", set(), raising=False)
    return tmp_path / "cache" / "iol-gen" / "loops"


def fresh_process(monkeypatch):
    """As a new process: nothing loaded, no note said."""
    monkeypatch.setattr(fastloop, "_loaded", {})
    monkeypatch.setattr(fastloop, "_noted", set(), raising=False)


def libraries(folder: Path) -> list[Path]:
    return sorted(path for path in folder.iterdir() if path.name.startswith("loop-"))


def replaced(path: Path, data: bytes) -> None:
    """`path` holding `data` as a new file (the old one may be mapped in this process)."""
    path.unlink()
    path.write_bytes(data)
    path.chmod(0o755)


# ---------------------------------------------------------------- High 1: someone else's library

@pytest.mark.parametrize("mode, used", [(0o777, False), (0o775, False), (0o1777, True)])
def test_a_folder_above_the_cache_that_others_may_write_is_passed_over(tmp_path, monkeypatch, capsys, mode, used):
    """Reported: only loops/ was checked, so in a shared XDG_CACHE_HOME (or ~/.cache made under umask 000)
    someone else could replace iol-gen/ and its loops/ with their own. A folder above that others may
    write is passed over for the run's own folder, with a note naming it; a sticky one (as /tmp) is used."""
    shared = tmp_path / "shared"
    loops = shared / "iol-gen" / "loops"
    loops.mkdir(parents=True, mode=0o700)
    shared.chmod(mode)
    monkeypatch.setenv("XDG_CACHE_HOME", str(shared))
    fresh_process(monkeypatch)
    loop = fastloop.closed_loop(*designed("third_order.yaml"))
    assert (loop.library.parent == loops) is used
    note = f"the compiled-loop cache is not used ({shared} may be written by others (mode {mode:o}))"
    assert (note in capsys.readouterr().err) is not used
    if not used:                                 # kept apart, in a folder removed once the library was open
        assert libraries(loops) == [] and not loop.library.parent.exists()


def test_a_folder_above_the_cache_of_another_user_is_passed_over(tmp_path, monkeypatch):
    if os.geteuid() != 0:
        pytest.skip("giving a folder to another user needs root")
    theirs = tmp_path / "theirs"
    loops = theirs / "iol-gen" / "loops"
    loops.mkdir(parents=True, mode=0o700)
    os.chown(theirs, 65534, 65534)
    monkeypatch.setenv("XDG_CACHE_HOME", str(theirs))
    fresh_process(monkeypatch)
    loop = fastloop.closed_loop(*designed("third_order.yaml"))
    assert loop.library.parent != loops and libraries(loops) == []


@pytest.mark.parametrize("linked", ["iol-gen", "loops"])
def test_a_cache_folder_that_is_a_symbolic_link_is_passed_over(cache, tmp_path, capsys, linked):
    """iol-gen/ or loops/ as a link to a folder elsewhere: the folders are opened without following links,
    and the note says it is a link (Linux answers ENOTDIR, "Not a directory", for a link to a folder)."""
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "loops").mkdir(parents=True, mode=0o700)
    link = cache.parent if linked == "iol-gen" else cache
    link.parent.mkdir(parents=True)
    link.symlink_to(elsewhere if linked == "iol-gen" else elsewhere / "loops")
    loop = fastloop.closed_loop(*designed("third_order.yaml"))
    assert loop.library.parent != cache and libraries(elsewhere / "loops") == []
    assert f"the compiled-loop cache is not used ({link} is a symbolic link)" in capsys.readouterr().err


def without_proc(monkeypatch):
    """As where /proc is not mounted: no /proc/self/fd/N reaches an open file."""
    monkeypatch.setattr(fastloop, "_descriptor_path", lambda descriptor: None)


@needs_gcc
@pytest.mark.parametrize("proc", [True, False])
def test_the_library_loaded_is_the_library_checked(tmp_path, monkeypatch, proc):
    """Reported: the library was checked, then loaded again by its path, so that loops/ swapped for a
    folder of someone else's in between ran their constructor. Here loops/ becomes a link to a folder
    of planted libraries (every name it holds) just before the load: the run loads what it checked,
    through its descriptor or, without /proc, from a private copy of the bytes checked."""
    if not proc:
        without_proc(monkeypatch)
    plant, design = designed("third_order.yaml")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "built"))
    fresh_process(monkeypatch)
    expected = simulate(plant, design)
    (tmp_path / "built").rename(tmp_path / "cache")      # a path not loaded yet (dlopen knows loaded paths)
    loops = tmp_path / "cache" / "iol-gen" / "loops"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    marker = tmp_path / "the planted constructor ran"
    (tmp_path / "planted.c").write_text(PLANTED % marker)
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(tmp_path / "planted.so"), str(tmp_path / "planted.c")],
                   check=True)
    planted = tmp_path / "planted"
    planted.mkdir(mode=0o700)
    fresh_process(monkeypatch)
    real_load, swapped = ctypes.CDLL, []

    def swapping(name, *args, **kwargs):
        if "libiolgen_probe" not in str(name) and not swapped:
            swapped.append(name)
            for library in loops.iterdir():
                shutil.copy(tmp_path / "planted.so", planted / library.name)
            loops.rename(loops.with_name("loops.checked"))
            loops.symlink_to(planted)
        return real_load(name, *args, **kwargs)

    monkeypatch.setattr(ctypes, "CDLL", swapping)
    again = fastloop.closed_loop(plant, design)
    assert swapped and again.compile_seconds == 0
    assert not marker.exists()
    assert np.array_equal(simulate(plant, design).y, expected.y)


def test_without_proc_a_loop_is_loaded_from_a_private_copy(cache, tmp_path, monkeypatch, capsys):
    """Reported: without /proc mounted every command that uses the compiled loop failed, exit 2, blaming
    the C compiler ("/proc/self/fd/4: cannot open shared object file"). The library's checked bytes are
    copied into a fresh 0700 folder, loaded from there, and the folder removed at once; the cache is used
    as ever (built once, loaded from it next time), with no note."""
    without_proc(monkeypatch)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir(mode=0o700)
    plant, design = designed("third_order.yaml")
    built = fastloop.closed_loop(plant, design)
    expected = simulate(plant, design)
    fresh_process(monkeypatch)
    again = fastloop.closed_loop(plant, design)
    assert built.compile_seconds > 0 and again.compile_seconds == 0
    assert libraries(cache) == [built.library] == [again.library]
    assert np.array_equal(simulate(plant, design).y, expected.y)
    assert list((tmp_path / "tmp").iterdir()) == [] and capsys.readouterr().err == ""


def test_without_proc_a_private_folder_that_others_may_swap_is_not_loaded_from(cache, tmp_path, monkeypatch,
                                                                               capsys):
    """The private copy is loaded by its path, so the folders above it are checked as the cache's are: a
    TMPDIR that others may write (not sticky) is refused, exit 2, naming it and the loader, not CC."""
    without_proc(monkeypatch)
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setattr(tempfile, "tempdir", str(shared))
    monkeypatch.chdir(ROOT)
    assert main(["simulate", PLANT]) == 2
    error = capsys.readouterr().err.splitlines()[-1]          # (a file name over 80 characters is cut short)
    assert error.startswith(f"iol-gen: error: {str(cache)[:60]}")
    assert ": the compiled closed loop cannot be loaded (" in error and "CC" not in error
    assert error.endswith(" may be written by others (mode 777)")


def test_a_loop_that_does_not_load_is_not_blamed_on_the_compiler(cache, monkeypatch, capsys):
    """Reported: a library built that did not load gave "<plant>: CC: gcc cannot compile the closed loop".
    It is one error naming the cache folder and the loader's message (plainer builds tried first)."""
    real_load = ctypes.CDLL

    def failing(name, *args, **kwargs):
        if "libiolgen_probe" not in str(name):
            raise OSError(f"{name}: cannot open shared object file")
        return real_load(name, *args, **kwargs)

    monkeypatch.setattr(ctypes, "CDLL", failing)
    monkeypatch.chdir(ROOT)
    assert main(["simulate", PLANT]) == 2
    error = capsys.readouterr().err.splitlines()[-1]          # (a file name over 80 characters is cut short)
    assert error.startswith(f"iol-gen: error: {str(cache)[:60]}")
    assert ": the compiled closed loop cannot be loaded (simulation.integrator: cvodes runs without it): loop-" in error
    assert error.endswith(": cannot open shared object file") and "CC" not in error and "<plant>" not in error


def test_without_proc_mounted_simulate_runs(tmp_path):
    """The reported case itself: `unshare -m` (root only), /proc unmounted, simulate twice (built, then
    from the cache) gives what it gives with /proc: exit 0, the same output, no note."""
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("unmounting /proc in a mount namespace needs root and unshare")
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    command = [sys.executable, "-m", "toolchain.cli", "simulate", PLANT, "--json"]
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "umount -l /proc && test ! -e /proc/self"],
                           capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot unmount /proc in a mount namespace here: {probe.stderr.decode().strip()}")
    with_proc = subprocess.run(command, cwd=ROOT, env={**env, "XDG_CACHE_HOME": str(tmp_path / "other")},
                               capture_output=True, text=True)
    assert with_proc.returncode == 0 and "compiled-loop cache" not in with_proc.stderr
    for _ in range(2):
        run = subprocess.run(["unshare", "-m", "sh", "-c", 'umount -l /proc && exec "$@"', "sh", *command],
                             cwd=ROOT, env=env, capture_output=True, text=True)
        assert (run.returncode, run.stdout, run.stderr) == (0, with_proc.stdout, with_proc.stderr)
    assert len(libraries(tmp_path / "cache" / "iol-gen" / "loops")) == 1


# ---------------------------------------------------------------- Medium 4: a library cut short or under another key

def test_a_truncated_library_is_built_again(tmp_path):
    """Reported: a library cut short (a power cut before the rename; it was not fsynced) killed every
    later run with SIGBUS inside dlopen, and was never built again. Its bytes are checked before the load."""
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}

    def run():
        return subprocess.run([sys.executable, "-m", "toolchain.cli", "simulate", PLANT], cwd=ROOT, env=env,
                              capture_output=True, text=True)
    intact = run()
    assert intact.returncode == 0, intact.stderr
    [library] = libraries(tmp_path / "cache" / "iol-gen" / "loops")
    data = library.read_bytes()
    replaced(library, data[:len(data) // 2])
    again = run()
    assert again.returncode == 0, again.stderr
    assert again.stdout == intact.stdout
    assert all(path.read_bytes() != data[:len(data) // 2] for path in libraries(library.parent))


def test_a_library_under_another_key_is_built_again(cache, monkeypatch):
    """Reported: a library under another plant's key was loaded unchecked (tracking rms 4130 instead of
    0.0016). Its name carries a check of its key and bytes: a mismatch is built again."""
    one, other = designed("third_order.yaml"), designed("third_order_tuned.yaml")
    first = fastloop.closed_loop(*one)
    second = fastloop.closed_loop(*other)
    expected = simulate(*other)
    replaced(second.library, first.library.read_bytes())
    fresh_process(monkeypatch)
    again = fastloop.closed_loop(*other)
    assert again.compile_seconds > 0
    assert np.array_equal(simulate(*other).y, expected.y)


def test_the_library_is_flushed_before_its_rename(cache, monkeypatch):
    """Reported: the library was renamed into the cache unflushed (a power cut could leave it cut short):
    it is fsynced before the rename, and the folder after."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(descriptor):
        events.append(("fsync", Path(os.readlink(f"/proc/self/fd/{descriptor}")).name))
        return real_fsync(descriptor)

    def rename(source, target, **folders):
        events.append(("rename", Path(source).name, Path(target).name))
        return real_replace(source, target, **folders)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", rename)
    loop = fastloop.closed_loop(*designed("third_order.yaml"))
    [renamed] = [event for event in events if event[0] == "rename" and event[2] == loop.library.name]
    at = events.index(renamed)
    assert ("fsync", renamed[1]) in events[:at]
    assert ("fsync", "loops") in events[at + 1:]


# ---------------------------------------------------------------- Medium 9: a full or read-only cache

@pytest.fixture
def small_filesystem(tmp_path):
    """A tmpfs of 256 kB (root only: other users cannot mount; the test is skipped for them)."""
    folder = tmp_path / "small"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k,mode=0700", "tmpfs", str(folder)],
                             capture_output=True, text=True) if shutil.which("mount") else None
    if mounted is None or mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "--lazy", str(folder)], check=True)


def test_a_full_cache_falls_back_to_a_folder_of_the_runs_own(small_filesystem, monkeypatch, capsys):
    """Reported: simulate on a full cache failed, exit 2, blaming the C compiler and the file <plant>. It
    runs, the loop in a folder of its own, and a note names the cache and the cause."""
    loops = small_filesystem / "iol-gen" / "loops"
    loops.mkdir(parents=True, mode=0o700)
    with open(small_filesystem / "filler", "wb", buffering=0) as filler, pytest.raises(OSError):
        while True:
            filler.write(b"\0" * 4096)
    monkeypatch.setenv("XDG_CACHE_HOME", str(small_filesystem))
    monkeypatch.chdir(ROOT)
    fresh_process(monkeypatch)
    assert main(["simulate", PLANT]) == 0
    error = capsys.readouterr().err
    assert f"iol-gen: note: the compiled-loop cache is not used ({loops}: No space left on device)" in error
    assert "CC" not in error and "<plant>" not in error and libraries(loops) == []


def test_a_read_only_cache_is_read_and_a_new_loop_kept_elsewhere(tmp_path, monkeypatch, capsys):
    """A read-only cache: what it holds is loaded; a loop it lacks is kept in the run's own folder, with a
    note naming the cache and the cause (a read-only filesystem, or for a user whom modes stop, 0500)."""
    base = tmp_path / "cache"
    base.mkdir()
    if os.geteuid() == 0:                        # modes do not stop root: a tmpfs remounted read-only
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m,mode=0700", "tmpfs", str(base)],
                                 capture_output=True) if shutil.which("mount") else None
        if mounted is None or mounted.returncode != 0:
            pytest.skip("cannot mount a tmpfs here")
    monkeypatch.setenv("XDG_CACHE_HOME", str(base))
    fresh_process(monkeypatch)
    loops = base / "iol-gen" / "loops"
    try:
        kept = fastloop.closed_loop(*designed("third_order.yaml"))
        if os.geteuid() == 0:
            subprocess.run(["mount", "-o", "remount,ro", str(base)], check=True)
            cause = "Read-only file system"
        else:
            loops.chmod(0o500)
            cause = "Permission denied"
        fresh_process(monkeypatch)
        assert fastloop.closed_loop(*designed("third_order.yaml")).compile_seconds == 0
        other = fastloop.closed_loop(*designed("third_order_tuned.yaml"))
        assert other.compile_seconds > 0 and other.library.parent != loops
        assert f"the compiled-loop cache is not used ({loops}: {cause})" in capsys.readouterr().err
        assert libraries(loops) == [kept.library]
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", "--lazy", str(base)], check=True)
        else:
            loops.chmod(0o700)


def test_a_loop_that_can_be_kept_nowhere_is_one_error_naming_the_cause(cache, monkeypatch, capsys):
    """Neither the cache nor the run's own folder can take the library: exit 2, one error naming the
    folders and the cause, not the C compiler."""
    real_write = os.write

    def full(descriptor, data):
        if Path(os.readlink(f"/proc/self/fd/{descriptor}")).name.startswith(".loop-"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(descriptor, data)

    monkeypatch.setattr(os, "write", full)
    monkeypatch.chdir(ROOT)
    assert main(["simulate", PLANT]) == 2
    error = capsys.readouterr().err.splitlines()           # (a file name over 80 characters is cut short)
    assert error[-1].startswith(f"iol-gen: error: {str(cache)[:60]}")
    assert ": the compiled loop can be kept nowhere: " in error[-1]
    assert error[-1].endswith(": No space left on device (free some space, or set XDG_CACHE_HOME and TMPDIR "
                              "to writable folders)")
    assert f"iol-gen: note: the compiled-loop cache is not used ({cache}: No space left on device)" in "\n".join(error)


# ---------------------------------------------------------------- Low 14: pruning, a relative XDG_CACHE_HOME

def test_a_relative_xdg_cache_home_is_ignored(tmp_path, monkeypatch):
    """The XDG rule: a relative XDG_CACHE_HOME is invalid and ignored (it named a folder below wherever
    iol-gen was run)."""
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")
    assert fastloop.cache_folder() == tmp_path / ".cache" / "iol-gen" / "loops"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "absolute"))
    assert fastloop.cache_folder() == tmp_path / "absolute" / "iol-gen" / "loops"


def test_the_cache_is_pruned_least_recently_used_first(cache, monkeypatch):
    """Reported: the cache was never pruned (each tune adds libraries). After a loop is kept, the least
    recently used libraries (a load touches its file) go until CACHE_BYTES hold the rest; staging files
    of killed runs go after STALE_SECONDS."""
    plant, design = designed("third_order.yaml")
    a = fastloop.closed_loop(plant, design)
    b = fastloop.closed_loop(*designed("third_order_tuned.yaml"))
    c = fastloop.closed_loop(plant, design, controller="numdiff")
    for age, loop in enumerate((a, b, c)):
        os.utime(loop.library, (1000 + age, 1000 + age))
    fresh_process(monkeypatch)
    assert fastloop.closed_loop(plant, design).library == a.library            # used again: now the newest
    stale, live = cache / ".loop-x.so.1.1.tmp", cache / ".loop-y.so.2.2.tmp"
    stale.write_bytes(b"")
    live.write_bytes(b"")
    os.utime(stale, (time.time() - fastloop.STALE_SECONDS - 60,) * 2)
    sizes = {loop.library: loop.library.stat().st_size for loop in (a, b, c)}
    c.library.unlink()
    monkeypatch.setattr(fastloop, "CACHE_BYTES", sizes[a.library] + sizes[c.library])
    again = fastloop.closed_loop(plant, design, controller="numdiff")
    assert again.compile_seconds > 0
    assert libraries(cache) == sorted([a.library, again.library])
    assert not stale.exists() and live.exists()
