"""Shared reliability pieces: atomic checkpoints under a full disk, clear errors on bad resume files."""

import errno
import pickle

import pytest
import torch

import pqn_hadamax as pqn


def test_atomic_save_replaces_the_file(tmp_path):
    path = str(tmp_path / "ckpt.pt")
    pqn.save_atomically({"step": 1}, path)
    pqn.save_atomically({"step": 2}, path)
    assert torch.load(path)["step"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_a_full_disk_mid_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = str(tmp_path / "ckpt.pt")
    pqn.save_atomically({"step": 1, "weights": torch.arange(10)}, path)
    real_save = torch.save

    def save_until_the_disk_is_full(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as handle:  # what a write cut short by ENOSPC leaves behind
            handle.truncate(7)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", save_until_the_disk_is_full)
    with pytest.raises(OSError, match="No space left"):
        pqn.save_atomically({"step": 2, "weights": torch.zeros(10)}, path)
    monkeypatch.undo()
    assert torch.load(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no half-written temporary file left


def test_resume_refuses_missing_corrupt_and_foreign_files(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        pqn.load_checkpoint(str(tmp_path / "nothing.pt"), "pqn_hadamax.py")
    corrupt = tmp_path / "corrupt.pt"
    pqn.save_atomically({"script": "pqn_hadamax.py", "x": torch.zeros(1000)}, str(corrupt))
    corrupt.write_bytes(corrupt.read_bytes()[:100])
    with pytest.raises(SystemExit, match="not a readable checkpoint"):
        pqn.load_checkpoint(str(corrupt), "pqn_hadamax.py")
    foreign = tmp_path / "foreign.pt"
    pqn.save_atomically({"script": "dqn_hadamax.py"}, str(foreign))
    with pytest.raises(SystemExit, match="written by dqn_hadamax.py, not pqn_hadamax.py"):
        pqn.load_checkpoint(str(foreign), "pqn_hadamax.py")
    other = tmp_path / "weights.pt"
    torch.save({"model": {}}, other)
    with pytest.raises(SystemExit, match="not a checkpoint of these scripts"):
        pqn.load_checkpoint(str(other), "pqn_hadamax.py")
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(SystemExit, match="not a readable checkpoint"):
        pqn.load_checkpoint(str(text), "pqn_hadamax.py")


def test_rng_states_round_trip():
    import random

    import numpy as np

    states = pqn.rng_states()
    first = (random.random(), np.random.rand(), torch.rand(1).item())
    pqn.set_rng_states(pickle.loads(pickle.dumps(states)))
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == first
