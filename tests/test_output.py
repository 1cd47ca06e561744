"""Atomic outputs: a failed write leaves the previous folder as it was; concurrent writes do not interleave."""
from __future__ import annotations

import multiprocessing
import os

import pytest

from toolchain import output
from toolchain.output import write_file, write_folder


def test_write_replaces_whole_folder(tmp_path):
    target = tmp_path / "gen"
    write_folder({"a.c": "1\n", "b.h": "2\n"}, target)
    write_folder({"a.c": "3\n"}, target)
    assert sorted(p.name for p in target.iterdir()) == ["a.c"]
    assert (target / "a.c").read_text() == "3\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".gen.new") or p.name.startswith(".gen.old")]


class Boom(Exception):
    pass


def test_failure_midway_leaves_previous_folder(tmp_path, monkeypatch):
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n", "b.h": "old\n"}, target)
    real_fsync = os.fsync
    calls = []

    def failing_fsync(fd):
        calls.append(fd)
        if len(calls) == 2:                      # fail after the first file was written
            raise Boom("disk full")
        real_fsync(fd)

    monkeypatch.setattr(output.os, "fsync", failing_fsync)
    with pytest.raises(Boom):
        write_folder({"a.c": "new\n", "b.h": "new\n"}, target)
    assert (target / "a.c").read_text() == "old\n" and (target / "b.h").read_text() == "old\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".gen.new")]


def test_failed_swap_restores_previous(tmp_path, monkeypatch):
    target = tmp_path / "gen"
    write_folder({"a.c": "old\n"}, target)
    real_rename = os.rename

    def rename(src, dst):
        if str(src).find(".gen.new") >= 0:
            raise Boom("rename failed")
        real_rename(src, dst)

    monkeypatch.setattr(output.os, "rename", rename)
    with pytest.raises(Boom):
        write_folder({"a.c": "new\n"}, target)
    assert (target / "a.c").read_text() == "old\n"


def _writer(target, tag, rounds):
    for _ in range(rounds):
        write_folder({f"f{i}.txt": f"{tag}\n" * 2000 for i in range(8)}, target)


def test_concurrent_writers_do_not_interleave(tmp_path):
    target = tmp_path / "gen"
    processes = [multiprocessing.Process(target=_writer, args=(target, tag, 15)) for tag in ("A", "B")]
    for p in processes:
        p.start()
    for p in processes:
        p.join(60)
        assert p.exitcode == 0
    contents = {(target / f"f{i}.txt").read_text() for i in range(8)}
    assert len(contents) == 1                     # all files from the same run


def test_write_file_atomic(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    write_file("old", target)
    monkeypatch.setattr(output.os, "replace", lambda *a: (_ for _ in ()).throw(Boom("x")))
    with pytest.raises(Boom):
        write_file("new", target)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
