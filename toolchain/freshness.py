"""Is a folder what a generation would write? (`iol-gen generate --check`, `iol-gen firmware --check`)

`check_folder(files, folder)` reads the folder and writes nothing. A folder is current when writing
`files` into it would change no byte: every generated file is there and equal (code byte for byte;
summary.json's figures within toolchain.figures' tolerance, everything else in it exactly), and no file
iol-gen wrote before is left over. Files a user added beside iol-gen's are kept by `generate`, so they
are listed but do not make the folder stale. A file whose bytes no longer match the manifest iol-gen
wrote (`.iol-gen-manifest`) was edited by hand, and is reported as such.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from .errors import OutputError
from .figures import differences, settled
from .output import MANIFEST, written_digests
from .terminal import json_text

SUMMARY = "summary.json"
DIFF_LINES = 400          # lines of unified diff shown per check, at most


@dataclass(frozen=True)
class FolderCheck:
    """What differs between a folder and what would be generated into it (nothing: `current`)."""
    folder: str
    exists: bool                               # False: the folder is not there at all
    ours: bool                                 # a folder iol-gen wrote (or an empty one)
    missing: tuple[str, ...] = ()              # generated files the folder lacks
    stale: tuple[str, ...] = ()                # files that differ from a fresh generation
    edited: tuple[str, ...] = ()               # files changed by hand since iol-gen wrote them
    left_over: tuple[str, ...] = ()            # files iol-gen wrote before that it would now remove
    user_files: tuple[str, ...] = ()           # files a user added (kept by generate; not a difference)
    figures: tuple[str, ...] = ()              # summary.json's figures beyond the tolerance, one line each
    diff: str = ""                             # unified diff, folder -> fresh

    @property
    def current(self) -> bool:
        return self.exists and self.ours and not (self.missing or self.stale or self.edited or self.left_over)

    def to_json(self) -> dict:
        """The findings as JSON (`generate --check --json`)."""
        return {"folder": self.folder, "current": self.current, "exists": self.exists, "ours": self.ours,
                "missing": list(self.missing), "stale": list(self.stale), "edited": list(self.edited),
                "left_over": list(self.left_over), "user_files": list(self.user_files),
                "figures": list(self.figures), "diff": self.diff}

    def describe(self) -> str:
        """One line per finding, for people (empty when current)."""
        if not self.exists:
            return f"{self.folder}: missing (nothing was generated there)\n"
        if not self.ours:
            return f"{self.folder}: not a folder iol-gen wrote (no {MANIFEST}); generate would refuse it\n"
        lines = [f"{self.folder}/{name}: missing" for name in self.missing]
        lines += [f"{self.folder}/{name}: edited by hand since iol-gen wrote it (its SHA-256 is not the one in "
                  f"{MANIFEST}); generate refuses to replace it: move it away first" for name in self.edited]
        lines += [f"{self.folder}/{name}: out of date" for name in self.stale if name not in self.edited]
        lines += [f"{self.folder}/{name}: written by an earlier generation, no longer generated"
                  for name in self.left_over]
        lines += [f"  {SUMMARY} {line}" for line in self.figures]
        return "".join(line + "\n" for line in lines)


def settled_files(files: Mapping[str, str], folder: Path) -> dict[str, str]:
    """`files` with summary.json keeping the figures of the folder's own summary.json where the fresh ones
    agree with them within the tolerance (so a regeneration on another machine changes no byte)."""
    fresh = files.get(SUMMARY)
    old = _read_json(folder / SUMMARY) if fresh is not None else None
    if old is None:
        return dict(files)
    return {**files, SUMMARY: json_text(settled(old, json.loads(fresh)), sort_keys=True) + "\n"}


def check_folder(files: Mapping[str, str], folder: str | Path) -> FolderCheck:
    """Compare `folder` with what writing `files` into it would leave (see the module docstring); an unreadable
    folder or file is an OutputError naming it."""
    shown = str(folder).rstrip("/") or str(folder)
    try:
        return _check_folder(files, Path(folder), shown)
    except OSError as exc:
        raise OutputError(f"cannot read it: {exc.strerror or exc}", exc.filename or shown) from None


def _check_folder(files: Mapping[str, str], path: Path, shown: str) -> FolderCheck:
    try:
        info = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return FolderCheck(shown, exists=False, ours=False, missing=tuple(sorted(files)))
    if not stat.S_ISDIR(info.st_mode):
        return FolderCheck(shown, exists=True, ours=False)
    entries = sorted(name for name in os.listdir(path) if name != MANIFEST)
    digests = written_digests(path)
    if digests is None and entries:
        return FolderCheck(shown, exists=True, ours=False)
    digests = digests or {}
    expected = settled_files(files, path)
    missing, stale, edited, figures, diff = [], [], [], [], ""
    for name, text in sorted(expected.items()):
        present = _read_bytes(path / name)
        if present is None:
            missing.append(name)
            continue
        if digests.get(name) is not None and hashlib.sha256(present).hexdigest() != digests[name]:
            edited.append(name)
        if present != text.encode("utf-8"):
            stale.append(name)
            diff += _unified(present, text, f"{shown}/{name}", f"{shown}/{name} (fresh)")
            if name == SUMMARY:
                figures += _figure_lines(present, text)
    left_over = [name for name in entries if name in digests and name not in expected]
    user_files = [name for name in entries if name not in digests and name not in expected]
    lines = diff.splitlines(keepends=True)
    if len(lines) > DIFF_LINES:
        diff = "".join(lines[:DIFF_LINES]) + f"... ({len(lines) - DIFF_LINES} more lines of diff)\n"
    return FolderCheck(shown, exists=True, ours=True, missing=tuple(missing), stale=tuple(stale),
                       edited=tuple(edited), left_over=tuple(left_over), user_files=tuple(user_files),
                       figures=tuple(figures), diff=diff)


def _figure_lines(present: bytes, fresh: str) -> list[str]:
    try:
        return differences(json.loads(present), json.loads(fresh))
    except ValueError:
        return ["is not JSON"]


def _unified(present: bytes, fresh: str, old_name: str, new_name: str) -> str:
    old = present.decode("utf-8", errors="replace").splitlines(keepends=True)
    lines = difflib.unified_diff(old, fresh.splitlines(keepends=True), old_name, new_name)
    return "".join(line if line.endswith("\n") else line + "\n\\ No newline at end of file\n" for line in lines)


def _read_bytes(path: Path) -> bytes | None:
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return None
        return path.read_bytes()
    except (FileNotFoundError, NotADirectoryError):
        return None


def _read_json(path: Path):
    """The JSON document at `path`; None where there is none to read (write_folder then says why)."""
    try:
        data = _read_bytes(path)
    except OSError:
        return None
    if data is None:
        return None
    try:
        return json.loads(data)
    except ValueError:
        return None
