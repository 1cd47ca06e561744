"""iol-gen: input/output linearization by time delay control (TDC) and time delay observer (TDO).

The Python API (toolchain.api); the `iol-gen` command is a thin layer over it.

    >>> import toolchain
    >>> plant = toolchain.plant_from_dict(toolchain.api.EXAMPLE_PLANT)   # or toolchain.load_plant("x.yaml")
    >>> toolchain.analyze(plant).relative_degree
    2
"""
from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .analysis import Analysis, AnalysisLimits
from .api import (Simulation, analyze, generate, load_plant, plant_from_dict, simulate, tune, verify,
                  with_values)
from .errors import CompilerError, OutputError, PlantError, TemplateError
from .expr import Limits
from .pipeline import Generation
from .simulate import plot_result, write_csv
from .spec import PlantSpec
from .tune import PidOptions, PidTuning, TuneOptions, Tuning
from .verify import Verification

try:
    __version__ = version("iol-gen")
except PackageNotFoundError:          # run from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "load_plant", "plant_from_dict", "with_values", "analyze", "generate", "simulate", "verify", "tune",
    "plot_result", "write_csv",
    "PlantSpec", "Analysis", "Generation", "Simulation", "Verification", "Tuning", "PidTuning",
    "TuneOptions", "PidOptions",
    "Limits", "AnalysisLimits",
    "PlantError", "TemplateError", "OutputError", "CompilerError",
    "__version__",
]
