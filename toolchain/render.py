"""Render a CodegenSpec through each target's templates into source files (stage 5).

The templates only lay out the strings the CodegenSpec holds. Output is byte-identical on
every run: no timestamps, no tool version, nothing iterated in an unspecified order.

Every template, built in or from --templates, renders in Jinja2's immutable sandbox: it reads the
values it is handed and nothing else (docs/templates.md says what it receives and may do). A user
template that fails in any way is a TemplateError naming the template file and its line; a built-in
one that fails is a bug (RuntimeError).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

import jinja2
import jinja2.sandbox

from .errors import TemplateError
from .lower import TARGETS, CodegenSpec, operation_counts, state_bytes
from .spec import read_bounded

# The built-in templates, one folder per target: the repository's templates/ folder, which
# pyproject.toml installs as the package toolchain.templates (editable or from a wheel).
BUILT_IN = files("toolchain.templates")
MAX_TEMPLATE_BYTES = 1_000_000        # a --templates file is read up to this size (regular files only)


@dataclass(frozen=True)
class TemplateSource:
    """One template's text, and how errors and the generated files name it."""
    name: str         # errors: "c/controller.c.jinja (built in)" or the path of the user's file
    text: str
    origin: str       # the generated files: "c/controller.c.jinja (built in)", or the file name
                      # and SHA-256 of a user template (never its folder)
    built_in: bool


def render(spec: CodegenSpec, templates_dir: Path | None = None) -> dict[str, str]:
    """File name -> text for every target's files (NAME.h, NAME.c, NAME.py).

    `templates_dir` (the CLI's --templates DIR) is a flat folder of templates named as the
    built-in ones (controller.c.jinja ...); each one found there replaces the built-in
    template of that name, the others are the built-in ones.
    """
    overrides = _overrides(templates_dir)
    counts, size = operation_counts(spec), state_bytes(spec)
    rendered = {}
    for target in TARGETS:
        for file_name, output in target.outputs.items():
            source = overrides.get(file_name) or built_in_template(target.name, file_name)
            rendered[output.replace("NAME", spec.name)] = render_template(
                source, spec=spec, code=spec.code[target.name], counts=counts, state_bytes=size)
    return dict(sorted(rendered.items()))


def built_in_template(target: str, file_name: str) -> TemplateSource:
    """The built-in template templates/TARGET/FILE_NAME."""
    name = f"{target}/{file_name} (built in)"
    return TemplateSource(name, (BUILT_IN / target / file_name).read_text(encoding="utf-8"), name, True)


def user_template(path: Path) -> TemplateSource:
    """A template file of --templates, read as UTF-8 text."""
    if path.is_dir():
        raise TemplateError("is a folder, not a template file", str(path))
    raw = read_bounded(path, MAX_TEMPLATE_BYTES, str(path), "a template", TemplateError)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TemplateError(f"the template is not UTF-8 text (byte {exc.start})", str(path),
                            line=raw[:exc.start].count(b"\n") + 1) from None
    digest = hashlib.sha256(raw).hexdigest()
    return TemplateSource(str(path), text, f"{path.name} (from --templates, SHA-256 {digest})", False)


def render_template(source: TemplateSource, **context) -> str:
    """The text of one template, rendered in the sandbox with `context` and `template` (its origin)."""
    environment = jinja2.sandbox.ImmutableSandboxedEnvironment(
        loader=jinja2.FunctionLoader(lambda name: (source.text, source.name, lambda: True)
                                     if name == source.name else None),
        undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
        keep_trailing_newline=True, autoescape=False)
    try:
        return environment.get_template(source.name).render(context, template=source.origin)
    except jinja2.TemplateSyntaxError as error:
        line, message = error.lineno, f"syntax error: {error.message}"
    except Exception as error:  # whatever the template's own code raised: undefined, sandbox, 1/0 ...
        line, message = _template_line(error, source.name), _describe(error)
    if source.built_in:
        raise RuntimeError(f"the built-in template {source.name} fails at line {line}: {message}")
    raise TemplateError(message, source.name, line=line)


def _describe(error: Exception) -> str:
    if isinstance(error, jinja2.sandbox.SecurityError):
        return f"not allowed in the template sandbox: {error}"
    if isinstance(error, jinja2.UndefinedError):
        return f"undefined: {error}"
    if isinstance(error, jinja2.TemplateNotFound):
        return f"a template may not include or import another ({error.name!r})"
    return f"{type(error).__name__}: {error}"


def _template_line(error: BaseException, name: str) -> int | None:
    """The template line the error was raised at (Jinja2 rewrites the traceback so that the
    template's frames carry its file name and line), innermost first."""
    line = None
    traceback = error.__traceback__
    while traceback is not None:
        if traceback.tb_frame.f_code.co_filename == name:
            line = traceback.tb_lineno
        traceback = traceback.tb_next
    return line


def _overrides(templates_dir: Path | None) -> dict[str, TemplateSource]:
    """Override templates by file name; a .jinja file that matches no built-in is an error
    (a misspelt name would otherwise be ignored silently)."""
    if templates_dir is None:
        return {}
    templates_dir = Path(templates_dir)
    if not templates_dir.is_dir():
        raise TemplateError("not a folder of templates", str(templates_dir), "--templates")
    known = sorted(name for target in TARGETS for name in target.outputs)
    found = {path.name: path for path in sorted(templates_dir.glob("*.jinja"))}
    unknown = sorted(set(found) - set(known))
    if unknown:
        raise TemplateError(f"unknown template {', '.join(unknown)}; the templates are "
                            f"{', '.join(known)}", str(templates_dir), "--templates")
    return {name: user_template(path) for name, path in found.items()}
