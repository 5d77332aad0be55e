"""The README stays a user's page and stays whole: at most 300 lines, its sections there, every page it names
exists and every guide is linked from it, every script and benchmark is documented, and its results table is
the one the result files give."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
HEADINGS = [line.lstrip("#").strip() for line in README.splitlines() if line.startswith("#")]
DOCS = ROOT / "docs"
DOCUMENTED = README + "".join(p.read_text() for p in DOCS.glob("*.md"))


def test_the_readme_is_short():
    assert len(README.splitlines()) <= 300, "README.md is for users (at most 300 lines); records go to docs/experiments/"


@pytest.mark.parametrize("section", ["The policy and the loop", "Entry points", "What a run directory holds", "Tasks", "Results",
                                     "Extending crl", "In your own TorchRL pipeline", "Documentation", "Tests", "Layout"])
def test_the_sections_are_there(section):
    assert any(heading.startswith(section) for heading in HEADINGS), f"the README has lost its {section!r} section; headings: {HEADINGS}"


def named_pages() -> list[str]:
    return sorted(set(re.findall(r"`(docs/[\w./-]+)`", README)))


def test_pages_are_found():
    assert len(named_pages()) >= 10, "the pattern no longer matches the README's links to docs/"


@pytest.mark.parametrize("page", named_pages())
def test_every_page_named_exists(page):
    assert (ROOT / page).exists(), f"the README names {page}, which does not exist"


@pytest.mark.parametrize("page", sorted(str(p.relative_to(ROOT)) for p in DOCS.glob("*.md")))
def test_every_guide_is_linked(page):
    assert page in README, f"{page} is not linked from the README's Documentation table"


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in [*ROOT.glob("scripts/*.py"), *ROOT.glob("benchmarks/*.py")]))
def test_every_script_and_benchmark_is_documented(path):
    assert path in DOCUMENTED, f"{path} is mentioned neither in the README nor in docs/*.md"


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
    edited = report.render(README).replace("**99%**", "**98%**", 1)
    assert edited != README and report.render(edited) != edited
