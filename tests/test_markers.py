"""Every pytest marker registered in pyproject.toml is used by a test, and the default run deselects only
markers that exist (a marker nobody uses is dead configuration)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib is Python 3.11+")
def test_registered_markers_are_used():
    import tomllib

    opts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    registered = {m.split(":")[0].strip() for m in opts["markers"]}
    source = "\n".join(p.read_text() for p in (ROOT / "tests").rglob("*.py"))
    used = set(re.findall(r"pytest\.mark\.([a-z_]+)", source))
    assert registered <= used, f"markers registered but used by no test: {sorted(registered - used)}"
    deselected = set(re.findall(r"not ([a-z_]+)", opts["addopts"]))
    assert deselected <= registered, f"addopts deselects unregistered markers: {sorted(deselected - registered)}"


def test_the_slow_files_listed_first_exist():
    """tests/conftest.py's scheduling list names files that exist (a renamed file would drop out silently)."""
    from tests.conftest import SLOW_FILES_FIRST

    missing = [p for p in SLOW_FILES_FIRST if not (ROOT / p).is_file()]
    assert not missing and len(set(SLOW_FILES_FIRST)) == len(SLOW_FILES_FIRST), missing


def test_make_test_keeps_the_collection_order():
    """Without --no-loadscope-reorder pytest-xdist sorts the files by test count and the list above is ignored."""
    make = (ROOT / "Makefile").read_text()
    line = next(ln for ln in make.splitlines() if "-m pytest" in ln and "--dist loadfile" in ln)
    assert "--no-loadscope-reorder" in line, line
