"""README.md stays true: its key-space table lists every key of the key space."""

from pathlib import Path

from fusionkit.mesh.keys import KEY_TABLE

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()


def test_readme_key_table_lists_every_key():
    for row in KEY_TABLE:
        assert f"| `{row.template}` |" in README, f"README key table lacks {row.template}"


def test_readme_starts_with_the_main_command_and_the_test_command():
    head = README.split("---")[0]
    assert "fusionkit up" in head
    assert "<!-- test-command" in head and "python -m pytest" in head
