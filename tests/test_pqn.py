"""PQN: λ-returns against references written from SPEC 2, bad input, Atari smoke runs, and a learning run."""

import shutil

import numpy as np
import pytest
import torch

import pqn_hadamax as pqn
from conftest import cartpole_returns, read_run, run_script


def brute_force_lambda_returns(rewards, dones, q_max, last_q_max, gamma, lam):
    """SPEC 2, one env and one step at a time, in plain Python floats."""
    T, N = rewards.shape
    out = np.zeros((T, N))
    for n in range(N):
        G = rewards[T - 1, n] + gamma * (1 - dones[T - 1, n]) * last_q_max[n]
        out[T - 1, n] = G
        for t in range(T - 2, -1, -1):
            G = rewards[t, n] + gamma * (1 - dones[t, n]) * ((1 - lam) * q_max[t + 1, n] + lam * G)
            out[t, n] = G
    return out


def mixture_of_n_step_returns(rewards, q_max, last_q_max, gamma, lam):
    """Without dones the λ-return is the λ-weighted mixture of n-step returns (the last one takes the tail weight)."""
    T = len(rewards)
    values = np.append(q_max, last_q_max)  # values[k] = max_a Q(o_k)
    out = np.zeros(T)
    for t in range(T):
        horizon = T - t
        n_step = [
            sum(gamma**i * rewards[t + i] for i in range(n)) + gamma**n * values[t + n] for n in range(1, horizon + 1)
        ]
        weights = [(1 - lam) * lam ** (n - 1) for n in range(1, horizon)] + [lam ** (horizon - 1)]
        out[t] = np.dot(weights, n_step)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lambda_returns_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    T, N = 16, 7
    rewards = rng.normal(size=(T, N))
    dones = (rng.random((T, N)) < 0.2).astype(float)
    dones[0, :3] = 1.0  # a done at the first step
    dones[-1, 2:5] = 1.0  # and at the last one
    q_max, last_q_max = rng.normal(size=(T, N)), rng.normal(size=N)
    got = pqn.lambda_returns(*(torch.tensor(a) for a in (rewards, dones, q_max, last_q_max)), 0.99, 0.65)
    np.testing.assert_allclose(
        got.numpy(), brute_force_lambda_returns(rewards, dones, q_max, last_q_max, 0.99, 0.65), atol=1e-10
    )


def test_lambda_returns_without_dones_are_mixtures_of_n_step_returns():
    rng = np.random.default_rng(3)
    T = 9
    rewards, q_max, last_q_max = rng.normal(size=T), rng.normal(size=T), rng.normal()
    got = pqn.lambda_returns(
        torch.tensor(rewards)[:, None],
        torch.zeros(T, 1, dtype=torch.float64),
        torch.tensor(q_max)[:, None],
        torch.tensor([last_q_max], dtype=torch.float64),
        0.9,
        0.7,
    )
    np.testing.assert_allclose(
        got[:, 0].numpy(), mixture_of_n_step_returns(rewards, q_max, last_q_max, 0.9, 0.7), atol=1e-10
    )


def test_lambda_returns_seed_the_recursion_with_the_next_observation():
    """The public bug: starting from max Q(o_{T-1}) instead of max Q(o_T)."""
    T = 4
    rewards, dones = torch.zeros(T, 1), torch.zeros(T, 1)
    q_max, last_q_max = torch.zeros(T, 1), torch.ones(1)
    got = pqn.lambda_returns(rewards, dones, q_max, last_q_max, 0.5, 1.0)
    torch.testing.assert_close(got[:, 0], torch.tensor([0.0625, 0.125, 0.25, 0.5]))
    # λ = 0 is one-step Q-learning; a done cuts the bootstrap.
    dones[1] = 1.0
    q_max = torch.arange(1.0, T + 1)[:, None]
    got = pqn.lambda_returns(rewards + 1, dones, q_max, last_q_max, 0.5, 0.0)
    torch.testing.assert_close(got[:, 0], torch.tensor([1 + 0.5 * 2, 1.0, 1 + 0.5 * 4, 1 + 0.5 * 1]))


BAD_INPUT = [
    (["--env-id", "Pongg-v5"], "Pong-v5"),
    (["--env-id", "CartPol-v1"], "CartPole-v1"),
    (["--env-id", "Pendulum-v1"], "Discrete"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--num-steps", "-3"], "--num-steps must be positive"),
    (["--num-envs", "10", "--num-steps", "10", "--num-minibatches", "3"], "does not divide"),
    (["--total-timesteps", "100"], "less than one rollout"),
]


def test_help_documents_every_flag(tmp_path):
    proc = run_script("pqn_hadamax.py", "--help", cwd=tmp_path, timeout=120)
    for field in pqn.Args.__dataclass_fields__:
        assert f"--{field.replace('_', '-')}" in proc.stdout
    for flag in (
        "--env-id --seed --total-timesteps --num-envs --num-steps --num-minibatches"
        " --update-epochs --learning-rate --anneal-lr --gamma --q-lambda --start-e"
        " --end-e --exploration-fraction --max-grad-norm --cuda --torch-deterministic"
        " --track --wandb-project-name --capture-video --save-model --encoder"
    ).split():
        assert flag in proc.stdout


TRAIN_TAGS = {"charts/SPS", "charts/epsilon", "losses/td_loss", "losses/q_values"}


def test_atari_smoke_run_logs_the_tags(tmp_path):
    """Hadamax on Atari with tiny sizes: the whole loop runs and logs; the parameter count is printed."""
    proc = run_script(
        "pqn_hadamax.py",
        "--env-id",
        "ALE/Breakout-v5",
        "--no-cuda",
        "--num-envs",
        "4",
        "--num-eval-envs",
        "1",
        "--num-steps",
        "8",
        "--num-minibatches",
        "4",
        "--total-timesteps",
        "64",
        cwd=tmp_path,
    )
    assert "4,125,124 parameters" in proc.stdout
    run_dir, scalars = read_run(tmp_path)
    assert run_dir.name.startswith("Breakout-v5__pqn_hadamax__1__")
    assert TRAIN_TAGS <= set(scalars)
    assert scalars["charts/SPS"][-1][0] == 64


def test_atari_games_end_and_are_logged_as_whole_games(tmp_path):
    """Nature encoder (cheap), pure exploration on Breakout: games end and their unclipped scores are logged."""
    run_script(
        "pqn_hadamax.py",
        "--env-id",
        "Breakout-v5",
        "--encoder",
        "nature",
        "--no-cuda",
        "--num-envs",
        "4",
        "--num-eval-envs",
        "0",
        "--num-steps",
        "32",
        "--num-minibatches",
        "4",
        "--update-epochs",
        "1",
        "--start-e",
        "1",
        "--end-e",
        "1",
        "--total-timesteps",
        "2048",
        cwd=tmp_path,
    )
    _, scalars = read_run(tmp_path)
    returns = [v for _, v in scalars["charts/episodic_return"]]
    lengths = [v for _, v in scalars["charts/episodic_length"]]
    assert len(returns) >= 2
    # Whole games of 5 lives last well over 100 agent steps; a single life rarely does.
    assert min(lengths) > 100 and all(float(r).is_integer() for r in returns)


@pytest.mark.slow
def test_script_runs_alone_in_an_empty_folder(tmp_path):
    shutil.copy(pqn.__file__, tmp_path / "pqn_hadamax.py")
    proc = run_script(
        "pqn_hadamax.py",
        "--env-id",
        "Pong-v5",
        "--no-cuda",
        "--num-envs",
        "2",
        "--num-eval-envs",
        "1",
        "--num-steps",
        "8",
        "--num-minibatches",
        "2",
        "--total-timesteps",
        "32",
        "--save-model",
        "--eval-episodes",
        "1",
        cwd=tmp_path,
    )
    run_dir, scalars = read_run(tmp_path)
    assert TRAIN_TAGS <= set(scalars) and "eval/final_episodic_return" in scalars
    assert (run_dir / "pqn_hadamax.pt").exists() and (run_dir / "eval.json").exists()
    checkpoint = torch.load(run_dir / "pqn_hadamax.pt", weights_only=False)
    assert checkpoint["args"]["env_id"] == "Pong-v5"
    assert "evaluation over 1 games at epsilon" in proc.stdout


# The published PQN CartPole setting (SPEC 2) on the Hadamard MLP.
CARTPOLE_FLAGS = (
    "--env-id CartPole-v1 --num-envs 32 --num-steps 64 --update-epochs 4"
    " --num-minibatches 16 --learning-rate 1e-4 --q-lambda 0.95 --end-e 0.2"
    " --exploration-fraction 0.2 --total-timesteps 300000 --seed 1 --no-cuda"
).split()


@pytest.mark.slow
def test_pqn_learns_cartpole(tmp_path):
    train, greedy = cartpole_returns("pqn_hadamax.py", CARTPOLE_FLAGS, tmp_path)
    print(
        f"PQN CartPole: mean of the last 50 training games {np.mean(train[-50:]):.1f}, "
        f"last 10 greedy games {np.mean(greedy[-10:]):.1f}"
    )
    # Seeds 1-4 on the Zen 2 of 12-22 (a seed learns differently on different CPUs): 424-494, greedy 500 each.
    assert np.mean(train[-50:]) >= 300  # with epsilon 0.2 still exploring
    assert np.mean(greedy[-10:]) >= 300


def test_greedy_eval_envs_of_an_untrained_network_do_not_stall_in_breakout():
    """Greedy play relies on the relaunch after a lost life: an untrained Hadamax network rarely picks FIRE,
    and before the relaunch its eval games sat at the 27,000-step cap. With it every game ends in a few
    hundred steps (measured: 146-266 over 20 games)."""
    torch.manual_seed(1)
    envs = pqn.VecEnv("Breakout-v5", 8, seed=10_001, life_loss=False, relaunch=pqn.RELAUNCH)
    net = pqn.QNetwork(pqn.make_encoder(envs.single_observation_space.shape), envs.num_actions)
    obs, lengths = envs.reset(), {}
    for _ in range(2_000):
        with torch.inference_mode():  # fp32: bf16 is emulated, 50x slower, on a CPU without bf16 instructions
            actions = net(torch.as_tensor(obs)).argmax(1).numpy()
        obs, _, _, _, _, (ended, _, game_lengths), _ = envs.step(actions)
        lengths.update((int(i), int(n)) for i, n in zip(ended, game_lengths) if i not in lengths)
        if len(lengths) == 8:
            break
    envs.close()
    assert len(lengths) == 8 and max(lengths.values()) < 2_000, lengths


def test_eval_envs_act_at_eval_epsilon_and_training_envs_at_epsilon():
    torch.manual_seed(0)
    net = pqn.QNetwork(pqn.make_encoder((4,)), 3)
    obs = torch.zeros(2_000, 4)  # one observation, so the greedy action is the same everywhere
    greedy = net(obs[:1]).argmax(1).item()
    actions, q_max = pqn.act(net, obs, epsilon=0.0, eval_epsilon=1.0, num_train=1_000, num_actions=3, bf16=False)
    assert (actions[:1_000] == greedy).all() and q_max.shape == (1_000,)
    assert 0.25 < (actions[1_000:] == greedy).float().mean() < 0.42  # random: 1/3 of them hit the greedy one
    actions, _ = pqn.act(net, obs, epsilon=1.0, eval_epsilon=0.0, num_train=1_000, num_actions=3, bf16=False)
    assert (actions[1_000:] == greedy).all() and 0.25 < (actions[:1_000] == greedy).float().mean() < 0.42
