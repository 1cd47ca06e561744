"""The main job: plant file -> analysis -> design and its checks -> generated code, written atomically.
A square MIMO plant takes the same path with its own analysis and design (toolchain.mimo)."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__           # the package's metadata (toolchain/__init__ reads it on first use)
from .analysis import Analysis, AnalysisLimits, analyze
from .design import Design, DesignChecks, checks_json, json_number, make_design
from .expr import Limits
from .figures import rounded, snapped
from .freshness import FolderCheck, check_folder, settled_files
from .loop import plant_linearization
from .lower import lower, operation_counts, state_bytes
from .mimo.analysis import MimoAnalysis
from .mimo.design import MimoDesign, MimoDesignChecks, make_mimo_design, mimo_checks_json
from .mimo.simulation import steady_inputs
from .output import write_folder
from .plant_model import output_function
from .render import render
from .simulation import steady_input
from .spec import PlantSpec, load_plant
from .terminal import json_text


@dataclass(frozen=True)
class Generation:
    """What one generation produced: the files (name -> text) and the summary printed with them."""
    plant: PlantSpec
    analysis: Analysis | MimoAnalysis
    design: Design | MimoDesign
    files: dict[str, str]
    summary: dict

    @property
    def checks(self) -> DesignChecks | MimoDesignChecks:
        """The design checks (`.passed`, `.failures`); failed ones were generated only with force."""
        return self.design.checks

    def write(self, out_dir: str | Path) -> None:
        """Replace the folder `out_dir` by exactly these files, atomically (as `iol-gen generate -o`); where
        the folder's summary.json has figures that agree with these within toolchain.figures' tolerance, it
        keeps them (a regeneration on another machine changes no byte)."""
        write_folder(settled_files(self.files, Path(out_dir)), Path(out_dir))

    def check(self, out_dir: str | Path) -> FolderCheck:
        """Whether `out_dir` holds exactly what `write(out_dir)` would leave there; writes nothing
        (`iol-gen generate --check`). `.current` is the answer, `.describe()` and `.diff` say what differs."""
        return check_folder(self.files, out_dir)

    def to_json(self) -> dict:
        """The summary (summary.json, `iol-gen generate --json`)."""
        return copy.deepcopy(self.summary)

    @property
    def start_note(self) -> str:
        """What firmware must do to start the controller, when the operating point's output is not 0."""
        return _start_note(self.summary["start"], self.plant.name, self.plant.is_mimo)


def _start_note(start: dict, name: str, mimo: bool) -> str:
    """Generation.start_note; for a MIMO plant the outputs and inputs are lists, and said in the plural."""
    outputs = start["output"] if mimo else [start["output"]]
    inputs = start["input"] if mimo or start["input"] is None else [start["input"]]
    if not any(outputs):
        return ""
    def listed(values) -> str:
        return "(" + ", ".join(f"{v:.6g}" for v in values) + ")" if mimo else f"{values[0]:.6g}"
    s, holds, are = ("s", "hold", "are") if mimo else ("", "holds", "is")
    held = (f"{'u0 = ' if mimo else ''}{listed(inputs)} at the operating point" if inputs is not None else
            f"the operating point is not an equilibrium of the design model: the input{s} that {holds} it where it "
            f"starts")
    return (f"the output{s} {are} {listed(outputs)} at the operating point, not 0: firmware must start the controller "
            f"with {name}_init_at(&state, y, u0) (Python: Controller.reset(y, u0)), y the measured output{s} and u0 "
            f"the input{s} that {holds} the plant there ({held}); {name}_init starts it at y = 0, u = 0 and kicks the "
            f"actuator{s}")


def operating_start(plant: PlantSpec) -> dict:
    """The bumpless start at the operating point (summary.json's "start"): the design model's output h(x0)
    and its steady-state input there (None where no constant input holds x0). MIMO: a list of outputs
    h_i(x0) and a list of inputs (the least-squares steady state of toolchain.mimo.simulation, or None)."""
    x0 = np.array(plant.x0, dtype=float)
    if plant.is_mimo:
        outputs = np.array(output_function(plant)(x0), dtype=float).ravel()
        inputs = steady_inputs(plant, x0)
        return {"output": [json_number(y) for y in snapped(outputs)],
                "input": None if inputs is None else [json_number(u) for u in snapped(inputs)]}
    u0 = steady_input(plant, x0)
    return {"output": json_number(float(output_function(plant)(x0))),
            "input": None if u0 is None else snapped([u0])[0]}


def load_and_analyze(path: str | Path, limits: Limits = Limits(),
                     analysis_limits: AnalysisLimits = AnalysisLimits()) -> tuple[PlantSpec, Analysis]:
    plant = load_plant(path, limits)
    return plant, analyze(plant, analysis_limits)


def design_for(plant: PlantSpec, analysis: Analysis | MimoAnalysis, force: bool = False) -> Design | MimoDesign:
    """The checked design; a plant without a well-defined relative degree (MIMO: vector relative degree and
    an invertible decoupling matrix at the operating point) gets no controller, with the reason."""
    if plant.is_mimo:
        design = make_mimo_design(plant, analysis, force=True)
    else:
        if analysis.relative_degree is None:
            raise plant.error("h", "the input never reaches the output (no relative degree): no controller can be "
                                   "designed")
        classification = analysis.zero_dynamics.classification if analysis.zero_dynamics else "none"
        design = make_design(plant, analysis.relative_degree, analysis.b_function(), classification, force=True,
                             linearize=lambda unchecked: plant_linearization(plant, unchecked))
    if design.checks.failures and not force:
        raise plant.error("design", "the design fails its checks (--force generates it anyway):\n  - "
                          + "\n  - ".join(design.checks.failures))
    return design


def generate(plant: PlantSpec, analysis: Analysis | MimoAnalysis, templates_dir: Path | None = None,
             force: bool = False) -> Generation:
    """Design, lower and render; nothing is written (see Generation.write)."""
    design = design_for(plant, analysis, force)
    spec = lower(design, plant.sha256)
    files = render(spec, templates_dir)
    counts = operation_counts(spec)
    summary = rounded({
        "name": plant.name,
        "plant_file": spec.plant_file,          # the file's name, percent-encoded; no folder
        "plant_sha256": spec.plant_sha256,
        "iol_gen_version": __version__,         # here only: the generated files carry no version
        "relative_degree": list(design.relative_degree) if plant.is_mimo else design.relative_degree,
        "precision": design.precision,
        "files": sorted(files),
        "operations_per_step": counts,
        "state_bytes": state_bytes(spec),
        "checks": mimo_checks_json(design) if plant.is_mimo else checks_json(design),
        "start": operating_start(plant),
    })                                          # figures to the digits every machine gives (toolchain.figures)
    files = {**files, "summary.json": json_text(summary, sort_keys=True) + "\n"}     # strict JSON: no NaN
    return Generation(plant, analysis, design, files, summary)
