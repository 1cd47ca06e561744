"""The tests of studies/ (make paper): they import the studies, which are not part of the package,
from the repository. A package of its own (study_tests), so this conftest does not shadow tests/conftest.py."""
from __future__ import annotations

import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[2]
if str(REPOSITORY) not in sys.path:
    sys.path.insert(0, str(REPOSITORY))
