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


@pytest.fixture(scope="session", autouse=True)
def _state_outside_home(tmp_path_factory):
    """Every service a test starts, in its process or as a child, keeps its state (the
    registrar's file, error-predict's served model, the fuser's rigid bodies, the exporter's
    captures) in a temp dir, never in ~: ``FUSIONKIT_STATE_DIR`` and ``XDG_STATE_HOME`` for
    the whole session, before any module's fixtures start a service (a test may set its own)."""
    d = tmp_path_factory.mktemp("state")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FUSIONKIT_STATE_DIR", str(d))
        mp.setenv("XDG_STATE_HOME", str(d / "xdg"))
        yield d


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    """The state dir of this test and its children, its own (one test's saved registration or
    model never starts the next one's services): ``tmp_path / "state"``."""
    d = tmp_path / "state"
    monkeypatch.setenv("FUSIONKIT_STATE_DIR", str(d))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))
    return d
