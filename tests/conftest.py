"""Shared test fixtures."""

from pathlib import Path

import pytest

#: The materials folder beside a checkout (paper, real data); absent on some machines.
SHARED_MATERIALS = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def shared_data() -> Path:
    """../shared/data, or skip with a reason when the materials folder is absent."""
    data = SHARED_MATERIALS / "data"
    if not data.is_dir():
        pytest.skip(f"materials folder {data} is absent (it sits beside a checkout, not in it)")
    return data
