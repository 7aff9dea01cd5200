"""The docs are the current state: small, linked to data that exists, free of work diaries.

docs/results.md and docs/performance.md hold each current figure with its command;
the run data behind them lives in docs/runs/ as CSV and JSON only. History belongs
in git, so narration of numbered work periods or tickets is refused
in the docs and in code comments alike.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
RUN_DATA_LIMIT = 1_200_000  # bytes under docs/runs/
PAGE_LINE_LIMITS = {"results.md": 400, "performance.md": 400, "README.md": 400}

# Narration of when or in which work period something was done, not what is true now.
NARRATION = re.compile(
    r"\b(?:session|work period) \d+\b"
    r"|\bissue #?\d+\b"
    r"|\b(?:last|previous|earlier) session\b"
    r"|\b(?:yesterday|earlier today)\b",
    re.IGNORECASE,
)


def prose_files() -> list[Path]:
    pages = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
    code = [
        path
        for folder in ("early", "services", "bench", "scripts", "tests", "deploy")
        for path in sorted((ROOT / folder).rglob("*"))
        if path.suffix in {".py", ".sh", ".yml", ".yaml", ".json5", ".md"}
    ]
    return [path for path in pages + code if path.is_file() and path != Path(__file__)]


def test_run_data_is_small_csv_and_json():
    files = [path for path in (DOCS / "runs").rglob("*") if path.is_file()]
    assert files, "docs/runs/ holds the data behind the docs' figures"
    others = [str(path.relative_to(ROOT)) for path in files if path.suffix not in {".csv", ".json"}]
    assert not others, f"run data other than CSV/JSON: {others[:5]}"
    total = sum(path.stat().st_size for path in files)
    assert total < RUN_DATA_LIMIT, f"docs/runs/ holds {total} bytes (limit {RUN_DATA_LIMIT})"


@pytest.mark.parametrize("page", sorted(PAGE_LINE_LIMITS))
def test_result_pages_stay_short(page: str):
    path = ROOT / page if page == "README.md" else DOCS / page
    lines = len(path.read_text().splitlines())
    assert lines <= PAGE_LINE_LIMITS[page], f"{page} has {lines} lines"


def test_every_run_folder_the_docs_cite_exists_and_every_kept_one_is_cited():
    text = "\n".join(path.read_text() for path in [ROOT / "README.md", *DOCS.rglob("*.md")])
    cited = set(re.findall(r"docs/runs/([\w.-]+)|\(runs/([\w.-]+)", text))
    cited_names = {a or b for a, b in cited}
    kept = {path.name for path in (DOCS / "runs").iterdir() if path.is_dir()}
    assert cited_names - kept == set(), "the docs cite run data that is not there"
    assert kept - cited_names == set(), "run data no page cites (delete it or cite it)"


def test_no_work_diary_in_docs_or_comments():
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in prose_files()
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
        if NARRATION.search(line)
    ]
    assert not found, "narration of history:\n" + "\n".join(found[:20])


def test_the_narration_pattern_catches_a_diary_line():
    # The number is filled in, so this file does not itself hold the lines it forbids.
    number = 14
    assert NARRATION.search(f"(Before session {number} a SIGTERM ended the launcher at once.)")
    assert NARRATION.search(f"as measured for issue {number}")
    assert not NARRATION.search("How was this teaching session? 5 minutes per session")
