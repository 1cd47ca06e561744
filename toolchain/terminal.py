"""What the command line prints: text that cannot drive the terminal, JSON that is strictly JSON.

Text from outside the tool (the plant file's description and keys, file paths, a compiler's
messages) may hold control characters: ESC sequences retitle or clear a terminal, a carriage
return overwrites the line it ends. `escape` writes every character that `str.isprintable` calls
unprintable (C0 and C1 controls, DEL, format characters such as the bidirectional overrides,
separators other than the space, lone surrogates) as a Python escape (`\\x1b`, `\\u202e`); a
surrogate that stands for an undecodable byte of a file name is written as that byte (`\\xe9`).
The CLI writes everything through `EscapingStream`, which keeps only its own newlines.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any, TextIO


def escape(text: str, keep: str = "\n") -> str:
    """`text` with every unprintable character except those in `keep` written as an escape."""
    if text.translate({ord(c): None for c in keep}).isprintable():
        return text
    return "".join(c if c.isprintable() or c in keep else _escaped(c) for c in text)


def _escaped(char: str) -> str:
    code = ord(char)
    if 0xDC80 <= code <= 0xDCFF:                 # os.fsdecode's stand-in for the byte code - 0xDC00
        return f"\\x{code - 0xDC00:02x}"
    if code < 0x100:
        return f"\\x{code:02x}"
    return f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


class WriteFailed(Exception):
    """Standard output or error could not be written: `closed` when its reader went away (a pipe into
    `head`), otherwise an error such as a full disk."""

    def __init__(self, stream: str, error: OSError):
        super().__init__(f"cannot write to {stream}: {error.strerror or error}")
        self.closed = isinstance(error, BrokenPipeError)


class EscapingStream:
    """A text stream that escapes what is written to it (`escape`, newlines kept) and writes what its
    encoding cannot hold as backslash escapes (an ASCII terminal gets `\\xe9` for an e acute)."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> int:
        encoding = getattr(self.stream, "encoding", None) or "utf-8"
        safe = escape(text).encode(encoding, "backslashreplace").decode(encoding)
        self._guarded(self.stream.write, safe)
        return len(text)

    def flush(self) -> None:
        self._guarded(self.stream.flush)

    def _guarded(self, operation, *args) -> None:
        """A failed write (a closed pipe, a full disk) sends the rest of the output to /dev/null, so that
        the interpreter's last flush at exit does not fail again, and raises WriteFailed."""
        try:
            operation(*args)
        except OSError as exc:
            silence(self.stream)
            raise WriteFailed(getattr(self.stream, "name", "the output"), exc) from None

    def __getattr__(self, name: str) -> Any:       # isatty, fileno, encoding, ... of the stream
        return getattr(self.stream, name)


def silence(stream: TextIO) -> None:
    """Point the file descriptor under `stream` at /dev/null (streams without one are left alone)."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):
        return
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, fd)
    finally:
        os.close(null)


def json_text(value: Any, sort_keys: bool = False) -> str:
    """`value` as strict JSON (indented by 2): a NaN or infinite number, which JSON cannot write,
    becomes null (an undefined value); nothing non-finite is ever written as NaN or Infinity."""
    return json.dumps(_finite(value), indent=2, sort_keys=sort_keys, allow_nan=False)


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(item) for item in value]
    return value
