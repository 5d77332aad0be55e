"""The README stays whole: every section it sends the reader to exists, and every script and benchmark
is documented. (Session 13 lost the Evaluation, Experts and Correction sections in one edit, and the
"see "Experts"" left behind pointed at nothing.)"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
HEADINGS = [line.lstrip("#").strip() for line in README.splitlines() if line.startswith("#")]


def references() -> list[str]:
    quoted = re.findall(r'see "([^"]+)"', README)
    bare = re.findall(r"see (Benchmarks|Environments|Tests|Layout|Status)\b", README)
    return sorted(set(quoted + bare))


def test_the_references_are_found():
    assert references(), "the pattern no longer matches the README's cross-references"


@pytest.mark.parametrize("name", references())
def test_every_section_referenced_exists(name):
    assert any(heading.startswith(name) for heading in HEADINGS), (
        f'the README says see "{name}", but no heading starts with it; headings: {HEADINGS}')


@pytest.mark.parametrize("path", sorted(str(p.relative_to(ROOT)) for p in [*ROOT.glob("scripts/*.py"), *ROOT.glob("benchmarks/*.py")]))
def test_every_script_and_benchmark_is_documented(path):
    assert path in README, f"{path} is not mentioned in the README"


@pytest.mark.parametrize("section", ["Evaluation", "Experts", "Closed-loop correction", "What the buffer holds",
                                     "In your own TorchRL pipeline", "Benchmarks", "Tests"])
def test_the_main_sections_are_there(section):
    assert any(heading.startswith(section) for heading in HEADINGS), f"the README has lost its {section!r} section"
