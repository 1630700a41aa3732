"""Atari learning runs on the CPU (python -m pytest -m long -n 0): the Atari runs of docs/results.md, as tests.

Each test is the command of one run of docs/results.md's Atari table, with the scripts' defaults (the
paper's settings) except the budget, and asserts that it learned: thresholds sit below the scores that
run measured on this project's 2-core machine, with the margins written beside them. Their times are
this machine's (one run at a time); set ATARI_RUNS_DIR to keep the runs, e.g. for
`tools/atari_report.py ATARI_RUNS_DIR --raw --out report/`.
"""

import os
import pathlib

import numpy as np
import pytest

from conftest import read_run, run_script

pytestmark = pytest.mark.long


def atari_run(request, tmp_path, script: str, flags: list[str], hours: float) -> dict[str, list[float]]:
    """Trains script with flags (in ATARI_RUNS_DIR/<test name> when it is set); its whole-game returns by tag."""
    cwd = pathlib.Path(os.environ["ATARI_RUNS_DIR"]) / request.node.name if "ATARI_RUNS_DIR" in os.environ else tmp_path
    cwd.mkdir(parents=True, exist_ok=True)
    if (cwd / "runs").exists():
        raise AssertionError(f"{cwd}/runs exists: give each session its own ATARI_RUNS_DIR")
    run_script(script, *flags, "--seed", "1", "--save-model", cwd=cwd, timeout=hours * 3600)
    _, scalars = read_run(cwd)
    returns = {tag: [v for _, v in points] for tag, points in scalars.items() if tag.endswith("episodic_return")}
    print(
        f"{script} {' '.join(flags)}: "
        + ", ".join(
            f"{tag} {np.mean(v[-100:]):.1f} over the last {min(len(v), 100)}" for tag, v in sorted(returns.items())
        )
    )
    return returns


def test_nature_pqn_learns_breakout_in_500k_steps(request, tmp_path):
    """About 9 minutes. This is a learning check, not a relaunch check: the trained network presses FIRE by
    itself (its greedy games score the same 9.9 with the relaunch switched off), so the relaunch is
    guarded by tests/test_envs.py. A λ-return without its done mask fails it (3.2 and 4.5); one that
    bootstraps from q_max[t] instead of q_max[t + 1] passes (9.9 and 11.1) and is left to test_pqn.py."""
    returns = atari_run(
        request,
        tmp_path,
        "pqn_hadamax.py",
        ("--env-id Breakout-v5 --encoder nature --precision bf16 --total-timesteps 500000 --exp-name pqn_500k").split(),
        hours=1,
    )
    # measured (seed 1): 6.4 over the last 100 training games, 9.9 over the 10 greedy games of the final
    # evaluation; random play scores 1.7
    assert np.mean(returns["charts/episodic_return"][-100:]) >= 4
    assert np.mean(returns["eval/final_episodic_return"]) >= 5


def test_nature_pqn_learns_pong_in_2m_steps(request, tmp_path):
    """About 31 minutes. Pong's scores run from -21 to 21, so the thresholds sit half-way between random
    play and the measured scores rather than at half the scores. The q_max[t] λ-return bug passes it too
    (12.8 and 9.3, taking off about 450k steps later)."""
    returns = atari_run(
        request,
        tmp_path,
        "pqn_hadamax.py",
        ("--env-id Pong-v5 --encoder nature --precision bf16 --total-timesteps 2000000 --exp-name pqn_2M").split(),
        hours=2,
    )
    # measured (seed 1): 14.8 over the last 100 training games, 18.8 over the 10 greedy games of the final
    # evaluation; random play scores -20.7, and the run stayed below -19 until about 950k steps
    assert np.mean(returns["charts/episodic_return"][-100:]) >= -3
    assert np.mean(returns["eval/final_episodic_return"]) >= 0


def test_hadamax_pqn_learns_breakout_in_500k_steps(request, tmp_path):
    """About 80 minutes: the Nature test's run with the Hadamax encoder."""
    returns = atari_run(
        request,
        tmp_path,
        "pqn_hadamax.py",
        ["--env-id", "Breakout-v5", "--precision", "bf16", "--total-timesteps", "500000", "--exp-name", "pqn_500k"],
        hours=3,
    )
    # measured (seed 1): 51.1 and 71.2, where the Nature CNN made 6.4 and 9.9; the thresholds sit far above
    # the latter, so an encoder that learns no better than the Nature CNN here fails
    assert np.mean(returns["charts/episodic_return"][-100:]) >= 25
    assert np.mean(returns["eval/final_episodic_return"]) >= 35


def test_nature_dqn_learns_breakout_in_300k_steps(request, tmp_path):
    """About 36 minutes (the run in docs/results.md took 43 with its replay checkpoints). CleanRL's DQN and network;
    learning starts at 20,000 steps instead of 80,000, and epsilon reaches 0.01 at 60,000 steps (20% of
    the run) instead of 10% of 10M."""
    returns = atari_run(
        request,
        tmp_path,
        "dqn_hadamax.py",
        (
            "--env-id Breakout-v5 --encoder nature --total-timesteps 300000 --learning-starts"
            " 20000 --exploration-fraction 0.2 --exp-name dqn_300k"
        ).split(),
        hours=2,
    )
    # measured (seed 1): 20.0 over the last 100 training games, 26.2 over the 10 games of the final
    # evaluation (epsilon 0.01); random play scores 1.7
    assert np.mean(returns["charts/episodic_return"][-100:]) >= 10
    assert np.mean(returns["eval/final_episodic_return"]) >= 13


def test_nature_c51_learns_breakout_in_100k_steps_with_dqns_target_period_and_optimizer(request, tmp_path):
    """About 35 minutes. CleanRL's C51 and network with DQN's target period (1,000 steps) and optimizer (1e-4,
    Adam epsilon 1e-8): with CleanRL's own C51 settings (10,000 steps, 2.5e-4, 0.01/32) the same run plays as
    random play does at 100k steps (1.7) and still at 200k (2.1), so only these settings give a threshold that
    tells a learning C51 from a broken one at this budget (docs/results.md, the DQN family at 200k)."""
    returns = atari_run(
        request,
        tmp_path,
        "c51_hadamax.py",
        (
            "--env-id Breakout-v5 --encoder nature --total-timesteps 100000 --learning-starts 20000"
            " --exploration-fraction 0.6 --target-network-frequency 1000 --learning-rate 1e-4 --adam-eps 1e-8"
            " --exp-name c51_100k_target1000_dqn_adam"
        ).split(),
        hours=2,
    )
    # measured (seed 1): 3.59 over the last 100 training games (DQN 3.9 at the same step); random play scores
    # 1.7 and the run with C51's own settings 1.68, so the threshold sits between them
    assert np.mean(returns["charts/episodic_return"][-100:]) >= 2.5


def test_nature_rainbow_learns_breakout_in_100k_steps_with_dqns_target_period_and_optimizer(request, tmp_path):
    """About 70 minutes. CleanRL's Rainbow and network with DQN's target period (1,000 steps) and optimizer (1e-4,
    Adam epsilon 1e-8): with CleanRL's own Rainbow settings (8,000 steps, 6.25e-5, 1.5e-4) the same run plays as
    random play does to about step 130k (1.97 at 100k) and learns only late (5.5 at 200k, a 3-hour run here), so
    these settings give a threshold that tells a learning Rainbow from a broken one in a third of the time
    (docs/results.md, the DQN family at 200k)."""
    returns = atari_run(
        request,
        tmp_path,
        "rainbow_hadamax.py",
        (
            "--env-id Breakout-v5 --encoder nature --total-timesteps 100000 --learning-starts 20000"
            " --target-network-frequency 1000 --learning-rate 1e-4 --adam-eps 1e-8"
            " --exp-name rainbow_100k_target1000_dqn_adam"
        ).split(),
        hours=3,
    )
    # measured (seed 1): 5.56 over the last 100 training games (DQN 3.88 at the same step); the run with
    # Rainbow's own settings scored 1.97 there and random play scores 1.7, so the threshold sits between them
    assert np.mean(returns["charts/episodic_return"][-100:]) >= 3
