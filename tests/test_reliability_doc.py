"""docs/RELIABILITY.md cannot drift: every test it names exists, and every count it quotes is the test's constant."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "RELIABILITY.md"


def _table_rows() -> list[str]:
    text = DOC.read_text()
    section = text.split("## What was tried", 1)[1].split("\n## ", 1)[0]
    return [line for line in section.splitlines() if line.startswith("| ") and "::" in line]


def test_the_table_has_a_row_per_reader_and_stop():
    assert len(_table_rows()) >= 12


def test_every_named_test_exists():
    for row in _table_rows():
        for file, name in re.findall(r"`tests/(test_\w+)\.py::(\w+)`", row):
            module = importlib.import_module(file)
            assert callable(getattr(module, name, None)), f"docs/RELIABILITY.md names {file}::{name}, which is gone"


def test_every_quoted_count_is_the_constant_of_its_test_module():
    checked = 0
    for row in _table_rows():
        modules = {importlib.import_module(f) for f, _ in re.findall(r"`tests/(test_\w+)\.py::(\w+)`", row)}
        for constant, count in re.findall(r"`([A-Z_]+)` = (\d+)", row):
            values = {getattr(m, constant) for m in modules if hasattr(m, constant)}
            value = values.pop() if len(values) == 1 else None
            value = len(value) if isinstance(value, tuple) else value
            assert value == int(count), f"docs/RELIABILITY.md says {constant} = {count}, the test has {value}"
            checked += 1
    assert checked >= 11
