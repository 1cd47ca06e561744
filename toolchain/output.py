"""Atomic output: a folder of generated files appears whole or not at all.

Files are written into a temporary sibling folder, flushed, and swapped in by rename; a run that fails
midway leaves the previous folder untouched. A lock file beside the folder keeps two runs on the same
output from interleaving.
"""
from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Mapping

from .errors import PlantError


@contextmanager
def _locked(target: Path) -> Iterator[None]:
    lock_path = target.parent / f".{target.name}.lock"
    with open(lock_path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def write_folder(files: Mapping[str, str], target: Path) -> None:
    """Replace folder `target` by exactly `files` (name -> text), atomically."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlantError(f"cannot create the output folder {target.parent}: {exc.strerror}") from None
    with _locked(target):
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.new-", dir=target.parent))
        try:
            for name in sorted(files):
                if "/" in name or name.startswith("."):
                    raise ValueError(f"bad output file name {name!r}")
                path = staging / name
                with open(path, "w", encoding="utf-8", newline="\n") as handle:
                    handle.write(files[name])
                    handle.flush()
                    os.fsync(handle.fileno())
            _swap(staging, target)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise


def write_file(text: str, target: Path) -> None:
    """Replace one file atomically (write a temporary sibling, then rename)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle = tempfile.NamedTemporaryFile("w", delete=False, dir=target.parent, prefix=f".{target.name}.",
                                         encoding="utf-8", newline="\n")
    try:
        with handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, target)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise


def _swap(staging: Path, target: Path) -> None:
    if not target.exists():
        os.rename(staging, target)
        return
    if not target.is_dir():
        raise PlantError(f"the output {target} exists and is not a folder")
    old = target.parent / f".{target.name}.old-{os.getpid()}"
    os.rename(target, old)
    try:
        os.rename(staging, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)
