"""DQN: the update-to-data ratio with several envs, bad input, Atari smoke runs, and a CartPole learning run."""

import re
import shutil

import numpy as np
import pytest
import torch

import dqn_hadamax as dqn
from conftest import cartpole_returns, read_run, run_script


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """Single-threaded torch in the runs: the small batches gain nothing from a second thread, and on a
    busy machine a parallel op waits for its descheduled partner (10x slower MLP steps measured here)."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def test_defaults_are_cleanrl_atari_values():
    args = dqn.Args()
    assert (args.total_timesteps, args.buffer_size, args.batch_size, args.gamma, args.learning_starts) == (
        10_000_000,
        1_000_000,
        32,
        0.99,
        80_000,
    )
    assert (args.train_frequency, args.start_e, args.end_e, args.exploration_fraction) == (4, 1.0, 0.01, 0.1)
    assert (args.learning_rate, args.target_network_frequency, args.tau, args.num_envs) == (1e-4, 1000, 1.0, 1)
    assert args.env_id == "Breakout-v5" and args.encoder == "hadamax" and args.reward_scale == 1.0


def test_updates_keep_the_update_to_data_ratio_for_any_number_of_envs():
    """Gradient steps due after each vector step: the same count per agent step whatever --num-envs is,
    and with one env exactly CleanRL's `global_step > learning_starts and global_step % train_frequency == 0`."""
    cleanrl = sum(1 for step in range(1, 10_001) if step > 1000 and step % 4 == 0)
    assert dqn.steps_due(10_000, 1000, 4) == cleanrl == 2250
    for num_envs in (1, 2, 3, 8, 128):
        steps = [dqn.steps_due(num_envs * i, 1000, 4) for i in range(1, 10_000 // num_envs + 1)]
        assert all(b >= a for a, b in zip(steps, steps[1:]))
        assert abs(steps[-1] - (num_envs * len(steps) - 1000) / 4) < 1
    assert dqn.steps_due(500, 1000, 4) == 0


def test_linear_schedule():
    assert dqn.linear_schedule(1.0, 0.01, 100, 0) == 1.0
    assert dqn.linear_schedule(1.0, 0.01, 100, 50) == pytest.approx(0.505)
    assert dqn.linear_schedule(1.0, 0.01, 100, 1000) == 0.01
    assert dqn.linear_schedule(1.0, 0.01, 0, 0) == 0.01


TINY_CARTPOLE = (
    "--env-id CartPole-v1 --no-cuda --total-timesteps 2000 --learning-starts 1000"
    " --buffer-size 2000 --batch-size 16 --target-network-frequency 100"
    " --num-eval-envs 1"
).split()


def test_several_envs_give_the_same_number_of_updates(tmp_path):
    counts = []
    for num_envs in ("1", "4"):
        folder = tmp_path / num_envs
        folder.mkdir()
        proc = run_script("dqn_hadamax.py", *TINY_CARTPOLE, "--num-envs", num_envs, cwd=folder)
        counts.append(
            re.search(r"([\d,]+) agent steps, ([\d,]+) gradient steps, ([\d,]+) target updates", proc.stdout).groups()
        )
    assert counts[0] == counts[1] == ("2,000", "250", "10")


BAD_INPUT = [
    (["--checkpoint-every", "-1"], "--checkpoint-every must be 0 or more"),
    (["--representation-every", "0"], "--representation-every must be positive"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--train-frequency", "0"], "--train-frequency must be positive"),
    (["--learning-starts", "10", "--batch-size", "32"], "--learning-starts 10 is less than --batch-size 32"),
    (["--buffer-size", "16", "--batch-size", "32"], "--buffer-size 16 is less than --batch-size 32"),
    (["--tau", "0"], "--tau"),
    (["--end-e", "1.5"], "--end-e"),
    (["--env-id", "Breakot-v5"], "Breakout-v5"),
    (["--env-id", "Pendulum-v1"], "Discrete"),
    (["--buffer-size", str(10**10)], "lower --buffer-size"),
]


def test_help_documents_cleanrls_flags(tmp_path):
    proc = run_script("dqn_hadamax.py", "--help", cwd=tmp_path, timeout=120)
    for field in dqn.Args.__dataclass_fields__:
        assert f"--{field.replace('_', '-')}" in proc.stdout
    for flag in (
        "--env-id --seed --total-timesteps --learning-rate --num-envs --buffer-size"
        " --gamma --tau --target-network-frequency --batch-size --start-e --end-e"
        " --exploration-fraction --learning-starts --train-frequency --encoder --hadamard"
        " --maxpool --activation"
    ).split():
        assert flag in proc.stdout


TRAIN_TAGS = {"charts/SPS", "charts/epsilon", "losses/td_loss", "losses/q_values"}
TINY_ATARI = (
    "--no-cuda --num-envs 2 --num-eval-envs 1 --total-timesteps 64 --learning-starts"
    " 32 --buffer-size 1000 --batch-size 4 --target-network-frequency 16"
).split()


def test_atari_smoke_run_logs_the_tags(tmp_path):
    proc = run_script("dqn_hadamax.py", "--env-id", "Breakout-v5", *TINY_ATARI, cwd=tmp_path)
    assert "4,125,124 parameters" in proc.stdout
    assert "64 agent steps, 8 gradient steps, 2 target updates" in proc.stdout
    run_dir, scalars = read_run(tmp_path)
    assert run_dir.name.startswith("Breakout-v5__dqn_hadamax__1__")
    assert TRAIN_TAGS <= set(scalars)
    assert scalars["charts/SPS"][-1][0] == 64
    assert (run_dir / "args.json").exists()


def test_atari_games_end_and_are_logged_as_whole_games(tmp_path):
    """Nature encoder (cheap), pure exploration on Breakout: whole games with unclipped scores, eval games too."""
    run_script(
        "dqn_hadamax.py",
        "--env-id",
        "Breakout-v5",
        "--encoder",
        "nature",
        "--no-cuda",
        "--num-envs",
        "4",
        "--num-eval-envs",
        "1",
        "--start-e",
        "1",
        "--end-e",
        "1",
        "--total-timesteps",
        "2400",
        "--learning-starts",
        "2000",
        "--buffer-size",
        "3000",
        cwd=tmp_path,
    )
    _, scalars = read_run(tmp_path)
    lengths = [v for _, v in scalars["charts/episodic_length"]]
    assert len(lengths) >= 2 and min(lengths) > 100  # 5 lives
    assert all(float(v).is_integer() for _, v in scalars["charts/episodic_return"])


@pytest.mark.slow
def test_script_runs_alone_in_an_empty_folder(tmp_path):
    shutil.copy(dqn.__file__, tmp_path / "dqn_hadamax.py")
    proc = run_script(
        "dqn_hadamax.py", "--env-id", "Pong-v5", *TINY_ATARI, "--save-model", "--eval-episodes", "1", cwd=tmp_path
    )
    run_dir, scalars = read_run(tmp_path)
    assert TRAIN_TAGS <= set(scalars) and "eval/final_episodic_return" in scalars
    assert (run_dir / "dqn_hadamax.pt").exists() and (run_dir / "eval.json").exists()
    checkpoint = torch.load(run_dir / "dqn_hadamax.pt", weights_only=False)
    assert checkpoint["args"]["env_id"] == "Pong-v5" and checkpoint["script"] == "dqn_hadamax.py"
    assert "evaluation over 1 games at epsilon" in proc.stdout


# DQN on the Hadamard MLP (2 x 256), 40k agent steps from 4 envs. Rewards x 0.1 keep the Q-values near 10
# rather than 100; one gradient step per 2 agent steps, a hard target copy every 256 (128 gradient steps)
# and a learning rate annealed to 0, which settles the policy (without it DQN kept swinging between ~150
# and 500 here, seed after seed). Seeds 1 and 2: 482 and 476 (last 20 training games; at 30k: 480 and 336).
CARTPOLE_FLAGS = (
    "--env-id CartPole-v1 --num-envs 4 --total-timesteps 40000 --buffer-size 60000"
    " --learning-starts 1000 --train-frequency 2 --target-network-frequency 256"
    " --batch-size 64 --learning-rate 1e-3 --anneal-lr --exploration-fraction 0.16"
    " --end-e 0.01 --reward-scale 0.1 --seed 1 --no-cuda --num-eval-envs 4"
    " --eval-epsilon 0"
).split()  # greedy eval envs beside training


@pytest.mark.slow
def test_dqn_learns_cartpole(tmp_path):
    train, greedy = cartpole_returns("dqn_hadamax.py", CARTPOLE_FLAGS, tmp_path)
    print(
        f"DQN CartPole: mean of the last 20 training games {np.mean(train[-20:]):.1f}, "
        f"last 20 greedy games {np.mean(greedy[-20:]):.1f}"
    )
    # Seeds 2-5 on the Zen 2 of 12-22 (a seed learns differently on different CPUs): 312-476.
    assert np.mean(train[-20:]) >= 200  # random play: 22
