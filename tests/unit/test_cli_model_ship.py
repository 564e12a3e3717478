"""``fusionkit train --out`` and ``fusionkit model ship``: training never writes the shipped
models; shipping validates every file before it replaces any, and the default models folder
does not depend on the current directory."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from fusionkit.cli import build_parser, main
from fusionkit.errormodel.rating import DEFAULT_MODEL, default_models_dir
from tests.modelutil import boosting_bytes, handmade

ROOT = Path(__file__).resolve().parents[2]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def boosting() -> bytes:
    return boosting_bytes(seed=5)


@pytest.fixture
def shipped(tmp_path: Path) -> Path:
    """A stand-in for models/: the two shipped names and a card."""
    d = tmp_path / "models"
    d.mkdir()
    (d / "error-boosting.onnx").write_bytes(b"old boosting")
    (d / "error-gamma.onnx").write_bytes(b"old gamma")
    (d / "README.md").write_text("old card\n")
    return d


def test_the_default_models_folder_is_the_checkouts_whatever_the_current_directory(
    tmp_path, monkeypatch
):
    (tmp_path / "models").mkdir()  # a ./models that must not be picked up
    monkeypatch.chdir(tmp_path)
    assert default_models_dir() == (ROOT / "models").resolve()
    assert (default_models_dir() / DEFAULT_MODEL).is_file()


def test_train_writes_out_models_by_default_never_the_shipped_folder():
    args = build_parser().parse_args(["train"])
    assert args.out == "out/models"
    assert Path(args.out).resolve() != default_models_dir()


def test_train_refuses_the_shipped_folder_as_out(capsys):
    assert main(["train", "--out", str(default_models_dir()), "--minutes", "0.1"]) == 2
    assert "fusionkit model ship" in capsys.readouterr().err


def test_ship_a_folder_replaces_the_model_and_the_card(tmp_path, shipped, boosting, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "error-boosting.onnx").write_bytes(boosting)
    (out / "README.md").write_text("new card\n")
    assert main(["model", "ship", str(out), "--models-dir", str(shipped)]) == 0
    assert (shipped / "error-boosting.onnx").read_bytes() == boosting
    assert (shipped / "error-gamma.onnx").read_bytes() == b"old gamma"  # not in the folder
    assert (shipped / "README.md").read_text() == "new card\n"
    said = capsys.readouterr().out
    assert f"sha256 {hashlib.sha256(boosting).hexdigest()[:12]}" in said
    assert not list(shipped.glob(".*.tmp"))  # write_atomic left no temporary file


def test_ship_refuses_everything_when_one_file_fails_validation(
    tmp_path, shipped, boosting, capsys
):
    out = tmp_path / "out"
    out.mkdir()
    (out / "error-boosting.onnx").write_bytes(boosting)
    (out / "error-gamma.onnx").write_bytes(b"not an onnx model")
    before = {p.name: _sha(p) for p in shipped.iterdir()}
    assert main(["model", "ship", str(out), "--models-dir", str(shipped)]) == 2
    assert "refused" in capsys.readouterr().err
    assert {p.name: _sha(p) for p in shipped.iterdir()} == before


def test_ship_refuses_a_model_whose_kind_is_not_its_name(tmp_path, shipped, capsys):
    wrong = tmp_path / "error-boosting.onnx"
    wrong.write_bytes(handmade(0.5))  # a valid "linear" model
    assert main(["model", "ship", str(wrong), "--models-dir", str(shipped)]) == 2
    assert "holds a linear model" in capsys.readouterr().err
    assert (shipped / "error-boosting.onnx").read_bytes() == b"old boosting"


def test_ship_refuses_other_names_and_the_shipped_folder_itself(tmp_path, shipped, capsys):
    other = tmp_path / "mine.onnx"
    other.write_bytes(b"x")
    assert main(["model", "ship", str(other), "--models-dir", str(shipped)]) == 2
    assert "not a shipped model name" in capsys.readouterr().err
    assert main(["model", "ship", str(shipped), "--models-dir", str(shipped)]) == 2
    assert "already in the shipped models folder" in capsys.readouterr().err
