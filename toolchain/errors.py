"""The errors users see. Each names the file, the key and, where known, the line.

`PlantError` is the base of every user error (the contract's name); the kinds below it say which
stage refused: the plant file itself, a template, an output path, or the C compiler. The CLI catches
`PlantError` once and prints one line; anything else is an internal error (a bug).
"""
from __future__ import annotations

from .terminal import escape

QUOTE_CHARS = 80               # an error quotes a text from outside (a field, a name, an argument) up to this long


def quoted(value: object) -> str:
    """`value` as an error quotes it, `repr`, a text of more than QUOTE_CHARS characters cut short after them
    with its length: `'1111...'… (3145728 characters)`. Every error that quotes a value does it here."""
    if not isinstance(value, str):
        return shown(repr(value))
    if len(value) <= QUOTE_CHARS:
        return repr(value)
    return f"{value[:QUOTE_CHARS]!r}… ({len(value)} characters)"


def shown(text: str) -> str:
    """`text` written as it is, cut short as `quoted` cuts it (a number's digits, a file name in a message)."""
    return text if len(text) <= QUOTE_CHARS else f"{text[:QUOTE_CHARS]}… ({len(text)} characters)"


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
        """`FILE:LINE: KEY: message`; the file and the key (one line each, from outside) cut short as `shown`
        cuts them, with every unprintable character escaped, a newline too (the message's own lines are kept)."""
        where = escape(shown(self.file), keep="") if self.file else "<plant>"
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
