"""README.md stays true: its key-space table lists every key of the key space, each with the
consumers KEY_TABLE names."""

import re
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


def _readme_consumers() -> dict[str, set[str]]:
    """Key template -> the consumers its README row names (backticks, "(...)" and " — ..."
    notes off)."""
    rows = {}
    for line in README.splitlines():
        if not line.startswith("| `{p}"):
            continue
        cells = [c.strip().replace("\0", "|") for c in line.replace("\\|", "\0").split("|")]
        template, consumers = cells[1].strip("`"), cells[4].replace("`", "")
        rows[template] = {re.sub(r"\s*(\(.*\)| — .*)$", "", c) for c in consumers.split(", ")}
    return rows


def test_readme_key_table_names_the_consumers_of_key_table():
    rows = _readme_consumers()
    for row in KEY_TABLE:
        assert rows[row.template] == set(row.consumers), (
            f"README says {row.template} is consumed by {sorted(rows[row.template])}, "
            f"KEY_TABLE by {sorted(row.consumers)}"
        )
