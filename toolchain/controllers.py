"""The generated controllers, loaded to be run: the C compiled and loaded with ctypes, the Python imported.

What `verify`, `simulate --implementation c|python` and the API's generated_controller share, for one input and
for m inputs (CompiledMimoController): write a fresh generation, compile it with the probed compiler, load it, and
say what the user must fix (PlantError) apart from what the code does wrong (GeneratedCodeError).
"""
from __future__ import annotations

import ctypes
import importlib.util
import shlex
from pathlib import Path
from typing import Sequence

from .analysis import Analysis
from .closed_loop import sample_count
from .compiler import C_FLAGS, check_compiler, compile_library, compiler_words, numbered
from .design import Design
from .errors import CompilerError, PlantError
from .pipeline import generate
from .spec import PlantSpec

REAL_BYTES = {"double": 8, "float": 4}


class GeneratedCodeError(Exception):
    """The generated code could not be compiled, loaded or run (a failed verification, exit 1)."""


class CompiledController:
    """The generated C in a shared library, loaded with ctypes: `step(y, r) -> u`, and `reset(y0, u0)`
    (NAME_init_at); it starts as NAME_init leaves it.

    The state is a byte buffer of sizeof(NAME_state_t), which a two-line helper compiled beside the
    generated file reports (the generated files are not touched).
    """

    def __init__(self, library: Path, name: str, precision: str):
        try:
            lib = ctypes.CDLL(str(library))
            state_size, real_size = lib.iolgen_verify_state_size, lib.iolgen_verify_real_size
            self._init = getattr(lib, f"{name}_init")
            self._init_at = getattr(lib, f"{name}_init_at")
            self._step = getattr(lib, f"{name}_step")
        except (OSError, AttributeError) as exc:    # the probe's library loaded from here: the code's fault
            raise GeneratedCodeError(f"the compiled C cannot be loaded: {exc}") from None
        real = ctypes.c_double if precision == "double" else ctypes.c_float
        state_size.restype = real_size.restype = ctypes.c_size_t
        real_bytes = real_size()
        if real_bytes != REAL_BYTES[precision]:
            raise GeneratedCodeError(f"{name}_real_t has {real_bytes} bytes, but the design says "
                                     f"precision: {precision} ({REAL_BYTES[precision]} bytes)")
        self._init.argtypes, self._init.restype = [ctypes.c_void_p], None
        self._init_at.argtypes, self._init_at.restype = [ctypes.c_void_p, real, real], None
        self._step.argtypes, self._step.restype = [ctypes.c_void_p, real, real], real
        self._state = ctypes.create_string_buffer(state_size())
        self._init(self._state)

    def reset(self, y0: float = 0.0, u0: float = 0.0) -> None:
        self._init_at(self._state, y0, u0)

    def step(self, y: float, r: float) -> float:
        return float(self._step(self._state, y, r))


class CompiledMimoController(CompiledController):
    """The generated MIMO C loaded with ctypes: `step(y, r) -> list` (NAME_step with arrays of m) and
    `reset(y0, u0)` (NAME_init_at with arrays of m)."""

    def __init__(self, library: Path, name: str, precision: str, outputs: int):
        super().__init__(library, name, precision)
        self._vector = (ctypes.c_double if precision == "double" else ctypes.c_float) * outputs
        pointer = ctypes.POINTER(self._vector._type_)
        self._init_at.argtypes, self._init_at.restype = [ctypes.c_void_p, pointer, pointer], None
        self._step.argtypes, self._step.restype = [ctypes.c_void_p, pointer, pointer, pointer], None

    def reset(self, y0: Sequence[float] = (), u0: Sequence[float] = ()) -> None:
        self._init_at(self._state, self._array(y0), self._array(u0))

    def step(self, y: Sequence[float], r: Sequence[float]) -> list[float]:
        u = self._vector()
        self._step(self._state, self._array(y), self._array(r), u)
        return [float(v) for v in u]

    def _array(self, values: Sequence[float]):
        values = list(values) or [0.0] * len(self._vector())
        return self._vector(*values)


def compile_controller(source_dir: Path, name: str, precision: str, build_dir: Path,
                       compiler: str | Sequence[str] | None = None, outputs: int = 1) -> CompiledController:
    """Compile source_dir/NAME.c with `$CC -std=c99 -O2 -ffp-contract=off -fPIC -shared` and load it
    (`outputs` > 1: the MIMO API, CompiledMimoController).

    The compiler is probed first (check_compiler): a broken toolchain is a CompilerError, code that
    does not compile or load a GeneratedCodeError."""
    build_dir = Path(build_dir)
    words = compiler_words(compiler)
    check_compiler(words, build_dir)
    sizes = build_dir / "iolgen_verify_sizes.c"
    sizes.write_text(f'#include <stddef.h>\n#include "{name}.h"\n'
                     "size_t iolgen_verify_state_size(void);\n"
                     "size_t iolgen_verify_real_size(void);\n"
                     f"size_t iolgen_verify_state_size(void) {{ return sizeof({name}_state_t); }}\n"
                     f"size_t iolgen_verify_real_size(void) {{ return sizeof({name}_real_t); }}\n", encoding="utf-8")
    library = build_dir / f"lib{numbered(name)}.so"
    built = compile_library(words, [Path(source_dir) / f"{name}.c", sizes], library, include=Path(source_dir))
    if built.returncode != 0:
        raise GeneratedCodeError(f"the C does not compile ({' '.join([shlex.join(words), *C_FLAGS])}):\n"
                                 + "\n".join(built.stderr.strip().splitlines()[:10]))
    if outputs > 1:
        return CompiledMimoController(library, name, precision, outputs)
    return CompiledController(library, name, precision)


def load_python_controller(path: Path):
    """A `Controller()` of the generated Python module at `path`."""
    try:
        spec = importlib.util.spec_from_file_location(numbered(f"iolgen_verify_{Path(path).stem}"), path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.Controller()
    except Exception as exc:        # whatever the file does wrong is a verification failure
        raise GeneratedCodeError(f"the generated Python fails to load: {type(exc).__name__}: {exc}") from None


def write_fresh(plant: PlantSpec, analysis: Analysis, folder: Path) -> Design:
    """Generate the code of `plant` into `folder` (also when the design checks fail); its design."""
    generation = generate(plant, analysis, force=True)
    folder.mkdir(parents=True, exist_ok=True)
    for file_name, text in generation.files.items():
        (folder / file_name).write_text(text, encoding="utf-8")
    return generation.design


def generated_controller(plant: PlantSpec, analysis: Analysis, language: str, build_dir: Path,
                         compiler: str | Sequence[str] | None = None):
    """Freshly generated code as a controller with `step(y, r) -> u` and `reset(y0, u0)` (MIMO: lists of m):
    'c' (compiled, loaded with ctypes) or 'python'."""
    source_dir = Path(build_dir) / "generated"
    design = write_fresh(plant, analysis, source_dir)
    if language == "c":
        try:
            return compile_controller(source_dir, plant.name, design.precision, Path(build_dir) / "build", compiler,
                                      outputs=len(plant.outputs))
        except CompilerError as exc:
            raise exc.located(plant.file) from None
    if language == "python":
        return load_python_controller(source_dir / f"{plant.name}.py")
    raise ValueError(f"language must be 'c' or 'python', got {language!r}")


def check_verifiable(plant: PlantSpec, sample_time: float, generated: Path | None, max_steps: int) -> None:
    """What verify needs before anything runs: the simulation block, a run within `max_steps`, and in the folder
    `generated` (when given) NAME.h, NAME.c and NAME.py; a PlantError otherwise."""
    if plant.simulation is None:
        raise plant.error("simulation", "verify runs the closed loop of the simulation block; the file has none")
    sample_count(plant, sample_time, max_steps)
    if generated is not None:
        for suffix in (".h", ".c", ".py"):
            if not (Path(generated) / f"{plant.name}{suffix}").is_file():
                raise PlantError(f"{Path(generated) / (plant.name + suffix)} does not exist (the folder should hold "
                                 f"what `iol-gen generate {plant.file} -o DIR` writes)", plant.file, "--generated")


def probed_compiler(plant: PlantSpec, compiler: str | Sequence[str] | None, build_dir: Path) -> list[str]:
    """The compiler's words, probed in `build_dir` (check_compiler): a broken toolchain stops here, before the
    run, as a CompilerError located at the plant file."""
    words = compiler_words(compiler)
    try:
        check_compiler(words, build_dir)
    except CompilerError as exc:
        raise exc.located(plant.file) from None
    return words
