"""The report's tables and the history's tables are what the stored results render today: a change to a table's
code, or to a stored result, that moves a published number fails here until the page is rendered again."""

import re

import pytest

from benchmarks import adversarial, camera_heights, floor_plan, report, upright
from benchmarks.common import BENCHMARKS_MD, EXPERIMENTS, read_rows, write_rows
from benchmarks.selection import run_part
from benchmarks.selection_parts import PARTS
from benchmarks.selection_report import render

STORED_RUNS = report.RESULTS / "selection"


def block(text: str, name: str) -> str:
    found = re.search(rf"<!-- {re.escape(name)}:start -->\n(.*?)\n<!-- {re.escape(name)}:end -->", text, re.DOTALL)
    assert found, f"no block {name}"
    return found.group(1)


def table_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("|")]


def test_the_report_holds_the_tables_the_stored_results_render():
    text = BENCHMARKS_MD.read_text()
    for name, lines in report.tables().items():
        assert block(text, f"report_{name}") == "\n".join(lines), f"BENCHMARKS.md's {name} table is stale"


def test_the_report_reads_like_a_report():
    text = BENCHMARKS_MD.read_text()
    assert len(text.splitlines()) <= 800
    linked = set(re.findall(r"\(docs/experiments/([\w-]+)\.md\)", text))
    assert linked == {page.stem for page in EXPERIMENTS.glob("*.md")}, "every history page linked, none missing"


@pytest.mark.parametrize("part", [p for p in PARTS if p != "quick" and run_part(p, STORED_RUNS, train=False)])
def test_every_stored_part_renders_its_history_tables(part):
    runs = run_part(part, STORED_RUNS, train=False)
    stored = block((EXPERIMENTS / "selection-parts.md").read_text(), f"selection_{part}")
    assert table_lines(stored) == table_lines(render(part, runs, None))


@pytest.mark.parametrize(
    "rows, summary, page",
    [
        ("upright_frames.csv", upright.summary_lines, "capture"),
        ("upright_frames_dev.csv", upright.summary_lines, "capture"),
        ("camera_heights_frames.csv", camera_heights.summary_lines, "capture"),
        ("camera_heights_frames_dev.csv", camera_heights.summary_lines, "capture"),
        ("adversarial_rooms.csv", adversarial.summary, "selection-scores"),
        ("adversarial_rooms_test.csv", adversarial.summary, "selection-scores"),
        ("floor_plan_rooms.csv", floor_plan.summary_rows, "floor-plans"),
        ("floor_plan_rooms_dev.csv", floor_plan.summary_rows, "floor-plans"),
    ],
)
def test_every_stored_table_of_rows_renders_its_history_table(rows, summary, page):
    rendered = "\n".join(summary(read_rows(report.RESULTS / rows)))
    assert rendered in (EXPERIMENTS / f"{page}.md").read_text()


def test_rows_read_back_as_written(tmp_path):
    rows = [{"room": "a", "seed": 10, "iou": 0.5}, {"room": "b", "seed": 11, "iou": 0.25, "extra": "x"}]
    write_rows(tmp_path / "rows.csv", rows)
    assert read_rows(tmp_path / "rows.csv") == rows
