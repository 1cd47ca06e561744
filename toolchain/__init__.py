"""iol-gen: input/output linearization by time delay control (TDC) and time delay observer (TDO).

The Python API (toolchain.api); the `iol-gen` command is a thin layer over it.

    >>> import toolchain
    >>> plant = toolchain.plant_from_dict(toolchain.api.EXAMPLE_PLANT)   # or toolchain.load_plant("x.yaml")
    >>> toolchain.analyze(plant).relative_degree
    2
"""
from __future__ import annotations

import importlib

# name -> the module that defines it. They load on first use (PEP 562), so that `import toolchain`
# is quick and the `iol-gen` command is inside its Ctrl-C handling before SymPy and CasADi load.
_EXPORTS = {
    "Analysis": "analysis", "AnalysisLimits": "analysis",
    "Simulation": "api", "analyze": "api", "generate": "api", "load_plant": "api", "plant_from_dict": "api",
    "report": "api", "simulate": "api", "sweep": "api", "tune": "api", "verify": "api", "with_values": "api",
    "CompilerError": "errors", "OutputError": "errors", "PlantError": "errors", "TemplateError": "errors",
    "Limits": "expr", "Generation": "pipeline", "plot_result": "simulation", "write_csv": "simulation",
    "PlantSpec": "spec", "SweepResult": "sweeps",
    "PidOptions": "tuning", "PidTuning": "tuning", "TuneOptions": "tuning", "Tuning": "tuning",
    "Verification": "verification", "Report": "design_report",
}


def __getattr__(name: str):
    if name == "__version__":                   # importlib.metadata alone takes tens of milliseconds
        globals()[name] = _version()
        return globals()[name]
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if not name.startswith("_"):                # a submodule: toolchain.api
        try:
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


def _version() -> str:
    """The installed package's version (its metadata), or 0+unknown in a source tree never installed."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("iol-gen")
    except PackageNotFoundError:
        return "0+unknown"


__all__ = [
    "load_plant", "plant_from_dict", "with_values", "analyze", "generate", "simulate", "verify", "tune", "sweep",
    "report",
    "plot_result", "write_csv",
    "PlantSpec", "Analysis", "Generation", "Simulation", "Verification", "Tuning", "PidTuning", "SweepResult",
    "Report",
    "TuneOptions", "PidOptions",
    "Limits", "AnalysisLimits",
    "PlantError", "TemplateError", "OutputError", "CompilerError",
    "__version__",
]
