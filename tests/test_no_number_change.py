"""Edits that only move or reword code change no number: each script against its own copy at a reference commit.

Both copies run here, on this machine, with the same fixed-seed flags (CartPole, and a short Atari run with
--torch-deterministic; each with and without --compile), so the check holds bit for bit on any CPU: every
TensorBoard scalar but SPS, the final evaluation and the saved model's tensors must be equal. Files the old copy
wrote must still load in the new one: its saved model replays its final evaluation under --eval-model, and its
checkpoint of a killed run resumes to the weights and curves of its uninterrupted run.

REFERENCE names, per script, the last commit whose numbers the script must still give. A change that is meant to
change numbers (a new random stream, a fixed defect) moves the script's entry to its own commit, with the reason
in the commit message; nothing else moves it. The old copies come from the repository's history (`git show`), so
this file needs a clone, not an archive of the tree.
"""

import json
import pathlib
import subprocess

import pytest
import torch

from conftest import ROOT, kill_after_first_checkpoint, read_run, run_script

# 00d46b6: the review defects of issue 42 changed numbers on purpose (DQN and C51 draw replay sampling and actions
# from two spawned streams; with --compile the representation metrics measure all three blocks, which adds tags
# in all four). Up to 4bbc387 the readability work of issue 42 gave 1e28098's numbers in every case here.
REFERENCE = {
    "pqn_hadamax.py": "00d46b6e3cffdc2fb8899ed3fb1a3823df8d2ed8",
    "dqn_hadamax.py": "00d46b6e3cffdc2fb8899ed3fb1a3823df8d2ed8",
    "c51_hadamax.py": "00d46b6e3cffdc2fb8899ed3fb1a3823df8d2ed8",
    "rainbow_hadamax.py": "00d46b6e3cffdc2fb8899ed3fb1a3823df8d2ed8",
}
# Files written before issue 42 (1e28098) must still load: Rainbow's replay memory was numpy arrays then.
WROTE_FILES = "1e28098843cf89e25854ead9ef169c9a6e329126"

COMMON = "--no-cuda --torch-deterministic --seed 3 --save-model --eval-episodes 2".split()
CARTPOLE = {
    "pqn_hadamax.py": (
        "--num-envs 4 --num-steps 16 --num-minibatches 4 --total-timesteps 1280 --checkpoint-every 320"
        " --exploration-fraction 0.5"
    ).split(),
    "dqn_hadamax.py": (
        "--num-envs 2 --num-eval-envs 1 --total-timesteps 1200 --learning-starts 200 --buffer-size 1000"
        " --batch-size 16 --target-network-frequency 100 --checkpoint-every 400 --exploration-fraction 0.2"
    ).split(),
    "c51_hadamax.py": (
        "--num-envs 2 --num-eval-envs 1 --total-timesteps 1200 --learning-starts 200 --buffer-size 1000"
        " --batch-size 16 --n-atoms 11 --target-network-frequency 100 --checkpoint-every 400"
        " --exploration-fraction 0.2"
    ).split(),
    "rainbow_hadamax.py": (
        "--num-envs 2 --num-eval-envs 1 --total-timesteps 1200 --learning-starts 200 --buffer-size 1000"
        " --batch-size 16 --n-atoms 11 --v-min 0 --v-max 100 --target-network-frequency 100"
        " --checkpoint-every 400"
    ).split(),
}
REPLAY_ATARI = (
    "--num-envs 2 --num-eval-envs 1 --total-timesteps 96 --learning-starts 32 --buffer-size 1000"
    " --batch-size 4 --target-network-frequency 16 --track-representation --representation-every 48"
).split()
ATARI = {
    "pqn_hadamax.py": (
        "--num-envs 4 --num-eval-envs 1 --num-steps 8 --num-minibatches 2 --total-timesteps 96"
        " --track-representation --representation-every 32"
    ).split(),
    "dqn_hadamax.py": REPLAY_ATARI,
    "c51_hadamax.py": REPLAY_ATARI,
    "rainbow_hadamax.py": REPLAY_ATARI,
}


def reference_copy(script: str, folder: pathlib.Path, commit: str | None = None) -> pathlib.Path:
    """folder/script as it was at commit, REFERENCE[script] by default (same file name: the scripts write it into
    their files)."""
    commit = commit or REFERENCE[script]
    proc = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{script}"], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(
            f"git cannot show {script} at {commit[:7]} ({proc.stderr.strip()}): this check needs a clone "
            "of the repository with its history"
        )
    folder.mkdir(parents=True, exist_ok=True)
    (folder / script).write_text(proc.stdout)
    return folder / script


def outputs(cwd: pathlib.Path, script: str):
    """(scalars but SPS, final evaluation scores, saved model tensors) of the one run under cwd/runs."""
    run_dir, scalars = read_run(cwd)
    scalars.pop("charts/SPS", None)
    scores = json.loads((run_dir / "eval.json").read_text())["episodic_returns"]
    model = torch.load(run_dir / f"{script[:-3]}.pt", weights_only=False)["model"]
    return scalars, scores, model


def assert_same(old, new):
    (old_scalars, old_scores, old_model), (new_scalars, new_scores, new_model) = old, new
    assert new_scalars.keys() == old_scalars.keys()
    for tag in old_scalars:
        assert new_scalars[tag] == old_scalars[tag], tag
    assert new_scores == old_scores
    assert new_model.keys() == old_model.keys()
    for name in old_model:
        assert torch.equal(new_model[name], old_model[name]), name


def run_pair(tmp_path, script, flags):
    """The reference copy and the current script, each run once with flags in a folder of its own."""
    old_dir, new_dir = tmp_path / "old", tmp_path / "new"
    reference_copy(script, old_dir)
    new_dir.mkdir()
    old_proc = run_script(script, *flags, cwd=old_dir)
    new_proc = run_script(script, *flags, cwd=new_dir)
    return old_dir, new_dir, old_proc, new_proc


@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compile"])
@pytest.mark.parametrize("script", sorted(CARTPOLE))
def test_cartpole_run_gives_the_reference_numbers(tmp_path, script, compiled):
    flags = ["--env-id", "CartPole-v1", *CARTPOLE[script], *COMMON] + (["--compile"] if compiled else [])
    old_dir, new_dir, _, _ = run_pair(tmp_path, script, flags)
    old = outputs(old_dir, script)
    losses = [tag for tag in old[0] if tag.startswith("losses/")]
    assert len(old[0]["charts/episodic_return"]) > 5 and losses and all(len(old[0][tag]) > 1 for tag in losses)
    assert_same(old, outputs(new_dir, script))


@pytest.mark.slow
@pytest.mark.parametrize("compiled", [False, True], ids=["eager", "compile"])
@pytest.mark.parametrize("script", sorted(ATARI))
def test_atari_run_gives_the_reference_numbers(tmp_path, script, compiled):
    flags = ["--env-id", "Breakout-v5", *ATARI[script], *COMMON] + (["--compile"] if compiled else [])
    old_dir, new_dir, _, new_proc = run_pair(tmp_path, script, flags)
    if compiled:
        assert "--compile: 2 of 3 Hadamax blocks fused" in new_proc.stdout
    old = outputs(old_dir, script)
    assert any(tag.startswith("representation/") for tag in old[0]) and any(tag.startswith("losses/") for tag in old[0])
    assert_same(old, outputs(new_dir, script))


@pytest.mark.parametrize("script", sorted(CARTPOLE))
def test_files_the_reference_wrote_still_load(tmp_path, script):
    """Its saved model replays its final evaluation under --eval-model, and its checkpoint of a killed run
    resumes (in the current script) to the weights and curves of its uninterrupted run."""
    flags = ["--env-id", "CartPole-v1", *CARTPOLE[script], *COMMON]
    whole, killed, evaluated = tmp_path / "whole", tmp_path / "killed", tmp_path / "evaluated"
    old_script = reference_copy(script, tmp_path / "old", WROTE_FILES)
    for folder in (whole, killed, evaluated):
        folder.mkdir()
        (folder / script).write_bytes(old_script.read_bytes())
    run_script(script, *flags, cwd=whole)
    checkpoint = kill_after_first_checkpoint(str(old_script), flags, killed)
    (killed / script).unlink()  # from here on the current script
    run_script(script, "--resume", str(checkpoint.relative_to(killed)), cwd=killed)
    assert_same(outputs(whole, script), outputs(killed, script))

    (run_dir,) = (whole / "runs").iterdir()
    (evaluated / script).unlink()
    model = run_dir / f"{script[:-3]}.pt"
    proc = run_script(script, "--eval-model", str(model), "--no-cuda", cwd=evaluated)
    assert "evaluating the final model" in proc.stdout
    (eval_dir,) = (evaluated / "runs").iterdir()
    assert json.loads((eval_dir / "eval.json").read_text()) == json.loads((run_dir / "eval.json").read_text())
