"""Shared reliability pieces: atomic checkpoints under a full disk, clear errors on bad resume files."""

import errno
import json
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


# Per-script runs for the kill-and-resume test: small CartPole runs with several checkpoints.
RESUMABLE = {
    "pqn_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 4 --num-steps 16 --num-minibatches 4"
        " --total-timesteps 1280 --checkpoint-every 320 --exploration-fraction 0.5"
    ).split(),
    "dqn_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --total-timesteps 2000"
        " --learning-starts 200 --buffer-size 1000 --batch-size 16"
        " --target-network-frequency 100 --checkpoint-every 500 --exploration-fraction"
        " 0.2"
    ).split(),
    "c51_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --total-timesteps 2000"
        " --learning-starts 200 --buffer-size 1000 --batch-size 16 --n-atoms 11"
        " --target-network-frequency 100 --checkpoint-every 500 --exploration-fraction"
        " 0.2"
    ).split(),
    "rainbow_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --total-timesteps 2000"
        " --learning-starts 200 --buffer-size 1000 --batch-size 16 --n-atoms 11 --v-min 0"
        " --v-max 100 --target-network-frequency 100 --checkpoint-every 500"
    ).split(),
}


@pytest.mark.parametrize("script", sorted(RESUMABLE))
def test_a_killed_run_resumes_to_the_same_weights(tmp_path, script):
    from conftest import kill_after_first_checkpoint, read_run, run_script

    flags = RESUMABLE[script] + ["--no-cuda", "--torch-deterministic", "--seed", "3"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir(), killed.mkdir()
    run_script(script, *flags, cwd=whole)
    checkpoint = kill_after_first_checkpoint(script, flags, killed)
    first = torch.load(checkpoint, weights_only=False)
    run_script(script, "--resume", str(checkpoint.relative_to(killed)), cwd=killed)

    (whole_dir,) = (whole / "runs").iterdir()
    a = torch.load(whole_dir / "checkpoint.pt", weights_only=False)
    b = torch.load(checkpoint, weights_only=False)
    assert b["global_step"] == a["global_step"] > first["global_step"]
    assert a["model"].keys() == b["model"].keys()
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    # The resumed run kept logging into the same run folder, and its curves are the uninterrupted run's:
    # no event lost at the checkpoint, none repeated, the same values (SPS aside, a timing).
    run_dir, scalars = read_run(killed)
    assert run_dir == checkpoint.parent
    _, whole_scalars = read_run(whole)
    assert scalars.keys() == whole_scalars.keys()
    for tag in scalars:
        if tag == "charts/SPS":
            assert [s for s, _ in scalars[tag]] == [s for s, _ in whole_scalars[tag]]
        else:
            assert scalars[tag] == whole_scalars[tag], tag
    steps = [step for step, _ in scalars["charts/SPS"]]
    assert steps == sorted(set(steps)) and steps[-1] == a["global_step"]


# Per-script runs for the divergence test: one checkpoint, at the end (total steps = --checkpoint-every).
DIVERGING = {
    "pqn_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 4 --num-steps 16 --num-minibatches 4"
        " --checkpoint-every 640 --total-timesteps 640 --no-cuda"
    ).split(),
    "dqn_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --learning-starts 200"
        " --buffer-size 1000 --batch-size 16 --checkpoint-every 640 --total-timesteps 640"
        " --no-cuda"
    ).split(),
    "c51_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --learning-starts 200"
        " --buffer-size 1000 --batch-size 16 --n-atoms 11 --checkpoint-every 640"
        " --total-timesteps 640 --no-cuda"
    ).split(),
    "rainbow_hadamax.py": (
        "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --learning-starts 200"
        " --buffer-size 1000 --batch-size 16 --n-atoms 11 --checkpoint-every 640"
        " --total-timesteps 640 --no-cuda"
    ).split(),
}


@pytest.mark.parametrize("script", sorted(DIVERGING))
def test_a_diverged_run_stops_and_keeps_the_last_good_checkpoint(tmp_path, script):
    """A NaN weight (as a diverged update leaves) makes the next loss NaN: the run stops with one line
    and the checkpoint of the run is left as it was."""
    import hashlib

    from conftest import refusal, run_script

    run_script(script, *DIVERGING[script], cwd=tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    good = run_dir / "checkpoint.pt"
    digest = hashlib.sha256(good.read_bytes()).hexdigest()
    poisoned = torch.load(good, weights_only=False)
    first_weight = next(name for name, value in poisoned["model"].items() if value.ndim >= 2)  # not C51's atoms
    poisoned["model"][first_weight][0, 0] = float("nan")
    poisoned["args"]["total_timesteps"] = 1280
    torch.save(poisoned, tmp_path / "poisoned.pt")
    proc = run_script(script, "--resume", "poisoned.pt", cwd=tmp_path, check=False)
    line = refusal(proc, skip_warnings=True)
    assert "training diverged" in line and "is intact" in line
    assert hashlib.sha256(good.read_bytes()).hexdigest() == digest
    assert "checkpoint saved" not in proc.stdout


@pytest.mark.parametrize("script", sorted(DIVERGING))
def test_a_run_killed_after_its_last_update_resumes_into_its_final_evaluation_alone(tmp_path, script):
    """A run killed during --save-model's final evaluation (an hour of greedy Phoenix games) has its last
    checkpoint at its last update: resumed from it, it trains no further and plays the same evaluation."""
    import json

    from conftest import run_script

    run_script(script, *DIVERGING[script], "--save-model", "--eval-episodes", "2", "--seed", "2", cwd=tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    scores = json.loads((run_dir / "eval.json").read_text())
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    written = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    (run_dir / "eval.json").unlink()
    (run_dir / f"{script[:-3]}.pt").unlink()  # what the kill left undone
    run_script(script, "--resume", f"runs/{run_dir.name}/checkpoint.pt", cwd=tmp_path)
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == written  # no update ran: none wrote it again
    assert json.loads((run_dir / "eval.json").read_text()) == scores
    saved = torch.load(run_dir / f"{script[:-3]}.pt", weights_only=False)["model"]
    assert all(torch.equal(saved[k], checkpoint["model"][k]) for k in checkpoint["model"])


@pytest.mark.parametrize("script", sorted(RESUMABLE))
def test_the_same_seed_gives_the_same_losses(tmp_path, script):
    from conftest import read_run, run_script

    losses = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        run_script(script, *RESUMABLE[script], "--no-cuda", "--torch-deterministic", "--seed", "7", cwd=tmp_path / name)
        _, scalars = read_run(tmp_path / name)
        loss_tag = next(tag for tag in ("losses/td_loss", "losses/loss") if tag in scalars)
        losses.append(scalars[loss_tag])
    assert len(losses[0]) >= 3 and losses[0] == losses[1]


@pytest.mark.parametrize("script", sorted(RESUMABLE))
def test_cuda_without_a_gpu_warns_and_runs_on_the_cpu(tmp_path, script):
    from conftest import run_script

    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")  # the warning path needs a machine without one (CI's)
    proc = run_script(script, *RESUMABLE[script], "--cuda", "--total-timesteps", "320", cwd=tmp_path)
    assert "warning: --cuda is set but no GPU is visible" in proc.stderr and "on cpu" in proc.stdout


@pytest.mark.parametrize("script", sorted(RESUMABLE))
def test_tracking_the_representation_logs_it_and_leaves_training_as_it_was(tmp_path, script):
    from conftest import read_run, run_script

    runs = {}
    for name, extra in (("plain", []), ("tracked", ["--track-representation", "--representation-every", "500"])):
        (tmp_path / name).mkdir()
        run_script(script, *RESUMABLE[script], "--no-cuda", "--seed", "5", *extra, cwd=tmp_path / name)
        runs[name] = read_run(tmp_path / name)[1]
    loss_tag = next(tag for tag in ("losses/td_loss", "losses/loss") if tag in runs["plain"])
    assert len(runs["plain"][loss_tag]) >= 3 and runs["plain"][loss_tag] == runs["tracked"][loss_tag]
    assert not any(tag.startswith("representation/") for tag in runs["plain"])
    tracked = {tag: values for tag, values in runs["tracked"].items() if tag.startswith("representation/")}
    assert {"representation/srank_penultimate", "representation/dead_fraction"} <= set(tracked)
    # PQN measures after the update (64 steps each) in which a multiple of 500 falls.
    expected = [512, 1024] if script == "pqn_hadamax.py" else [500, 1000, 1500, 2000]
    assert [step for step, _ in tracked["representation/srank_penultimate"]] == expected


# --------------------------------------------------------------------------------------------------
# Bad input and bad resume files, per script: one `error:` line, a non-zero exit, nothing built.
# Each script's own cases are listed in its test file.
# --------------------------------------------------------------------------------------------------
import test_c51  # noqa: E402
import test_dqn  # noqa: E402
import test_pqn  # noqa: E402
import test_rainbow  # noqa: E402

BAD_INPUT = {
    "pqn_hadamax.py": test_pqn.BAD_INPUT,
    "dqn_hadamax.py": test_dqn.BAD_INPUT,
    "c51_hadamax.py": test_c51.BAD_INPUT,
    "rainbow_hadamax.py": test_rainbow.BAD_INPUT,
}


# Flags every script shares, refused the same way by each.
SHARED_BAD_INPUT = [
    (["--encoder", "nature", "--no-hadamard"], "error: --no-hadamard changes the Hadamax encoder only"),
    (
        ["--encoder", "impala", "--activation", "relu", "--depth", "5"],
        "error: --activation relu, --depth 5 changes the Hadamax",
    ),
    (["--capture-video"], "records the final evaluation, which --save-model runs; add --save-model"),
    (["--eval-epsilon", "1.5"], "--eval-epsilon must lie in [0, 1]"),
    (["--repeat-action-probability", "1.5"], "--repeat-action-probability must lie in [0, 1]"),
    (["--env-id", "CartPole-v1", "--full-action-space"], "set ale-py's Atari envs; CartPole-v1 is not an Atari"),
    (["--env-threads", "-1"], "--env-threads must be 0 (one per CPU) or more"),
    (
        ["--save-model", "--capture-video", "--repeat-action-probability", "0.25"],
        "cannot repeat the sticky actions' random draws",
    ),
]


@pytest.fixture(scope="module")
def refused_runs(tmp_path_factory):
    """{script: [(process, its folder) per case of BAD_INPUT[script] + SHARED_BAD_INPUT]}, each script's cases
    run once, on the first test that asks (conftest.run_script_many: one interpreter, a fork per case)."""
    from conftest import run_script_many

    runs = {}

    def of(script):
        if script not in runs:
            folder = tmp_path_factory.mktemp(script.removesuffix(".py"))
            cases = [["--no-cuda", *flags] for flags, _ in BAD_INPUT[script] + SHARED_BAD_INPUT]
            runs[script] = [(proc, folder / str(i)) for i, proc in enumerate(run_script_many(script, cases, folder))]
        return runs[script]

    return of


@pytest.mark.parametrize(
    "script, case, flags, message",
    [(s, i, f, m) for s, cases in BAD_INPUT.items() for i, (f, m) in enumerate(cases + SHARED_BAD_INPUT)],
)
def test_bad_input_is_refused_in_one_line(refused_runs, script, case, flags, message):
    from conftest import refusal

    proc, folder = refused_runs(script)[case]
    assert proc.args[1:] == ["--no-cuda", *flags]
    assert message in refusal(proc)
    assert not (folder / "runs").exists()  # refused before anything was built


def test_run_script_many_gives_what_separate_runs_give(tmp_path):
    """The forked runs that the refusal tests use: the exit status, the stderr and the folder of a separate
    `python SCRIPT FLAGS`, for a refusal, a tyro error and a run that completes, and a hung run killed."""
    from conftest import run_script, run_script_many

    cases = [
        ["--no-cuda", "--eval-epsilon", "1.5"],
        ["--no-such-flag"],
        (
            "--env-id CartPole-v1 --no-cuda --total-timesteps 64 --num-envs 2 --num-steps 4"
            " --num-minibatches 1 --num-eval-envs 1"
        ).split(),
    ]
    forked = run_script_many("pqn_hadamax.py", cases, tmp_path / "forked")
    for i, (flags, proc) in enumerate(zip(cases, forked)):
        (tmp_path / f"alone{i}").mkdir()
        alone = run_script("pqn_hadamax.py", *flags, cwd=tmp_path / f"alone{i}", check=False)
        assert proc.returncode == alone.returncode, (flags, proc.stderr, alone.stderr)
        assert proc.stderr.replace(str(tmp_path / "forked" / str(i)), "X") == alone.stderr.replace(
            str(tmp_path / f"alone{i}"), "X"
        ), flags
        assert (tmp_path / "forked" / str(i) / "runs").exists() == (tmp_path / f"alone{i}" / "runs").exists()
    assert [p.returncode for p in forked[:2]] == [1, 2] and forked[2].returncode == 0
    (hung,) = run_script_many(
        "pqn_hadamax.py", [["--env-id", "CartPole-v1", "--no-cuda"]], tmp_path / "hung", timeout=3
    )
    assert hung.returncode == -9


@pytest.mark.parametrize("kind", ["foreign", "corrupt"])
@pytest.mark.parametrize("script", list(BAD_INPUT))
def test_a_bad_resume_file_is_refused_in_one_line(tmp_path, script, kind):
    from conftest import refusal, run_script, write_bad_checkpoint

    writer = "dqn_hadamax.py" if script == "pqn_hadamax.py" else "pqn_hadamax.py"
    write_bad_checkpoint(tmp_path / "checkpoint.pt", kind, writer)
    line = refusal(run_script(script, "--resume", "checkpoint.pt", cwd=tmp_path, timeout=120, check=False))
    assert line.startswith("error: --resume")
    assert (f"written by {writer}" if kind == "foreign" else "not a readable checkpoint") in line


@pytest.mark.parametrize("native", [True, False])
def test_bf16_on_a_cpu_without_bf16_instructions_warns(monkeypatch, capsys, native):
    """oneDNN emulates bf16 on a CPU without AVX512-BF16 or AMX (an AVX2 AMD EPYC ran Nature-PQN at 66 agent
    steps/s in bf16, 213 in fp32): --precision bf16 says so there, and only there."""
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: native)
    cpu = torch.device("cpu")
    assert pqn.set_precision("bf16", cpu, True) == "fp32 (no TF32 on the CPU), network under bf16 autocast"
    err = capsys.readouterr().err
    assert ("warning: --precision bf16 on a CPU without bf16 instructions" in err) == (not native)
    for precision in ("fp32", "tf32"):
        pqn.set_precision(precision, cpu, True)
        assert capsys.readouterr().err == ""


def test_precision_sets_tf32_on_a_gpu_and_leaves_the_cpu_alone():
    """tf32 (the default) and bf16 allow TensorFloat-32 matmuls and convs on CUDA, fp32 asks for strict IEEE;
    on the CPU nothing is set. cuDNN autotunes (cudnn.benchmark) only on a GPU without --torch-deterministic.
    The flags are global (and can be set without a GPU), so they are read back and restored here."""
    matmul, conv, cudnn = torch.backends.cuda.matmul, torch.backends.cudnn.conv, torch.backends.cudnn
    saved = matmul.fp32_precision, conv.fp32_precision, cudnn.deterministic, cudnn.benchmark
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    try:
        assert pqn.Args().precision == "tf32" and pqn.Args().torch_deterministic
        assert pqn.set_precision("tf32", cpu, True) == "fp32 (no TF32 on the CPU)"
        assert (matmul.fp32_precision, conv.fp32_precision) == saved[:2]
        assert (cudnn.deterministic, cudnn.benchmark) == (True, False)
        assert pqn.set_precision("tf32", cpu, False) == "fp32 (no TF32 on the CPU)"
        assert (cudnn.deterministic, cudnn.benchmark) == (False, False)  # no cuDNN on the CPU
        assert pqn.set_precision("fp32", cuda, True) == "strict IEEE fp32, deterministic cuDNN"
        assert (matmul.fp32_precision, conv.fp32_precision) == ("ieee", "ieee")
        assert (cudnn.deterministic, cudnn.benchmark) == (True, False)
        assert (
            pqn.set_precision("tf32", cuda, False) == "TF32 matmuls and convolutions, cuDNN autotuned (cudnn.benchmark)"
        )
        assert (matmul.fp32_precision, conv.fp32_precision) == ("tf32", "tf32")
        assert (cudnn.deterministic, cudnn.benchmark) == (False, True)
        assert pqn.set_precision("bf16", cuda, True).endswith("deterministic cuDNN, network under bf16 autocast")
        assert (cudnn.deterministic, cudnn.benchmark) == (True, False)
    finally:
        matmul.fp32_precision, conv.fp32_precision, cudnn.deterministic, cudnn.benchmark = saved


def test_the_eta_runs_at_the_rate_since_eta_since(monkeypatch, capsys):
    """At step 30,000 of 200,000, 50 SPS over the whole run but 10 steps/s over the 1,000 s since learning began
    at step 20,000: the ETA is 170,000 steps at 10/s (a replay agent's warm-up would make it 4.7 h too short)."""
    monkeypatch.setattr(pqn.time, "time", lambda: 5000.0)
    pqn.print_progress(30_000, 200_000, 50, [1.0], "x", eta_since=(20_000, 4000.0))
    pqn.print_progress(30_000, 200_000, 50, [1.0], "x")
    pqn.print_progress(30_000, 200_000, 50, [1.0], "x", eta_since=(30_000, 5000.0))  # no time since: at sps
    assert [line.rsplit("ETA ", 1)[1] for line in capsys.readouterr().out.splitlines()] == [
        "04:43:20",
        "00:56:40",
        "00:56:40",
    ]


ETA_RECORDER = """
import json, sys
sys.path.insert(0, {root!r})
import {module} as m
real, calls = m.print_progress, []
def recording(global_step, total_timesteps, sps, recent_returns, state, eta_since=None):
    calls.append([global_step, eta_since[0]])
    real(global_step, total_timesteps, sps, recent_returns, state, eta_since)
m.print_progress = recording
sys.argv = [{script!r}, *{flags!r}]
m.main()
json.dump(calls, open("calls.json", "w"))
"""


@pytest.mark.parametrize("script", ["dqn_hadamax.py", "c51_hadamax.py", "rainbow_hadamax.py"])
def test_a_replay_agent_s_eta_counts_from_where_learning_starts(tmp_path, script):
    """2 envs, progress every 100 iterations: the line at step 200 is in the warm-up (its ETA at the plain SPS), the
    last one, at 400, counts from step 200, the last check before learning starts at 250."""
    import subprocess
    import sys

    from conftest import ROOT

    flags = "--env-id CartPole-v1 --no-cuda --num-envs 2 --total-timesteps 400 --learning-starts 250"
    flags += " --buffer-size 400 --batch-size 8" + (" --n-atoms 11" if script != "dqn_hadamax.py" else "")
    code = ETA_RECORDER.format(root=str(ROOT), module=script[:-3], script=script, flags=flags.split())
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert json.loads((tmp_path / "calls.json").read_text()) == [[200, 200], [400, 200]]
