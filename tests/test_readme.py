"""The README stays a user's page and stays true: at most 300 lines, every docs page it names exists, and its
results table is the one the result files give. Its TorchRL pipeline example runs as written in
tests/modules/test_actor.py. What it says, and which scripts or pages it mentions, is not tested."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_the_readme_is_short():
    assert len(README.splitlines()) <= 300, "README.md is for users (at most 300 lines); records go to docs/experiments/"


def named_pages() -> list[str]:
    return sorted(set(re.findall(r"`(docs/[\w./-]+)`", README)))


def test_pages_are_found():
    assert named_pages(), "the pattern no longer matches the README's links to docs/"


@pytest.mark.parametrize("page", named_pages())
def test_every_page_named_exists(page):
    assert (ROOT / page).exists(), f"the README names {page}, which does not exist"


def test_the_results_table_is_the_result_files():
    done = subprocess.run([sys.executable, "benchmarks/report.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_report_fails_on_a_table_edited_by_hand(tmp_path):
    """A figure copied by hand into the table no longer matches: the check can fail."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import report
    finally:
        sys.path.pop(0)
    rendered = report.render(README)
    edited = re.sub(r"\*\*\d+%\*\*", "**1000%**", rendered, count=1)  # the table's first success rate, as no run gives it
    assert edited != rendered and report.render(edited) != edited
