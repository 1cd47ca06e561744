"""What the studies share: where the repository is, the Markdown templates and their number
formats, and figures as PNG bytes (results/ is written whole by toolchain.output.write_folder)."""
from __future__ import annotations

import io
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jinja2

from toolchain.errors import PlantError
from toolchain.output import write_folder
from toolchain.simulation import SimulationResult, plot_result

REPOSITORY = Path(__file__).resolve().parent.parent
PLANTS = REPOSITORY / "plants"
TEMPLATES = Path(__file__).resolve().parent / "templates"


def fmt(value: float | None, spec: str = "g") -> str:
    """`value` in a format spec; "-" for a figure that does not exist (None)."""
    return "-" if value is None else format(value, spec)


def milli(value: float | None, spec: str = ".2f") -> str:
    """1000 `value` (m -> mm, s -> ms, kg -> g); "-" for None or a non-finite value."""
    return "-" if value is None or not math.isfinite(value) else format(value * 1e3, spec)


def percent(value: float, spec: str = ".1f") -> str:
    """100 `value`, without the % sign (for table columns headed in %)."""
    return format(value * 100, spec)


def yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _environment() -> jinja2.Environment:
    environment = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES), undefined=jinja2.StrictUndefined,
                                     trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
                                     autoescape=False)
    environment.filters.update(fmt=fmt, milli=milli, percent=percent, yes=yes)
    return environment


def render(template: str, numbers: Mapping[str, Any]) -> str:
    """templates/`template` filled in with `numbers` (computed by the study; the template only lays them out)."""
    return _environment().get_template(template).render(numbers)


def relative(path: Path) -> str:
    """`path` as the report names it: relative to the repository."""
    return Path(path).resolve().relative_to(REPOSITORY).as_posix()


def figure_axes(rows: int, columns: int = 1, height: float = 2.6, sharex: bool = True):
    """An Agg figure (no display needed) and its rows x columns axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    figure = Figure(figsize=(8 if columns == 1 else 11, height * rows))
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, columns, sharex=sharex, squeeze=False)


def png(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def write_results(name: str, files: Callable[[Callable[[str], None]], Mapping[str, str | bytes]],
                  output: Path) -> int:
    """Compute `files(log)` and write them as folder `output`, whole (toolchain.output.write_folder);
    progress on stderr as `NAME: ...`. Exit status 0, or 2 for an output that may not be written."""
    start = time.monotonic()
    try:
        write_folder(files(lambda text: print(f"{name}: {text}", file=sys.stderr, flush=True)), output)
    except PlantError as error:
        print(f"{name}: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {output}/ in {time.monotonic() - start:.0f} s")
    return 0


def result_png(runs: Sequence[SimulationResult]) -> bytes:
    """toolchain.simulation.plot_result's figure of `runs` (it writes a file: to a scratch folder, read back)."""
    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch) / "figure.png"
        plot_result(list(runs), path)
        return path.read_bytes()
