"""Every process the smoke tests start keeps its state under the test's tmp dir, never in ~
(the registrar's state file: ``$FUSIONKIT_STATE_DIR/registration.json``)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    """``FUSIONKIT_STATE_DIR`` (and ``XDG_STATE_HOME``) for this test and its children."""
    d = tmp_path / "state"
    monkeypatch.setenv("FUSIONKIT_STATE_DIR", str(d))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))
    return d
