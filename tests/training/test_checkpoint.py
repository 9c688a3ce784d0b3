"""Atomic, pickle-free checkpoint files."""

from __future__ import annotations

import pytest
import torch

from pcreg.training import checkpoint as ckpt_mod
from pcreg.training import load_checkpoint, save_checkpoint


def test_round_trip(tmp_path):
    state = {"step": 3, "w": torch.arange(4.0), "nested": {"a": [1, 2.5, "x"]}}
    path = save_checkpoint(state, tmp_path / "sub" / "last.pt")
    assert path == tmp_path / "sub" / "last.pt"
    back = load_checkpoint(path)
    assert back["step"] == 3 and back["nested"] == {"a": [1, 2.5, "x"]}
    assert torch.equal(back["w"], state["w"])


def test_failed_save_leaves_previous_file_and_no_partial(tmp_path, monkeypatch):
    path = save_checkpoint({"step": 1}, tmp_path / "last.pt")

    def broken_save(obj, f, *args, **kwargs):
        f.write(b"partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_mod.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"step": 2}, path)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint({"step": 2}, tmp_path / "new.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # no temporary, no partial new.pt
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable pcreg checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="not a checkpoint dict"):
        load_checkpoint(tmp_path / "list.pt")


def test_refuses_pickled_objects(tmp_path):
    import datetime

    torch.save({"obj": datetime.date(2020, 1, 1)}, tmp_path / "evil.pt")  # an arbitrary class: refused
    with pytest.raises(ValueError, match="not a readable pcreg checkpoint"):
        load_checkpoint(tmp_path / "evil.pt")
