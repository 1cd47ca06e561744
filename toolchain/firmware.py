"""`iol-gen firmware` (`make firmware`): per plant, a folder a firmware engineer copies into a project.

    iol-gen firmware [OUTDIR] [--plants FILE ...] [--precision float|double] [--force] [--check]

For every plant file with a design block and a controller (default: plants/*.yaml; not the
unicycle, whose decoupling matrix is singular), OUTDIR/NAME/ (default
firmware/NAME/) holds NAME.h and NAME.c, as `iol-gen generate` writes them, and main.c: a
minimal example that calls NAME_step once per sample, whose header comment is the integration
note (call rate, state size, units, precision, non-finite and saturation behaviour, compile
flags). Every plant is generated before anything is written; each folder is replaced
atomically. A design that fails its checks stops the run unless --force is given (then the
note lists the failures). --check writes nothing and says whether each folder is current.
"""
from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

from .analysis import analyze
from .c_flags import CORTEX_M4F_FLAGS, REQUIRED_FLAGS, STRICT_FLAGS
from .errors import PlantError
from .freshness import FolderCheck, check_folder
from .keywords import with_values
from .lower import lower, operation_counts, state_bytes
from .output import check_not_input, write_folder
from .pipeline import Generation, generate
from .render import built_in_template, render_template
from .spec import input_files, load_plant

EXAMPLE_TEMPLATE = ("c", "example_main.c.jinja")   # (target, file) under templates/
EXAMPLE_SAMPLES = 1000                   # samples the example's main runs before it returns
NOTE_WIDTH = 90                          # characters of a wrapped line of the note


def firmware_plants(folder: Path) -> list[Path]:
    """The plant files in `folder` that have a design block, sorted by name, except those no controller can
    be generated for (not well defined: the unicycle's decoupling matrix is singular)."""
    return [path for path in sorted(Path(folder).glob("*.yaml"))
            if (plant := load_plant(path)).design is not None and analyze(plant).well_defined]


def firmware_generation(path: Path, precision: str | None = None, force: bool = False) -> Generation:
    """The generated controller of one plant file, in `precision` (default: the file's)."""
    values = {} if precision is None else {"precision": precision}
    plant = with_values(load_plant(path), **values)
    return generate(plant, analyze(plant), None, force)


def firmware_files(generation: Generation) -> dict[str, str]:
    """NAME.h, NAME.c and the example main.c of one generated controller."""
    name = generation.plant.name
    files = {f"{name}.h": generation.files[f"{name}.h"], f"{name}.c": generation.files[f"{name}.c"],
             "main.c": render_example(generation)}
    return dict(sorted(files.items()))


def render_example(generation: Generation) -> str:
    """main.c with the integration note, rendered as render.py renders NAME.h and NAME.c."""
    spec = lower(generation.design, generation.plant.sha256)
    return render_template(built_in_template(*EXAMPLE_TEMPLATE), spec=spec, code=spec.code["c"],
                           counts=operation_counts(spec), state_bytes=state_bytes(spec),
                           note=_note(generation))


def package(paths: Sequence[Path], out_dir: Path, precision: str | None = None,
            force: bool = False) -> list[Path]:
    """Write OUTDIR/NAME/ for every plant file; returns the folders written."""
    generations = [firmware_generation(path, precision, force) for path in paths]
    names = [g.plant.name for g in generations]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise PlantError(f"two plant files are named {', '.join(repeated)}; each needs its own folder",
                         key="name")
    folders = [Path(out_dir) / name for name in names]
    inputs = [file for generation in generations for file in input_files(generation.plant)]
    for folder in folders:
        check_not_input(folder, [*paths, *inputs])
    for generation, folder in zip(generations, folders):
        write_folder(firmware_files(generation), folder)
    return folders


def check_package(paths: Sequence[Path], out_dir: Path, precision: str | None = None,
                  force: bool = False) -> list[FolderCheck]:
    """`iol-gen firmware --check`: whether OUTDIR/NAME/ holds what `package` would write, for every plant file;
    writes nothing."""
    generations = [firmware_generation(path, precision, force) for path in paths]
    return [check_folder(firmware_files(generation), Path(out_dir) / generation.plant.name)
            for generation in generations]


def _note(generation: Generation) -> dict:
    """The printed pieces of the integration note (the template lays them out)."""
    design, plant = generation.design, generation.plant
    if plant.is_mimo:
        return {**_note_parts(generation), **_mimo_signals(generation)}
    output = f"{plant.outputs[0]} = {_comment_safe(str(plant.h[0]))} (h[0] of the plant file)"
    if design.input_limits is None:
        saturation = ("none in the controller. TDC needs the input that was really applied in "
                      "its delay line: where the actuator saturates, set design.input_limits "
                      "and regenerate, rather than clipping the returned value.")
    else:
        low, high = design.input_limits
        saturation = (f"the returned u is clipped to [{float(low)!r}, {float(high)!r}] "
                      "(design.input_limits), and the clipped value is what the delay line holds: "
                      "apply it unchanged.")
    return {**_note_parts(generation), "output": output, "input": str(plant.inputs[0]),
            "saturation": _wrap(saturation, NOTE_WIDTH)}


def _mimo_signals(generation: Generation) -> dict:
    """The note's signals and saturation for a MIMO plant: one line per output, the inputs in order."""
    design, plant = generation.design, generation.plant
    outputs = [f"y[{i}]: {name} = {_comment_safe(str(h))} (h[{i}] of the plant file)"
               for i, (name, h) in enumerate(zip(plant.outputs, plant.h))]
    inputs = ", ".join(f"u[{j}] = {name}" for j, name in enumerate(plant.inputs))
    if design.input_limits is None:
        saturation = ("none in the controller. TDC needs the inputs that were really applied in its delay line: "
                      "where an actuator saturates, set design.input_limits and regenerate, rather than clipping "
                      "the returned values.")
    else:
        limits = ", ".join(f"{name} to [{float(low)!r}, {float(high)!r}]"
                           for name, (low, high) in zip(plant.inputs, design.input_limits))
        saturation = (f"each returned u[j] is clipped to its limits ({limits}; design.input_limits), and the "
                      "clipped values are what the delay line holds: apply them unchanged.")
    return {"output": outputs, "input": inputs, "saturation": _wrap(saturation, NOTE_WIDTH)}


def _note_parts(generation: Generation) -> dict:
    """The parts of the integration note that do not depend on the number of inputs."""
    design = generation.design
    if design.precision == "double":
        precision = ("On an FPU with single precision only (Cortex-M4F, M33) double runs in "
                     "software helpers (__aeabi_dadd ...): use design.precision: float, or "
                     "iol-gen firmware --precision float.")
    else:
        precision = ("Single precision runs on the FPU of a Cortex-M4F or M33; nothing is "
                     "promoted to double.")
    if design.checks.passed:
        checks = ["Design checks: passed (iol-gen checks the design before it generates code)."]
    else:
        checks = ["Design checks FAILED; generated anyway (--force):"]
        for failure in design.checks.failures:
            lines = _wrap(_comment_safe(failure), NOTE_WIDTH - 4)
            checks += [f"  - {lines[0]}", *(f"    {line}" for line in lines[1:])]
    return {
        "sample_time": repr(float(design.sample_time)),
        "rate": f"{1.0 / design.sample_time:g}",
        "precision": _wrap(precision, NOTE_WIDTH),
        "required_flags": " ".join(REQUIRED_FLAGS),
        "cortex_m4f_flags": " ".join(CORTEX_M4F_FLAGS),
        "strict_flags": _wrap(" ".join(STRICT_FLAGS), NOTE_WIDTH - 6),
        "checks": checks,
        "example_samples": EXAMPLE_SAMPLES,
    }


def _wrap(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False)


def _comment_safe(text: str) -> str:
    """Text that cannot end the C comment it is printed in."""
    return text.replace("*/", "* /")
