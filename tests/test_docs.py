"""The CLI reference in docs/cli.md matches the commands' --help."""
from pathlib import Path

from crplace_cli.docgen import cli_reference

ROOT = Path(__file__).resolve().parents[1]


def test_cli_reference_is_current():
    on_disk = (ROOT / "docs" / "cli.md").read_text()
    assert on_disk == cli_reference(), "docs/cli.md is stale: run `python -m crplace_cli.docgen`"


def test_readme_links_the_cli_reference():
    assert "docs/cli.md" in (ROOT / "README.md").read_text()
