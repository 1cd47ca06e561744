"""The C compiler: $CC as words, a library built with the flags of the real build, and the probe that tells a
broken toolchain (a CompilerError, exit 2) from generated code that does not compile. verify's build of the
generated C and the compiled closed loop of toolchain.fastloop both go through here.
"""
from __future__ import annotations

import ctypes
import itertools
import os
import shlex
import shutil
import subprocess
from pathlib import Path
from typing import Sequence

from .errors import CompilerError

C_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fPIC", "-shared")
C_LANGUAGE = ("-x", "c")                # before each source: C, also for a C++ driver (g++, clang++)
PROBE_SOURCES = {                       # two files, as the real build has
    "iolgen_probe.c": "int iolgen_probe_twice(int x);\nint iolgen_probe(int x);\n"
                      "int iolgen_probe(int x) { return iolgen_probe_twice(x) + 1; }\n",
    "iolgen_probe_twice.c": "int iolgen_probe_twice(int x);\nint iolgen_probe_twice(int x) { return 2 * x; }\n",
}
NOT_CPLUSPLUS = '#ifdef __cplusplus\n#error "the compiler compiles C as C++"\n#endif\n'
COMPILER_SECONDS = 120                  # one compilation; beyond, the compiler is taken to hang
_working_compilers: set[tuple] = set()  # (compiler words, filesystem and noexec of the build folder) that passed


_loaded = itertools.count()             # distinct names for every library and module loaded


def numbered(stem: str) -> str:
    """stem_N, N new in this process: a library path or module name that nothing loaded before (ctypes
    and importlib would hand back what they loaded under an old one)."""
    return f"{stem}_{next(_loaded)}"


def c_compiler() -> list[str]:
    """$CC split as a shell splits it ("ccache gcc", "gcc -m64"), else gcc, else cc; a CompilerError
    (key CC) when there is none."""
    words = _split(os.environ.get("CC", ""))
    if words:
        return words
    found = shutil.which("gcc") or shutil.which("cc")
    if not found:
        raise CompilerError("no C compiler found: install gcc or set CC", key="CC")
    return [found]


def compiler_words(compiler: str | Sequence[str] | None) -> list[str]:
    """The compiler command as words: None is $CC (c_compiler), a string is split as CC is."""
    if compiler is None:
        return c_compiler()
    return _split(compiler) if isinstance(compiler, str) else list(compiler)


def _split(text: str) -> list[str]:
    try:
        return shlex.split(text)
    except ValueError as exc:
        raise CompilerError(f"CC={text!r} cannot be split into words as a shell would: {exc}", key="CC") from None


def compile_library(compiler: Sequence[str], sources: Sequence[Path], library: Path,
             include: Path | None = None) -> subprocess.CompletedProcess:
    """`compiler C_FLAGS [-I include] -o library -x c source ...`, run; CompilerError when the compiler
    cannot be run at all. (The g++ driver applies -x c to the next file only: one before each.)"""
    command = [*compiler, *C_FLAGS, *(["-I", str(include)] if include else []), "-o", str(library),
               *(word for source in sources for word in (*C_LANGUAGE, str(source)))]
    try:
        return subprocess.run(command, capture_output=True, encoding="utf-8", errors="replace",
                              timeout=COMPILER_SECONDS)
    except OSError as exc:
        raise CompilerError(f"cannot run the C compiler {shlex.join(compiler)}: {exc.strerror or exc} "
                            "(set CC to a working C compiler)", key="CC") from None
    except subprocess.TimeoutExpired:
        raise CompilerError(f"the C compiler {shlex.join(compiler)} did not finish within {COMPILER_SECONDS} s",
                            key="CC") from None


def _first_lines(text: str, count: int = 6) -> str:
    lines = text.strip().splitlines()
    return "\n    ".join(lines[:count] + (["..."] if len(lines) > count else []))


def check_compiler(compiler: Sequence[str], build_dir: Path) -> None:
    """Compile, load and call two one-line C functions with the flags of the real build, in `build_dir`.

    When that fails the toolchain is broken, not the generated code: CompilerError (exit 2) with the
    compiler's own message. A compiler that passed once on a filesystem (and mount) is not probed there again."""
    build_dir = Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    noexec = os.statvfs(build_dir).f_flag & getattr(os, "ST_NOEXEC", 0)      # a noexec bind mount shares st_dev
    key = (tuple(compiler), os.stat(build_dir).st_dev, noexec)
    if key in _working_compilers:
        return
    shown = shlex.join(compiler)
    sources = [build_dir / name for name in PROBE_SOURCES]
    for source in sources:
        source.write_text(NOT_CPLUSPLUS + PROBE_SOURCES[source.name], encoding="utf-8")
    library = build_dir / f"lib{numbered('iolgen_probe')}.so"
    built = compile_library(compiler, sources, library)
    if built.returncode != 0:
        if "compiles C as C++" in built.stderr:
            raise CompilerError(f"{shown} compiles C as C++ even with -x c: set CC to a C compiler (gcc, clang)",
                                key="CC")
        raise CompilerError(f"{shown} cannot build a C library of two lines ({' '.join([shown, *C_FLAGS])}):\n    "
                            + _first_lines(built.stderr + built.stdout), key="CC")
    if not library.is_file():
        raise CompilerError(f"{shown} exited 0 but wrote no library: is CC a C compiler?", key="CC")
    try:
        probe = ctypes.CDLL(str(library))
    except OSError as exc:
        hint = ""
        if "map segment" in str(exc) or "ermission" in str(exc):
            hint = (f" (the temporary folder {build_dir.parent} is on a filesystem mounted noexec, probably: "
                    "set TMPDIR to a folder where programs may run)")
        raise CompilerError(f"the library {shown} built cannot be loaded: {exc}{hint}", key="CC") from None
    try:
        function = probe.iolgen_probe
    except AttributeError:
        raise CompilerError(f"the library {shown} built lacks the C function it was given: is CC a C compiler?",
                            key="CC") from None
    function.argtypes, function.restype = [ctypes.c_int], ctypes.c_int
    if function(4) != 9:
        raise CompilerError(f"the library {shown} built computes 2*4+1 as {function(4)}", key="CC")
    _working_compilers.add(key)
