"""C51: the vectorised projection against a brute-force one, the network's head, bad input, Atari smoke
runs, and a CartPole learning run."""

import shutil

import numpy as np
import pytest
import torch

import c51_hadamax as c51
from conftest import cartpole_returns, read_run, run_script


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """Single-threaded torch in the runs (see tests/test_dqn.py)."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def brute_force_projection(next_pmfs, rewards, terminated, gamma, v_min, v_max):
    """Bellemare et al. (2017), Algorithm 1, one sample and one atom at a time in Python floats."""
    batch, n_atoms = next_pmfs.shape
    delta_z = (v_max - v_min) / (n_atoms - 1)
    support = [v_min + j * delta_z for j in range(n_atoms)]
    out = np.zeros((batch, n_atoms))
    for i in range(batch):
        for j in range(n_atoms):
            tz = min(max(rewards[i] + (0.0 if terminated[i] else gamma) * support[j], v_min), v_max)
            b = (tz - v_min) / delta_z
            lower, upper = int(np.floor(b)), int(np.ceil(b))
            if lower == upper:
                out[i, lower] += next_pmfs[i, j]
            else:
                out[i, lower] += next_pmfs[i, j] * (upper - b)
                out[i, upper] += next_pmfs[i, j] * (b - lower)
    return out


def project(next_pmfs, rewards, terminated, gamma, v_min, v_max):
    atoms = torch.linspace(v_min, v_max, next_pmfs.shape[1], dtype=torch.float64)
    return c51.project_distribution(
        torch.tensor(next_pmfs), torch.tensor(rewards, dtype=torch.float64), torch.tensor(terminated), gamma, atoms
    ).numpy()


def random_pmfs(rng, batch, n_atoms):
    logits = rng.normal(size=(batch, n_atoms)) * 2
    return np.exp(logits) / np.exp(logits).sum(1, keepdims=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projection_matches_brute_force(seed):
    """CleanRL's Atari support (51 atoms on [-10, 10]), rewards that push atoms past both ends."""
    rng = np.random.default_rng(seed)
    batch = 64
    pmfs = random_pmfs(rng, batch, 51)
    rewards = rng.normal(scale=4.0, size=batch)
    rewards[:4] = [25.0, -25.0, 10.0, -10.0]  # whole distributions clipped at v_max / v_min, and partly
    terminated = rng.random(batch) < 0.3
    got = project(pmfs, rewards, terminated, 0.99, -10.0, 10.0)
    np.testing.assert_allclose(got, brute_force_projection(pmfs, rewards, terminated, 0.99, -10.0, 10.0), atol=1e-12)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-12)  # no probability lost
    assert got[0, -1] == pytest.approx(1.0) and got[1, 0] == pytest.approx(1.0)


def test_projection_of_atoms_that_land_exactly_on_support_points():
    """A support spaced 1 apart, integer rewards and gamma 1: every b is an integer (l == u), the case
    where CleanRL's `u + (l == u) - b` puts the whole mass on l; gamma 0.5 mixes such atoms with half-way ones."""
    rng = np.random.default_rng(3)
    pmfs = random_pmfs(rng, 6, 9)  # atoms -4, -3, ..., 4
    rewards = np.array([0.0, 1.0, -2.0, 3.0, 9.0, 2.0])
    terminated = np.array([False, False, False, False, False, True])
    for gamma in (1.0, 0.5):
        got = project(pmfs, rewards, terminated, gamma, -4.0, 4.0)
        np.testing.assert_allclose(got, brute_force_projection(pmfs, rewards, terminated, gamma, -4.0, 4.0), atol=1e-12)
    got = project(pmfs, rewards, terminated, 1.0, -4.0, 4.0)
    np.testing.assert_allclose(got[0], pmfs[0], atol=1e-12)  # r = 0, gamma = 1: the identity
    np.testing.assert_allclose(
        got[1], np.r_[0.0, pmfs[1, :-2], pmfs[1, -2:].sum()], atol=1e-12
    )  # one atom up, the top clipped
    np.testing.assert_allclose(got[4, -1], 1.0)  # everything above v_max
    np.testing.assert_allclose(got[5], np.eye(9)[6], atol=1e-12)  # terminal: all mass on the reward, 2


def test_projection_in_float32_keeps_the_mass():
    rng = np.random.default_rng(4)
    pmfs = torch.tensor(random_pmfs(rng, 32, 51), dtype=torch.float32)
    rewards = torch.tensor(rng.choice([-1.0, 0.0, 1.0], 32), dtype=torch.float32)
    target = c51.project_distribution(
        pmfs, rewards, torch.zeros(32, dtype=torch.bool), 0.99, torch.linspace(-10, 10, 51)
    )
    assert target.dtype == torch.float32 and (target >= 0).all()
    torch.testing.assert_close(target.sum(1), torch.ones(32))


def test_the_head_gives_expected_values_as_q_values():
    torch.manual_seed(0)
    net = c51.QNetwork(c51.make_encoder((4,)), 3, n_atoms=11, v_min=-5, v_max=5)
    obs = torch.randn(7, 4)
    logits = net.logits(obs)
    assert logits.shape == (7, 3, 11)
    expected = (torch.softmax(logits, 2) * torch.linspace(-5, 5, 11)).sum(2)
    torch.testing.assert_close(net(obs), expected)


def test_defaults_are_cleanrl_atari_values():
    args = c51.Args()
    assert (args.learning_rate, args.adam_eps, args.n_atoms, args.v_min, args.v_max) == (
        2.5e-4,
        0.01 / 32,
        51,
        -10.0,
        10.0,
    )
    assert (
        args.target_network_frequency,
        args.buffer_size,
        args.batch_size,
        args.learning_starts,
        args.train_frequency,
    ) == (10_000, 1_000_000, 32, 80_000, 4)
    assert (args.gamma, args.start_e, args.end_e, args.exploration_fraction, args.total_timesteps) == (
        0.99,
        1.0,
        0.01,
        0.1,
        10_000_000,
    )


BAD_INPUT = [
    (["--checkpoint-every", "-1"], "--checkpoint-every must be 0 or more"),
    (["--representation-every", "0"], "--representation-every must be positive"),
    (["--n-atoms", "1"], "--n-atoms must be 2 or more"),
    (["--v-min", "10", "--v-max", "-10"], "--v-min 10.0 must be less than --v-max -10.0"),
    (["--learning-starts", "10", "--batch-size", "32"], "--learning-starts 10 is less than --batch-size 32"),
    (["--num-envs", "-1"], "--num-envs must be positive"),
    (["--buffer-size", "0"], "--buffer-size must be positive"),
    (["--env-id", "Breakot-v5"], "Breakout-v5"),
    (["--env-id", "Pendulum-v1"], "Discrete"),
    (["--buffer-size", str(10**10)], "lower --buffer-size"),
]


def test_help_documents_cleanrls_flags(tmp_path):
    proc = run_script("c51_hadamax.py", "--help", cwd=tmp_path, timeout=120)
    for field in c51.Args.__dataclass_fields__:
        assert f"--{field.replace('_', '-')}" in proc.stdout
    for flag in ["--n-atoms", "--v-min", "--v-max", "--target-network-frequency", "--buffer-size", "--learning-starts"]:
        assert flag in proc.stdout


TRAIN_TAGS = {"charts/SPS", "charts/epsilon", "losses/loss", "losses/q_values"}
TINY_ATARI = (
    "--no-cuda --num-envs 2 --num-eval-envs 1 --total-timesteps 64 --learning-starts"
    " 32 --buffer-size 1000 --batch-size 4 --target-network-frequency 16"
).split()


def test_atari_smoke_run_logs_the_tags(tmp_path):
    """NameThisGame (6 actions): Hadamax with a 6 x 51 head."""
    proc = run_script("c51_hadamax.py", "--env-id", "NameThisGame-v5", *TINY_ATARI, cwd=tmp_path)
    assert f"{4_126_150 - 6 * 513 + 6 * 51 * 513:,} parameters" in proc.stdout
    assert "64 agent steps, 8 gradient steps, 2 target updates" in proc.stdout
    run_dir, scalars = read_run(tmp_path)
    assert run_dir.name.startswith("NameThisGame-v5__c51_hadamax__1__")
    assert TRAIN_TAGS <= set(scalars)
    assert scalars["charts/SPS"][-1][0] == 64


@pytest.mark.slow
def test_script_runs_alone_in_an_empty_folder(tmp_path):
    shutil.copy(c51.__file__, tmp_path / "c51_hadamax.py")
    proc = run_script(
        "c51_hadamax.py", "--env-id", "Pong-v5", *TINY_ATARI, "--save-model", "--eval-episodes", "1", cwd=tmp_path
    )
    run_dir, scalars = read_run(tmp_path)
    assert TRAIN_TAGS <= set(scalars) and "eval/final_episodic_return" in scalars
    assert (run_dir / "c51_hadamax.pt").exists() and (run_dir / "eval.json").exists()
    checkpoint = torch.load(run_dir / "c51_hadamax.pt", weights_only=False)
    assert checkpoint["args"]["n_atoms"] == 51 and checkpoint["script"] == "c51_hadamax.py"
    assert "evaluation over 1 games at epsilon" in proc.stdout


# The DQN test's setting (tests/test_dqn.py) with the support on [0, 100], the discounted returns of
# CartPole's +1 rewards, instead of a reward scale. Seeds 1 and 2: 500 and 250 (last 20 training games; at 60k
# 499 and 473, at 30k 218 and 175).
CARTPOLE_FLAGS = (
    "--env-id CartPole-v1 --num-envs 4 --total-timesteps 40000 --buffer-size 60000"
    " --learning-starts 1000 --train-frequency 2 --target-network-frequency 256"
    " --batch-size 64 --learning-rate 1e-3 --anneal-lr --exploration-fraction 0.16"
    " --end-e 0.01 --v-min 0 --v-max 100 --seed 1 --no-cuda --num-eval-envs 4"
    " --eval-epsilon 0"
).split()  # greedy eval envs beside training


@pytest.mark.slow
def test_c51_learns_cartpole(tmp_path):
    train, greedy = cartpole_returns("c51_hadamax.py", CARTPOLE_FLAGS, tmp_path)
    print(
        f"C51 CartPole: mean of the last 20 training games {np.mean(train[-20:]):.1f}, "
        f"last 20 greedy games {np.mean(greedy[-20:]):.1f}"
    )
    # Seeds 2-5 on the Zen 2 of 12-22 (a seed learns differently on different CPUs): 250-500.
    assert np.mean(train[-20:]) >= 200  # random play: 22
