"""The documentation keeps its shape: a short README for users that begins with the two
commands CI runs, prose without issue numbers or dates, and a validation table whose tests
exist."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PROSE = [README, ROOT / "CHANGELOG.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]

INSTALL_AND_DEMO = "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/heapseg demo --out demo"
TEST_COMMAND = ".venv/bin/python -m pytest"


def test_readme_is_at_most_150_lines():
    assert len(README.read_text().splitlines()) <= 150


@pytest.mark.parametrize("path", PROSE, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_issue_numbers_or_dates_in_prose(path):
    text = path.read_text()
    issues = re.findall(r"issue \d+|#\d+\b", text, flags=re.I)
    dates = re.findall(r"\b\d{4}-\d{2}-\d{2}\b", text)
    assert not issues, f"{path.name}: issue numbers {issues}"
    assert not dates, f"{path.name}: ISO dates {dates}"


def test_every_test_named_in_validation_exists():
    text = (ROOT / "docs" / "validation.md").read_text()
    refs = sorted(set(re.findall(r"(tests/[\w/]+\.py)::(\w+)", text)))
    assert len(refs) > 50
    missing = []
    for file, name in refs:
        f = ROOT / file
        if not f.is_file() or not re.search(rf"^\s*def {name}\(", f.read_text(), flags=re.M):
            missing.append(f"{file}::{name}")
    assert not missing, missing


def test_readme_begins_with_the_install_demo_and_test_commands():
    text = README.read_text()
    first = re.search(r"```(?:bash|sh|shell)?\n(.*?)```", text, flags=re.S)
    assert first, "README has no code block"
    # nothing but the title before the first command
    assert text[:first.start()].strip() == "# heapseg"
    commands = [ln.strip() for ln in first.group(1).splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert commands[:2] == [INSTALL_AND_DEMO, TEST_COMMAND]


def test_readme_commands_are_what_ci_runs():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "-e '.[test]'" in ci and ci.rstrip().splitlines()[-1].strip() == TEST_COMMAND
    # ... after the README's first command as it stands (the install, then the demo)
    first = README.read_text().split("```bash", 1)[1].splitlines()[1]
    assert first.split("&& ")[-1].strip() in ci, first


def test_no_link_to_the_removed_claims_page():
    for path in PROSE:
        assert "claims.md" not in path.read_text(), path.name
