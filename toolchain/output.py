"""Writing outputs without losing anything: folders and files appear whole, and only iol-gen's own go.

A folder iol-gen writes carries a manifest, `.iol-gen-manifest`: the SHA-256 and name of every file
it wrote (the format of `sha256sum`, so `sha256sum -c .iol-gen-manifest` in the folder tells what was
changed). `write_folder(files, target)`:

- writes into a new folder, an empty one, or one iol-gen wrote before (it has a manifest, or, for
  folders written before manifests existed, a summary.json listing exactly the folder's other files);
  any other folder is refused, and so is a manifest file that was changed since iol-gen wrote it;
- keeps the files a user added to an iol-gen folder (hard links into the new folder, copies where
  the filesystem has no hard links); a name that clashes with a new file is refused;
- writes through a symbolic link to a folder into its target (the link stays);
- builds the new folder beside the target (a fresh `.NAME.iol-gen-XXXXXXXX`), then swaps the two
  with one renameat2(RENAME_EXCHANGE), so the target is at every instant the old folder or the new
  one. Where the kernel or the filesystem has no exchange (EINVAL, ENOSYS) it falls back to two
  renames, with a window in which a kill leaves no folder at the target (the old one is then a
  hidden staging folder beside it, and the next run moves what users wrote in it into its output);
- holds a lock, `.NAME.iol-gen-lock` beside the target (opened without following a symbolic link,
  never truncated, removed afterwards); under it, after the swap, staging folders left by killed
  runs are removed, files iol-gen did not write in them being moved into the target first;
- creates folders and files with the modes open() and mkdir() would give (0o777 and 0o666 less the
  umask), not the 0700/0600 of temporary files.

`write_file(data, target)` replaces one regular file the same way (a temporary sibling, then a
rename; the old file's permission bits kept), and writes into a stream (a FIFO, a device, /dev/stdout)
without replacing it. Every OSError becomes an OutputError naming the path and the reason;
`check_not_input` refuses an output that is, or would replace a folder holding, one of the run's inputs.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import filecmp
import hashlib
import json
import os
import shutil
import stat
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Mapping

from . import errors
from .errors import OutputError
from .terminal import WriteFailed

MANIFEST = ".iol-gen-manifest"
STAGING = ".iol-gen-"             # .NAME.iol-gen-XXXXXXXX: a folder being built, or the previous one
STAGING_RANDOM = 8                # the random characters mkdtemp appends
LOCK = ".iol-gen-lock"            # .NAME.iol-gen-lock beside the target
RENAME_EXCHANGE = 2               # <linux/fs.h>
AT_FDCWD = -100
STANDARD_STREAMS = {1: "standard output", 2: "standard error"}
SYMLINK_HOPS = 40                 # as the kernel follows (MAXSYMLINKS)


# ---------------------------------------------------------------- checks before writing

def check_not_input(output: str | Path, inputs: Iterable[str | Path | None], option: str = "") -> None:
    """OutputError when `output` is one of `inputs` or a folder holding one (it would be replaced): by path, and
    where the output exists, by identity (device and inode), which a bind mount or a hard link cannot hide."""
    where = Path(os.path.realpath(output))
    output_id = _identity(where)
    for given in inputs:
        if given is None:
            continue
        path = Path(os.path.realpath(given))
        same = path == where or (output_id is not None and _identity(path) == output_id)
        if same or where in path.parents or (output_id is not None and output_id in map(_identity, path.parents)):
            what = "is" if same else "holds"
            raise OutputError(f"the output {what} the input {given}: give another path", str(output), option)


def _identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of what `path` names; None where nothing is there (or it cannot be looked at)."""
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino


def _refuse_current_folder(target: Path, shown: str) -> None:
    here = Path(os.path.realpath(os.getcwd()))
    if target == here or target in here.parents:
        raise OutputError("the output folder is the current folder or holds it; it is replaced as a whole, "
                          "so give a new folder (e.g. -o build/NAME)", shown)


# ---------------------------------------------------------------- one file

def write_file(data: str | bytes, target: str | Path) -> None:
    """Write `data` (text as UTF-8, line ends as given) to the file `target`.

    A regular file, or a new one, is replaced: a temporary sibling, then a rename (its folder must exist,
    a symbolic link is written through). An existing file keeps its permission bits; a new one gets
    0o666 less the umask. A stream (a FIFO, a character or block device, or a path that reaches its file
    through a descriptor: /dev/stdout, /dev/fd/N, /proc/PID/fd/N) is written into and stays what it is.
    A folder or a socket is refused."""
    shown = str(target)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        fd = _open_stream(target, shown)
        if fd is None:
            _replace_file(payload, Path(os.path.realpath(target)))
            return
        try:
            _write_all(fd, payload)
        finally:
            os.close(fd)
    except BrokenPipeError as exc:
        number = _own_descriptor(target)
        if number in STANDARD_STREAMS:         # as all printing: `... --csv /dev/stdout | head` ends quietly
            raise WriteFailed(STANDARD_STREAMS[number], exc) from None
        raise _os_error(exc, shown) from None
    except OSError as exc:
        raise _os_error(exc, shown) from None


def _open_stream(target: str | Path, shown: str) -> int | None:
    """A descriptor to write `target` into when it is a stream, None when it is a regular file to replace
    (or no file yet); OutputError for a folder or a socket."""
    number = _own_descriptor(target)
    if number is not None:                     # its offset and O_APPEND, as the shell set them
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()                 # what was printed comes first
        return os.dup(number)
    if _descriptor_link(target) is not None:   # another process's
        return os.open(target, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISDIR(mode):
        raise OutputError("is a folder; give a file name", shown)
    if stat.S_ISSOCK(mode):
        raise OutputError("is a socket; iol-gen writes files, FIFOs and devices", shown)
    if stat.S_ISREG(mode):
        return None
    fd = os.open(target, os.O_WRONLY | os.O_CLOEXEC)     # no O_CREAT, no O_TRUNC; a FIFO waits for its reader
    if stat.S_ISREG(os.fstat(fd).st_mode):               # a regular file took the stream's place meanwhile
        os.close(fd)
        return None
    return fd


def _descriptor_link(target: str | Path) -> tuple[int, int] | None:
    """(process id, descriptor) when `target` reaches its file through /proc/PID/fd/N, as /dev/stdout,
    /dev/fd/N and /proc/self/fd/N do (a link there names an open file, not a path to replace); else None."""
    path = os.path.abspath(target)
    for _ in range(SYMLINK_HOPS):
        folder, name = os.path.split(path)
        folder = os.path.realpath(folder)
        parts = folder.split("/")
        if (len(parts) in (4, 6) and parts[:2] == ["", "proc"] and parts[2].isdigit() and parts[-1] == "fd"
                and (len(parts) == 4 or parts[3] == "task") and name.isdigit()):
            return int(parts[2]), int(name)
        try:
            link = os.readlink(os.path.join(folder, name))
        except OSError:                        # not a link, or not there
            return None
        path = os.path.normpath(os.path.join(folder, link))
    return None


def _own_descriptor(target: str | Path) -> int | None:
    """N when `target` is this process's descriptor N (/dev/stdout: 1), else None."""
    descriptor = _descriptor_link(target)
    return descriptor[1] if descriptor is not None and descriptor[0] == os.getpid() else None


def _replace_file(payload: bytes, path: Path) -> None:
    """Replace the regular file at `path` (or make it) by `payload`: a temporary sibling, then a rename."""
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode) & 0o777    # the permission bits; never set-id bits
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}{STAGING}", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            os.fchmod(fd, mode)
            handle.write(payload)
            handle.flush()
            os.fsync(fd)
        os.replace(temporary, path)
        temporary = None
        _sync_folder(path.parent)
    finally:
        if temporary is not None:
            Path(temporary).unlink(missing_ok=True)


def _write_all(fd: int, payload: bytes) -> None:
    view = memoryview(payload)
    while view:
        view = view[os.write(fd, view):]


# ---------------------------------------------------------------- a folder

def write_folder(files: Mapping[str, str | bytes], target: str | Path) -> None:
    """Replace folder `target` by exactly `files` (name -> text or bytes) and what a user added to it,
    atomically; refuse a folder that holds files iol-gen did not write (see the module docstring)."""
    shown = str(target)
    for name in files:
        if not name or "/" in name or name.startswith(".") or name in (".", ".."):
            raise ValueError(f"bad output file name {name!r}")
    payloads = {name: (text.encode("utf-8") if isinstance(text, str) else bytes(text))
                for name, text in sorted(files.items())}
    if _descriptor_link(target) is not None:
        raise OutputError("names an open file (as /dev/stdout does), not a folder; give a folder", shown)
    path = Path(os.path.realpath(target))
    _refuse_current_folder(path, shown)
    if os.path.lexists(path) and not path.is_dir():      # refused before the lock is made beside it
        raise OutputError("exists and is not a folder", shown)
    try:
        _make_parents(path.parent)
        with _locked(path):
            kind, extra = _inspect(path, shown, payloads)
            staging = Path(tempfile.mkdtemp(prefix=f".{path.name}{STAGING}", dir=path.parent))
            try:
                os.chmod(staging, 0o777 & ~_umask())
                _fill(staging, payloads, [path / name for name in extra])
                _swap(staging, path, kind, shown)
            finally:
                if staging.exists():       # the new folder when the swap did not happen, else the old one
                    _dispose(staging, path)
            for stale in _staging_folders(path):     # left by killed runs; what users wrote moves in
                if stale != staging:
                    _dispose(stale, path)
            _sync_folder(path.parent)
    except OSError as exc:
        raise _os_error(exc, shown) from None


def _inspect(path: Path, shown: str, payloads: Mapping[str, bytes]) -> tuple[str, list[str]]:
    """('new' | 'empty' | 'ours', names a user added) of the folder at `path`, or OutputError."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return "new", []
    if not stat.S_ISDIR(info.st_mode):
        raise OutputError("exists and is not a folder", shown)
    entries = sorted(os.listdir(path))
    if not entries:
        return "empty", []
    written = _manifest(path)
    if written is None:
        listed = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise OutputError(f"is a folder iol-gen did not write (it holds {listed}); iol-gen replaces its output "
                          "folder as a whole, so give a new or empty folder, or one iol-gen wrote", shown)
    changed = [name for name, digest in written.items() if digest is not None and _changed(path / name, digest)]
    if changed:
        raise OutputError(f"{', '.join(changed)} changed since iol-gen wrote it; move it away (or delete it) "
                          "and run again", shown)
    extra = [name for name in entries if name != MANIFEST and name not in written]
    clashing = [name for name in extra if name in payloads]
    if clashing:
        raise OutputError(f"{', '.join(clashing)} was not written by iol-gen and a new file has its name; "
                          "move it away and run again", shown)
    return "ours", extra


def written_digests(folder: str | Path) -> dict[str, str | None] | None:
    """name -> SHA-256 of the files iol-gen wrote into `folder` (its manifest; None for a legacy folder's
    files); None when iol-gen did not write the folder. Reads only (`generate --check`)."""
    return _manifest(Path(folder))


def _manifest(folder: Path) -> dict[str, str | None] | None:
    """name -> SHA-256 of the files iol-gen wrote into `folder`; None when it has no manifest.

    A folder written before manifests existed counts as iol-gen's when its summary.json lists exactly
    the folder's other files (their changes cannot be told: digest None)."""
    try:
        text = (folder / MANIFEST).read_text(encoding="utf-8")
    except FileNotFoundError:
        return _legacy_manifest(folder)
    written = {}
    for line in text.splitlines():
        digest, _, name = line.partition("  ")
        if len(digest) == 64 and name:
            written[name] = digest
    return written


def _legacy_manifest(folder: Path) -> dict[str, str | None] | None:
    try:
        listed = json.loads((folder / "summary.json").read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(listed, list) or set(os.listdir(folder)) != {*map(str, listed), "summary.json"}:
        return None
    return {name: None for name in [*map(str, listed), "summary.json"]}


def _changed(path: Path, digest: str) -> bool:
    """A file iol-gen wrote that is no longer what it wrote (a file deleted since is not a change)."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return False
    return not stat.S_ISREG(info.st_mode) or _digest(path.read_bytes()) != digest


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fill(staging: Path, payloads: Mapping[str, bytes], kept: list[Path]) -> None:
    """The manifest first (a killed run's staging folder is then known), the files, what a user added."""
    manifest = "".join(f"{_digest(data)}  {name}\n" for name, data in payloads.items())
    for name, data in [(MANIFEST, manifest.encode("utf-8")), *payloads.items()]:
        fd = os.open(staging / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(fd)
    for source in kept:
        _carry(source, staging / source.name)
    _sync_folder(staging)


def _carry(source: Path, destination: Path) -> None:
    """A user's file or folder into the new folder: hard links (a copy where links fail)."""
    if source.is_dir() and not source.is_symlink():
        os.mkdir(destination)
        shutil.copymode(source, destination)
        for entry in sorted(os.listdir(source)):
            _carry(source / entry, destination / entry)
        return
    try:
        os.link(source, destination, follow_symlinks=False)
    except OSError as exc:
        if exc.errno not in (errno.EXDEV, errno.EPERM, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        shutil.copy2(source, destination, follow_symlinks=False)


def _swap(staging: Path, path: Path, kind: str, shown: str) -> None:
    """Put `staging` at `path`; afterwards `staging` holds the previous folder (if any)."""
    if kind in ("new", "empty"):
        try:
            os.rename(staging, path)       # replaces an empty folder in one step
        except OSError as exc:
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY):
                raise OutputError("was filled by someone else while iol-gen wrote it; nothing was replaced",
                                  shown) from None
            raise
        return
    if _exchange(staging, path):
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}{STAGING}", dir=path.parent))
    try:
        os.rename(path, old)               # onto the empty folder just made: the name is unique
    except BaseException:
        os.rmdir(old)
        raise
    try:
        os.rename(staging, path)
    except BaseException:
        os.rename(old, path)
        raise
    os.rename(old, staging)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (renameat2 RENAME_EXCHANGE); False where the kernel or filesystem
    cannot (or the C library lacks renameat2)."""
    renameat2 = _renameat2()
    if renameat2 is None:
        return False
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _renameat2():
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    function = getattr(libc, "renameat2", None)
    if function is not None:
        function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
        function.restype = ctypes.c_int
    return function


# ---------------------------------------------------------------- staging folders and the lock

def _staging_folders(path: Path) -> list[Path]:
    """The staging folders of `path` beside it (under the lock: all of them are left by ended runs).
    Their names end in the 8 random characters of mkdtemp, so another target's (`.NAME.iol-gen-x.iol-gen-...`
    of a folder named NAME.iol-gen-x) never match."""
    prefix = f".{path.name}{STAGING}"
    return sorted(path.parent / name for name in os.listdir(path.parent)
                  if name.startswith(prefix) and len(name) == len(prefix) + STAGING_RANDOM
                  and name[len(prefix):].replace("_", "").isalnum()
                  and (path.parent / name).is_dir() and not (path.parent / name).is_symlink())


def _dispose(folder: Path, into: Path) -> None:
    """Remove a staging folder without losing what iol-gen did not write: the files its manifest lists
    go, and entries the same as `into`'s of that name; anything else moves into `into` (or stays,
    with the folder, and a note on stderr, when `into` has another entry of that name)."""
    written = _manifest(folder) or {}
    kept = _empty_into(folder, into, set(written) | {MANIFEST})
    if kept:
        print(f"iol-gen: note: kept {folder}: it holds {', '.join(kept)}, which iol-gen did not write "
              f"and could not move into {into}", file=sys.stderr)
        return
    os.rmdir(folder)


def _empty_into(folder: Path, into: Path, ours: set[str]) -> list[str]:
    kept = []
    for name in sorted(os.listdir(folder)):
        entry, twin = folder / name, into / name
        if name in ours or _same(entry, twin):
            _remove(entry)
        elif not os.path.lexists(twin) and into.is_dir():
            os.rename(entry, twin)
        elif entry.is_dir() and not entry.is_symlink() and twin.is_dir() and not twin.is_symlink():
            inner = _empty_into(entry, twin, set())
            if inner:
                kept += [f"{name}/{sub}" for sub in inner]
            else:
                os.rmdir(entry)
        else:
            kept.append(name)
    return kept


def _same(a: Path, b: Path) -> bool:
    """The same file (a hard link), symbolic link or file contents at both paths; folders recursively."""
    try:
        sa, sb = os.lstat(a), os.lstat(b)
    except FileNotFoundError:
        return False
    if (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino):
        return True
    if stat.S_ISLNK(sa.st_mode) and stat.S_ISLNK(sb.st_mode):
        return os.readlink(a) == os.readlink(b)
    if stat.S_ISREG(sa.st_mode) and stat.S_ISREG(sb.st_mode):
        return sa.st_size == sb.st_size and filecmp.cmp(a, b, shallow=False)
    if stat.S_ISDIR(sa.st_mode) and stat.S_ISDIR(sb.st_mode):
        names = sorted(os.listdir(a))
        return names == sorted(os.listdir(b)) and all(_same(a / n, b / n) for n in names)
    return False


def _remove(entry: Path) -> None:
    if entry.is_dir() and not entry.is_symlink():
        shutil.rmtree(entry)
    else:
        entry.unlink()


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive flock on .NAME.iol-gen-lock beside `path`, removed afterwards.

    Opened without following a symbolic link and without truncating. A run that locked a lock file
    another run has just removed tries again, so two runs never hold two different files."""
    lock_path = path.parent / f".{path.name}{LOCK}"
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise OutputError(f"the lock file {lock_path} is a symbolic link; iol-gen does not follow it: "
                                  "remove it", str(path)) from None
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                current = os.lstat(lock_path)
            except FileNotFoundError:
                current = None
            opened = os.fstat(fd)
            if current is not None and (current.st_dev, current.st_ino) == (opened.st_dev, opened.st_ino):
                break
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    try:
        yield
    finally:
        try:
            os.unlink(lock_path)
        finally:
            os.close(fd)


# ---------------------------------------------------------------- small pieces

def _umask() -> int:
    """The process's umask, read without changing it where the kernel says it (Linux 4.7 on): setting
    it to read it back would, for a moment, apply to every thread's files."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _make_parents(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)      # mkdir applies the umask itself
    except FileExistsError:                            # a file where a folder should be, here or above
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(folder)) from None


def _sync_folder(folder: Path) -> None:
    """fsync a folder, so that the renames in it survive a power cut."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _os_error(exc: OSError, shown: str) -> OutputError:
    """The OSError as exit 2, naming the path the user gave and, where it differs, the one that failed
    (a staging name of ours is shown as its folder: that is what the user can fix)."""
    failed = os.fspath(exc.filename) if exc.filename else ""
    if STAGING in os.path.basename(failed):
        failed = os.path.dirname(failed)
    where = f" ({errors.shown_path(failed)})" if failed and failed != shown else ""
    return OutputError(f"cannot write: {exc.strerror or exc}{where}", shown)
