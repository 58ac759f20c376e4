"""The README's performance table is the one the kept `make bench` results file gives (never typed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.bench.goals import GOALS, format_table, rows
from tests.bench.report import KEPT, replace_section, section

ROOT = Path(__file__).resolve().parents[2]


def test_the_readme_table_is_generated_from_the_kept_results():
    doc = json.loads(KEPT.read_text())
    assert section((ROOT / "README.md").read_text()) == format_table(doc), \
        "regenerate: python -m tests.bench.report docs/bench/latest.json --readme README.md"


def test_every_goal_is_measured_in_the_kept_results():
    doc = json.loads(KEPT.read_text())
    assert [r["value"] for r in rows(doc) if r["met"] is None] == []
    assert len(rows(doc)) == len(GOALS)


def test_a_missing_or_failed_benchmark_reads_not_run():
    doc = {"machine": {}, "results": {"run": {"error": "boom"}}}
    assert all(r["value"] == "not run" and r["met"] is None for r in rows(doc))


def test_the_section_is_replaced_between_the_markers_only():
    from tests.bench.report import BEGIN, END

    text = f"a\n{BEGIN}\nold\n{END}\nb\n"
    assert replace_section(text, "new") == f"a\n{BEGIN}\nnew\n{END}\nb\n"
    with pytest.raises(ValueError):
        replace_section("no markers", "x")
