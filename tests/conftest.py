"""Shared helpers for the tests."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PLANTS = ROOT / "plants"

MINIMAL = """\
name: demo
states: [x1, x2]
inputs: [u]
outputs: [y]
f: [x2, -x1]
g: [0, 1]
h: [x1]
"""


@pytest.fixture
def plant_file(tmp_path):
    """Write plant text to a file and return its path."""
    def write(text: str, name: str = "plant.yaml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path
    return write
