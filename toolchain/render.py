"""Render a CodegenSpec through each target's templates into source files (stage 5).

The templates only lay out the strings the CodegenSpec holds, with the layout filters at the end
of this module: every line at most WIDTH characters, broken only where that changes no token
(docs/generated-code.md#layout). Output is byte-identical on every run: no timestamps, no tool
version, nothing iterated in an unspecified order.

Every template, built in or from --templates, renders in Jinja2's immutable sandbox: it reads the
values it is handed and nothing else (docs/templates.md says what it receives and may do). A user
template that fails in any way is a TemplateError naming the template file and its line; a built-in
one that fails is a bug (RuntimeError).
"""
from __future__ import annotations

import hashlib
import re
import textwrap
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
WIDTH = 100                           # characters per line of a generated file, at most
CONTINUATION = 4                      # extra indentation of a continued line outside any bracket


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
    environment.filters.update(LAYOUT_FILTERS)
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


# ----------------------------------------------------------------------------------------
# Layout: the filters the templates lay long lines out with, to at most WIDTH characters.
# A statement is broken only at a space after an operator or a comma (in C also between a type
# and a name), so joining its lines again (a newline and the indentation back to one space)
# gives back its text: the tokens, and so the arithmetic and the order of operations, are those
# of the statement. A Python right-hand side is put in parentheses where it must be broken.

# the operators a line may end with, and how much a break after each costs: a break after a
# loosely binding operator (a comma, ? and :, +) reads better than one after a tight one (*)
BREAKS = {",": 0, "?": 1, ":": 1, "else": 1, "||": 1, "or": 1, "&&": 2, "and": 2,
          "<": 3, ">": 3, "<=": 3, ">=": 3, "+": 4, "-": 4, "*": 5, "/": 5, "=": 8}
DECLARATION_COST = 9     # a C declaration broken between its type and its name, where nothing else fits
DEPTH_COST = 10          # per bracket the break lies inside: break the outer expression first
LINE_COST = 1000         # per line: as few lines as possible, then the cheapest breaks
OVERFLOW_COST = 10 ** 6  # a line longer than WIDTH, where no break can shorten it


@dataclass(frozen=True)
class _Break:
    index: int           # of the space that becomes a line break
    cost: int
    bracket: int | None  # index of the innermost open bracket there, None outside any


def _quoted(text: str) -> list[bool]:
    """For each index of `text`, whether it lies in a string or character literal ('...' or "...",
    with backslash escapes), its quotes included: no break there, and no bracket counted."""
    inside, quote, escaped = [], None, False
    for char in text:
        if quote is None:
            quote = char if char in "'\"" else None
            inside.append(quote is not None)
            continue
        inside.append(True)
        if escaped:
            escaped = False
        elif char == "\\":
            escaped = True
        elif char == quote:
            quote = None
    return inside


def _open_brackets(text: str) -> list[tuple[int, ...]]:
    """For each index of `text`, the indices of the brackets open there, outermost first (those in a
    string literal are not brackets)."""
    open_at, stack = [], []
    for index, (char, quoted) in enumerate(zip(text, _quoted(text))):
        open_at.append(tuple(stack))
        if quoted:
            continue
        if char in "([{":
            stack.append(index)
        elif char in ")]}" and stack:
            stack.pop()
    return open_at


def _breaks(text: str, open_at: list[tuple[int, ...]], python: bool) -> tuple[_Break, ...]:
    """Where `text` (one statement) may be broken: at a space after an operator or a comma, never in
    a string literal; in Python only inside a bracket (the implicit continuation); in C also
    between a type and a name outside any bracket."""
    found, quoted = [], _quoted(text)
    for index, char in enumerate(text[:-1]):
        if char != " " or text[index + 1] == " " or quoted[index]:
            continue
        before, brackets = text[:index].rsplit(" ", 1)[-1], open_at[index]
        operator = "," if before.endswith(",") else before
        innermost = brackets[-1] if brackets else None
        if operator in BREAKS and (brackets or not python):
            found.append(_Break(index, DEPTH_COST * len(brackets) + BREAKS[operator], innermost))
        elif not python and not brackets and re.fullmatch(r"\w+", before) and text[index + 1].isalpha():
            found.append(_Break(index, DECLARATION_COST, None))
    return tuple(found)


def _wrap(text: str, indent: int, python: bool) -> list[str]:
    """The lines of one statement starting at column `indent`, each continued line aligned one
    past its innermost open bracket (C: `indent` + CONTINUATION outside any): the fewest lines,
    then the cheapest breaks, then the longest first lines."""
    open_at = _open_brackets(text)
    breaks = _breaks(text, open_at, python)
    memo: dict = {}

    def column_of(index: int, lines: tuple[tuple[int, int], ...]) -> int:
        start, column = next((s, c) for s, c in reversed(lines) if s <= index)
        return column + index - start

    def best(lines: tuple[tuple[int, int], ...]) -> tuple[int, tuple[tuple[int, int], ...]]:
        """(cost, the (start index, column) of each line after the last of `lines`)."""
        start, column = lines[-1]
        if column + len(text) - start <= WIDTH:
            return 0, ()
        later = [b for b in breaks if b.index > start]
        fitting = [b for b in later if column + b.index - start <= WIDTH]
        if not later:
            return OVERFLOW_COST, ()
        key = (start, column, tuple(column_of(j, lines) for j in open_at[start]))
        if key not in memo:
            choices = []
            for b in reversed(fitting or later[:1]):
                aligned = indent + CONTINUATION if b.bracket is None else column_of(b.bracket, lines) + 1
                following = (b.index + 1, aligned)
                cost, rest = best((*lines, following))
                choices.append((LINE_COST + b.cost + cost + (0 if fitting else OVERFLOW_COST),
                                (following, *rest)))
            memo[key] = min(choices, key=lambda choice: choice[0])
        return memo[key]

    starts = ((0, indent), *best(((0, indent),))[1])
    ends = [start - 1 for start, _ in starts[1:]] + [len(text)]
    return [" " * column * (number > 0) + text[start:end]
            for number, ((start, column), end) in enumerate(zip(starts, ends))]


def _code(text: str, indent: int, python: bool) -> str:
    """Every line of `text` (later lines indented relative to the first) laid out from column
    `indent`; the first line without its indentation, which the template writes."""
    out = []
    for number, line in enumerate(text.split("\n")):
        own = len(line) - len(line.lstrip(" "))
        statement = line.lstrip(" ")
        if python and indent + own + len(statement) > WIDTH:
            statement = _parenthesized(statement)
        # a C preprocessor line ends at its newline: it is never broken (it may run past WIDTH)
        wrapped = [statement] if not python and statement.startswith("#") else _wrap(statement, indent + own, python)
        first = wrapped[0] if number == 0 else " " * (indent + own) + wrapped[0]
        out += [first, *wrapped[1:]]
    return "\n".join(out)


def _parenthesized(statement: str) -> str:
    """A Python assignment with its right-hand side in parentheses, so that it may be broken
    (the same expression: parentheses around a whole right-hand side change nothing)."""
    match = re.fullmatch(r"([\w\[\].]+) = (.+)", statement)
    return f"{match[1]} = ({match[2]})" if match else statement


def c_code(text: str, indent: int = 0) -> str:
    """A C statement or declaration laid out to WIDTH from column `indent`."""
    return _code(text, indent, python=False)


def python_code(text: str, indent: int = 0) -> str:
    """A Python statement laid out to WIDTH from column `indent`."""
    return _code(text, indent, python=True)


def c_parameters(text: str, indent: int = 0) -> str:
    """A C function declarator: on one line where it fits, else one parameter per line, aligned
    one past the opening parenthesis, or (where that is too far right) indented by CONTINUATION
    below it."""
    if indent + len(text) <= WIDTH:
        return text
    head, open_, rest = text.partition("(")
    parameters = rest.split(", ")
    aligned = indent + len(head) + 1
    if aligned + max(len(p) for p in parameters) + 1 <= WIDTH:
        return head + open_ + f",\n{' ' * aligned}".join(parameters)
    pad = "\n" + " " * (indent + CONTINUATION)
    return head + open_ + pad + f",{pad}".join(parameters)


def _words(text: str, width: int) -> list[str]:
    return textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False) or [""]


def c_comment(text: str, indent: int = 0) -> str:
    """/* text */ where it fits in WIDTH from column `indent`, else a block comment."""
    if indent + len(text) + 6 <= WIDTH:
        return f"/* {text} */"
    pad = " " * indent
    return "\n".join(["/*", *(f"{pad} * {line}" for line in _words(text, WIDTH - indent - 3)), f"{pad} */"])


def python_comment(text: str, indent: int = 0) -> str:
    """# text, on as many lines as WIDTH from column `indent` needs."""
    return f"\n{' ' * indent}".join(f"# {line}" for line in _words(text, WIDTH - indent - 2))


def _trailing_comments(block: str, marker: str, comment, code_layout) -> str:
    """The lines `code<marker>comment` of a block as they are where every one fits in WIDTH;
    else every comment on the lines above its code, laid out by `code_layout` (one layout for
    the whole block)."""
    lines = block.split("\n")
    if all(len(line) <= WIDTH for line in lines):
        return block                         # as the template aligned it
    out = []
    for line in lines:
        code, found, text = line.partition(marker)
        if not found:
            out.append(line)
            continue
        pad = len(code) - len(code.lstrip(" "))
        out += [" " * pad + comment(text, pad), " " * pad + code_layout(code.strip(), pad)]
    return "\n".join(out)


def c_trailing_comments(block: str) -> str:
    """Lines `code  /* comment */`: the comments trailing, or all above their code."""
    return _trailing_comments(block, "  /* ", lambda text, pad: c_comment(text.removesuffix(" */"), pad), c_code)


def python_trailing_comments(block: str) -> str:
    """Lines `code  # comment`: the comments trailing, or all above their code."""
    return _trailing_comments(block, "  # ", python_comment, python_code)


def reflow(block: str, prefix: str = "", following: str | None = None) -> str:
    """The prose of a block of lines, each starting with `prefix` (the lines after the first
    with `following`, where given), refilled to WIDTH: for sentences that hold names of any
    length."""
    mark = prefix.strip()
    words = []
    for line in block.split("\n"):
        line = line.strip()
        words += (line[len(mark):] if mark and line.startswith(mark) else line).split()
    following = prefix if following is None else following
    lines = textwrap.wrap(" ".join(words), WIDTH, initial_indent=prefix, subsequent_indent=following,
                          break_long_words=False, break_on_hyphens=False)
    return "\n".join(lines) + ("\n" if block.endswith("\n") else "")


LAYOUT_FILTERS = {f.__name__: f for f in (c_code, python_code, c_parameters, c_comment, python_comment,
                                          c_trailing_comments, python_trailing_comments, reflow)}
