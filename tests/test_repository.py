"""Repository-wide checks on the checkout's text (tracked files, and untracked ones git does not ignore): code,
configs, tests and guides date things by results files, records or calendar dates, never by a running number
of working sessions."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# built in two parts, so this file's own text does not match it
RUNNING_NUMBER = "sess" + r"ions? [0-9]"
# the record (docs/experiments/) and measured results (benchmarks/results/) keep their history as written
CHECKED = ["crl", "configs", "scripts", "tests", ":(glob)benchmarks/*.py", ":(glob)experiments/*", "README.md", ":(glob)docs/*.md"]


def git_grep(pattern: str, *pathspecs: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "grep", "--untracked", "-n", "-i", "-E", pattern, "--", *pathspecs],
                          cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module")
def git_checkout():
    inside = subprocess.run(["git", "rev-parse", "--is-inside-work-tree"], cwd=ROOT, capture_output=True, text=True)
    if inside.returncode != 0 or inside.stdout.strip() != "true":
        pytest.skip("not a git checkout: git grep has nothing to search")


def test_nothing_is_dated_by_a_session_number(git_checkout):
    found = git_grep(RUNNING_NUMBER, *CHECKED)
    assert found.returncode in (0, 1), found.stderr  # 1: no match; anything else is git failing
    assert found.returncode == 1, ("date these by a results file, a record (docs/experiments/...) or a calendar date, "
                                   "not by a working session's number:\n" + found.stdout)


def test_the_pattern_finds_a_session_number(git_checkout):
    """The grep can fail: the pattern matches the dating it is for (and not pytest's session scope), and this
    file, searched like the rest, does not match it."""
    assert re.search(RUNNING_NUMBER, "as measured in " + "Sess" + "ion 42's run", re.IGNORECASE)
    assert re.search(RUNNING_NUMBER, "sess" + "ions 3 to 5", re.IGNORECASE)
    assert not re.search(RUNNING_NUMBER, '@pytest.fixture(scope="session")', re.IGNORECASE)
    assert git_grep(RUNNING_NUMBER, "tests/test_repository.py").returncode == 1
