"""The C compiler: a broken toolchain (exit 2, the compiler's message) is told from generated code that
fails verification (exit 1); CC is split as a shell splits it; temporary folders go on SIGTERM too."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from toolchain.cli import main
from toolchain.errors import CompilerError

from conftest import ROOT

import toolchain.compiler as compiler_stage
check_compiler, c_compiler = compiler_stage.check_compiler, compiler_stage.c_compiler

GCC = shutil.which("gcc")
GXX = shutil.which("g++")
needs_gcc = pytest.mark.skipif(GCC is None, reason="no gcc")
PLANT = "plants/third_order.yaml"
# a C++ driver that ignores -x c, as a stand-in for one: g++ compiles a .c file as C++ by default
CXX_IGNORING_X = """#!/bin/sh
for a do shift; case "$a" in -x|c) ;; *) set -- "$@" "$a";; esac; done
exec g++ "$@"
"""


@pytest.fixture(autouse=True)
def at_the_root(monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(compiler_stage, "_working_compilers", set())     # every test probes afresh


def probe(compiler: list[str], tmp_path: Path) -> CompilerError | None:
    try:
        check_compiler(compiler, tmp_path / "build")
    except CompilerError as exc:
        return exc
    return None


# ---------------------------------------------------------------- CC as words

@pytest.mark.parametrize("text, words", [
    ("gcc", ["gcc"]), ("ccache gcc", ["ccache", "gcc"]), ("gcc -m64", ["gcc", "-m64"]),
    ("'/opt/my tools/gcc' -O0", ["/opt/my tools/gcc", "-O0"]),
])
def test_cc_is_split_as_a_shell_splits_it(monkeypatch, text, words):
    monkeypatch.setenv("CC", text)
    assert c_compiler() == words


def test_an_unsplittable_cc_is_a_compiler_error(monkeypatch):
    monkeypatch.setenv("CC", "gcc 'unbalanced")
    with pytest.raises(CompilerError, match="cannot be split") as refused:
        c_compiler()
    assert refused.value.key == "CC"


@needs_gcc
@pytest.mark.parametrize("compiler", [["gcc", "-m64"], ["env", "gcc"]], ids=["gcc -m64", "a launcher (env gcc)"])
def test_a_compiler_with_flags_or_a_launcher_passes_the_probe(tmp_path, compiler):
    """Reported: CC="ccache gcc" and CC="gcc -m64" were taken as generated code failing verification."""
    assert probe(compiler, tmp_path) is None


# ---------------------------------------------------------------- broken toolchains

@needs_gcc
@pytest.mark.parametrize("compiler, message", [
    (["/bin/true"], "exited 0 but wrote no library"),
    (["no-such-compiler-iolgen"], "cannot run the C compiler no-such-compiler-iolgen: No such file or directory"),
    (["gcc", "-fno-such-option-iolgen"], "unrecognized command-line option"),
    ([sys.executable], "cannot build a C library of two lines"),
])
def test_a_broken_toolchain_is_a_compiler_error_with_the_compilers_message(tmp_path, compiler, message):
    error = probe(compiler, tmp_path)
    assert isinstance(error, CompilerError) and error.key == "CC" and message in error.message, error


@pytest.mark.skipif(GXX is None, reason="no g++")
def test_a_cplusplus_driver_compiles_the_c_as_c(tmp_path):
    """g++ is told -x c before every source (it applies -x c to the next file only)."""
    assert probe([GXX], tmp_path) is None


@pytest.mark.skipif(GXX is None, reason="no g++")
def test_a_compiler_that_compiles_c_as_cplusplus_is_refused_clearly(tmp_path):
    wrapper = tmp_path / "cxx"
    wrapper.write_text(CXX_IGNORING_X)
    wrapper.chmod(0o755)
    error = probe([str(wrapper)], tmp_path)
    assert isinstance(error, CompilerError) and "compiles C as C++" in error.message, error


@needs_gcc
def test_the_probe_runs_once_per_compiler_and_filesystem(tmp_path, monkeypatch):
    runs = []
    real_run = subprocess.run
    monkeypatch.setattr(compiler_stage.subprocess, "run", lambda *a, **k: runs.append(a[0]) or real_run(*a, **k))
    check_compiler([GCC], tmp_path / "one")
    check_compiler([GCC], tmp_path / "two")               # the same filesystem
    assert len(runs) == 1
    check_compiler([GCC, "-m64"], tmp_path / "two")
    assert len(runs) == 2


@pytest.fixture
def noexec_folder(tmp_path):
    """A tmpfs mounted noexec (root only: other users cannot mount; the test is skipped for them)."""
    folder = tmp_path / "noexec"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "noexec,size=16m", "tmpfs", str(folder)],
                             capture_output=True, text=True) if shutil.which("mount") else None
    if mounted is None or mounted.returncode != 0:
        pytest.skip("cannot mount a noexec tmpfs here (needs root)")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "--lazy", str(folder)], check=True)   # lazy: a failed dlopen may hold it a while


@needs_gcc
def test_a_noexec_temporary_folder_is_a_compiler_error_naming_it(noexec_folder):
    """Reported: a noexec TMPDIR gave an internal error."""
    error = probe([GCC], noexec_folder / "probe")
    assert isinstance(error, CompilerError), error
    assert "noexec" in error.message and str(noexec_folder / "probe") in error.message and "TMPDIR" in error.message
    shutil.rmtree(noexec_folder / "probe")
    env = {**os.environ, "TMPDIR": str(noexec_folder)}
    result = subprocess.run([sys.executable, "-m", "toolchain.cli", "verify", PLANT], cwd=ROOT, env=env,
                            capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(f"iol-gen: error: {PLANT}: CC: ") and "noexec" in result.stderr
    assert list(noexec_folder.iterdir()) == []             # the temporary folder was removed


@needs_gcc
def test_a_noexec_bind_mount_of_a_probed_filesystem_is_probed_again(tmp_path):
    """A bind mount shares the filesystem (st_dev) of what it shows: the probe's memory keys on noexec too."""
    shown, mirror = tmp_path / "shown", tmp_path / "mirror"
    shown.mkdir()
    mirror.mkdir()
    bound = subprocess.run(["mount", "--bind", str(shown), str(mirror)], capture_output=True)
    if bound.returncode != 0:
        pytest.skip("cannot bind-mount here (needs root)")
    try:
        subprocess.run(["mount", "-o", "remount,bind,noexec", str(mirror)], check=True)
        assert probe([GCC], shown) is None
        error = probe([GCC], mirror)
        assert isinstance(error, CompilerError) and "noexec" in error.message, error
    finally:
        subprocess.run(["umount", "--lazy", str(mirror)], check=True)


# ---------------------------------------------------------------- through the command line

@pytest.mark.parametrize("command", [["verify", PLANT], ["simulate", PLANT, "--implementation", "c"]])
def test_a_broken_compiler_is_exit_2_not_a_failed_verification(monkeypatch, capsys, command):
    """Reported: CC=/bin/true gave an internal error, a missing compiler a failed verification (exit 1)."""
    for compiler in ("/bin/true", "no-such-compiler-iolgen"):
        monkeypatch.setenv("CC", compiler)
        assert main(command) == 2
        err = capsys.readouterr().err
        assert err.splitlines()[-1].startswith(f"iol-gen: error: {PLANT}: CC: ") and "Traceback" not in err, err


@pytest.mark.skipif(GXX is None, reason="no g++")
def test_verify_passes_with_gxx_and_with_a_launcher(monkeypatch, capsys):
    for compiler in (GXX, "env gcc -m64"):
        monkeypatch.setenv("CC", compiler)
        assert main(["verify", PLANT, "--json"]) == 0, capsys.readouterr()
        capsys.readouterr()


def _terminated_run(tmp_path: Path, command: list[str], ready) -> subprocess.CompletedProcess:
    """Run the CLI with its own TMPDIR, send SIGTERM once `ready(tmpdir)` holds (polled, at most 60 s)."""
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    # the compiler hangs (sleeps) so that the run is surely inside the compilation when terminated
    env = {**os.environ, "TMPDIR": str(tmpdir), "CC": "sh -c 'exec sleep 60' cc"}
    process = subprocess.Popen([sys.executable, "-m", "toolchain.cli", *command], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    try:
        while not ready(tmpdir):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "the run never reached the compiler"
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


@pytest.mark.parametrize("command", [["verify", PLANT], ["simulate", PLANT, "--implementation", "c"]])
def test_sigterm_while_compiling_removes_the_temporary_folders(tmp_path, command):
    """Reported: temporary folders were left behind on SIGTERM."""
    compiling = lambda tmpdir: any(tmpdir.glob("iol-gen-*/**/iolgen_probe*.c"))   # noqa: E731
    result = _terminated_run(tmp_path, command, compiling)
    assert result.returncode == 128 + signal.SIGTERM, result.stderr
    assert result.stderr.strip().splitlines()[-1] == "iol-gen: terminated"
    assert list((tmp_path / "tmp").iterdir()) == []
