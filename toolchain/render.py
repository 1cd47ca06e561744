"""Render a CodegenSpec through the Jinja2 templates into source files (stage 5).

The templates only lay out the strings the CodegenSpec holds. Output is byte-identical on
every run: no timestamps, no tool version, nothing iterated in an unspecified order.
"""
from __future__ import annotations

from pathlib import Path

import jinja2

from .errors import PlantError
from .lower import CodegenSpec, operation_counts, state_bytes

TEMPLATES = Path(__file__).resolve().parent.parent / "templates"

# template file (under TEMPLATES) -> output file name, NAME replaced by the plant name
OUTPUTS = {
    "c/controller.h.jinja": "NAME.h",
    "c/controller.c.jinja": "NAME.c",
    "python/controller.py.jinja": "NAME.py",
}


def render(spec: CodegenSpec, templates_dir: Path | None = None) -> dict[str, str]:
    """File name -> text for NAME.h, NAME.c and NAME.py.

    `templates_dir` (the CLI's --templates DIR) is a flat folder of templates named as the
    built-in ones (controller.c.jinja ...); each one found there replaces the built-in
    template of that name, the others come from the repository's templates/ folder.
    """
    templates_dir = None if templates_dir is None else Path(templates_dir)
    overrides = _overrides(templates_dir)
    context = {"spec": spec, "counts": operation_counts(spec), "state_bytes": state_bytes(spec)}
    files = {}
    for template_path, output in sorted(OUTPUTS.items()):
        file_name = Path(template_path).name
        source = overrides.get(file_name, TEMPLATES / template_path)
        origin = (f"{file_name} from {templates_dir.as_posix()}" if file_name in overrides
                  else f"templates/{template_path}")
        try:
            template = _environment().from_string(source.read_text(encoding="utf-8"))
            text = template.render(context, template=origin)
        except jinja2.TemplateError as error:
            raise PlantError(f"template {origin}: {error}", file=str(source)) from None
        files[output.replace("NAME", spec.name)] = text
    return dict(sorted(files.items()))


def _environment() -> jinja2.Environment:
    return jinja2.Environment(undefined=jinja2.StrictUndefined, trim_blocks=True,
                              lstrip_blocks=True, keep_trailing_newline=True,
                              autoescape=False)


def _overrides(templates_dir: Path | None) -> dict[str, Path]:
    """Override templates by file name; a .jinja file that matches no built-in is an error
    (a misspelt name would otherwise be ignored silently)."""
    if templates_dir is None:
        return {}
    if not templates_dir.is_dir():
        raise PlantError("not a folder of templates", file=str(templates_dir), key="--templates")
    known = sorted(Path(path).name for path in OUTPUTS)
    found = {path.name: path for path in sorted(templates_dir.glob("*.jinja"))}
    unknown = sorted(set(found) - set(known))
    if unknown:
        raise PlantError(f"unknown template {', '.join(unknown)}; the templates are "
                         f"{', '.join(known)}", file=str(templates_dir), key="--templates")
    return found
