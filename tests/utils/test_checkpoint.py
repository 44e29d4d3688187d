"""Checkpoint paths: presets name shipped checkpoints relative to the repository, the working directory wins."""

from pathlib import Path

import pytest

from mad.utils.checkpoint import REPOSITORY, checkpoint_path, load_checkpoint, save_checkpoint

SHIPPED = Path("pretrained") / "mad-wm-cpu-target.pt"


def test_shipped_relative_path_loads_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert checkpoint_path(SHIPPED) == REPOSITORY / SHIPPED
    assert "model" in load_checkpoint(SHIPPED)


def test_working_directory_file_takes_precedence_and_absent_paths_are_named(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    save_checkpoint(SHIPPED, {"kind": "local"})
    assert checkpoint_path(SHIPPED) == SHIPPED
    assert load_checkpoint(SHIPPED)["kind"] == "local"
    with pytest.raises(FileNotFoundError, match=r"pretrained/absent\.pt.*repository root"):
        load_checkpoint("pretrained/absent.pt")
