"""The errors users see. Each names the file, the key and, where known, the line.

`PlantError` is the base of every user error (the contract's name); the kinds below it say which
stage refused: the plant file itself, a template, an output path, or the C compiler. The CLI catches
`PlantError` once and prints one line; anything else is an internal error (a bug).
"""
from __future__ import annotations

from .terminal import escape

QUOTE_CHARS = 80               # an error quotes a text from outside (a field, a name, an argument) up to this long
PATH_CHARS = 1000              # ... and a file name up to this long (PATH_MAX is 4096; 100 KB arguments exist)


def quoted(value: object) -> str:
    """`value` as an error quotes it, `repr`, a text of more than QUOTE_CHARS characters cut short after them
    with its length: `'1111...'… (3145728 characters)`. Every error that quotes a value does it here."""
    if not isinstance(value, str):
        return shown(repr(value))
    if len(value) <= QUOTE_CHARS:
        return repr(value)
    return f"{value[:QUOTE_CHARS]!r}… ({len(value)} characters)"


def shown(text: str, limit: int = QUOTE_CHARS) -> str:
    """`text` written as it is, cut short after `limit` characters as `quoted` cuts it (a number's digits, a name)."""
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def shown_path(path: str) -> str:
    """A file name as an error shows it: whole up to PATH_CHARS (a deep project or temporary path is read whole),
    a longer one cut as `shown` cuts a text."""
    return shown(path, PATH_CHARS)


class PlantError(Exception):
    """A problem with what the user wrote (or asked for), located in the plant file."""

    def __init__(self, message: str, file: str = "", key: str = "", line: int | None = None):
        super().__init__(message)
        self.message = message
        self.file = file
        self.key = key
        self.line = line

    def located(self, file: str, key: str = "", line: int | None = None) -> "PlantError":
        """A copy of the same kind with the file (and, where missing, the key and line) filled in."""
        return type(self)(self.message, self.file or file, self.key or key,
                          self.line if self.line is not None else line)

    def __str__(self) -> str:
        """`FILE:LINE: KEY: message`; the file (cut after PATH_CHARS) and the key (after QUOTE_CHARS), each
        one line from outside, with every unprintable character escaped, a newline too (the message's own lines
        are kept)."""
        where = escape(shown_path(self.file), keep="") if self.file else "<plant>"
        if self.line is not None:
            where += f":{self.line}"
        if self.key:
            where += f": {escape(shown(self.key), keep='')}"
        return f"{where}: {self.message}"


class TemplateError(PlantError):
    """A template (built-in or from --templates) that cannot be read or rendered; `file` is the template."""


class OutputError(PlantError):
    """An output path that cannot be written, or may not be (it holds files iol-gen did not write)."""


class CompilerError(PlantError):
    """The C compiler ($CC) does not work on this machine: a broken toolchain, not bad generated code."""
