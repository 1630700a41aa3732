"""The speed switches of pqn_hadamax.py: the default fast path keeps the math, and the opt-in ones
(--precision bf16, --compile) still learn CartPole to the thresholds of tests/test_pqn.py."""

import numpy as np
import pytest
import torch
import torch.nn as nn

import pqn_hadamax as pqn
from conftest import cartpole_returns
from test_pqn import CARTPOLE_FLAGS


def small_q_network(seed=0, obs_dim=4, num_actions=3):
    torch.manual_seed(seed)
    return pqn.QNetwork(pqn.make_encoder((obs_dim,), "hadamax"), num_actions)


def test_foreach_radam_and_clipping_match_the_per_tensor_loop():
    """make_optimizer's multi-tensor RAdam is the same update as the default loop (up to rounding)."""
    nets = [small_q_network(), small_q_network()]
    optimizers = [pqn.make_optimizer(nets[0], 1e-3), torch.optim.RAdam(nets[1].parameters(), lr=1e-3)]
    rng = torch.Generator().manual_seed(1)
    for _ in range(30):
        obs, returns = torch.randn(64, 4, generator=rng), torch.randn(64, generator=rng)
        actions = torch.randint(0, 3, (64,), generator=rng)
        pqn.train_step(nets[0], optimizers[0], obs, actions, returns, 0.5, bf16=False)
        # The loop the script ran before: per-tensor RAdam and clipping.
        q = nets[1](obs).gather(1, actions[:, None]).squeeze(1)
        loss = 0.5 * nn.functional.mse_loss(q, returns)
        optimizers[1].zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(nets[1].parameters(), 0.5, foreach=False)
        optimizers[1].step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_act_is_epsilon_greedy_for_training_envs_and_greedy_for_eval_envs():
    net = small_q_network()
    obs = torch.randn(40, 4)
    with torch.no_grad():
        q = net(obs)
    actions, q_max = pqn.act(net, obs, 0.0, 0.0, 32, 3, bf16=False)
    assert torch.equal(actions, q.argmax(1)) and torch.allclose(q_max, q.max(1).values[:32])
    assert torch.allclose(pqn.max_q(net, obs, bf16=False), q.max(1).values)
    torch.manual_seed(0)
    actions, _ = pqn.act(net, obs, 1.0, 0.0, 32, 3, bf16=False)
    assert torch.equal(actions[32:], q.argmax(1)[32:])  # eval envs at eval epsilon 0 never explore
    assert (actions[:32] != q.argmax(1)[:32]).any()


def test_compiled_acting_matches_eager_and_training_follows_acting():
    """The compiled acting network equals the eager one; trained after acting (the script's order), it acts
    with the new weights. The GPU's case, one compiled network for both, is run here too: acting no longer
    runs under inference_mode, which breaks training with CUDA graphs (pytorch/pytorch#135892)."""
    net = small_q_network()
    acting, training, note = pqn.compile_networks(net, torch.device("cpu"))
    assert note == "--compile: acting compiled"  # no Hadamax block to fuse in the MLP
    assert training is net  # on the CPU only acting is compiled
    obs = torch.randn(40, 4)
    compiled, eager = pqn.max_q(acting, obs, bf16=False), pqn.max_q(net, obs, bf16=False)
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)
    _, q_max = pqn.act(acting, obs, 0.0, 0.0, 32, 3, bf16=False)
    assert not q_max.is_inference()  # what the CUDA graphs would hold
    optimizer = pqn.make_optimizer(net, 1e-2)
    for network in (training, acting):  # the CPU's pair, then the GPU's: the compiled acting network trains
        before = pqn.max_q(acting, obs, bf16=False)
        pqn.train_step(
            network, optimizer, obs, torch.zeros(40, dtype=torch.long), torch.full((40,), 5.0), 10.0, bf16=False
        )
        after = pqn.max_q(acting, obs, bf16=False)
        torch.testing.assert_close(after, pqn.max_q(net, obs, bf16=False), rtol=1e-5, atol=1e-5)
        assert not torch.allclose(before, after)


def learns_cartpole(tmp_path, *flags):
    train, greedy = cartpole_returns("pqn_hadamax.py", CARTPOLE_FLAGS + list(flags), tmp_path, timeout=1800)
    print(
        f"PQN CartPole {' '.join(flags)}: mean of the last 50 training games {np.mean(train[-50:]):.1f}, "
        f"last 10 greedy games {np.mean(greedy[-10:]):.1f}"
    )
    assert np.mean(train[-50:]) >= 300  # the thresholds of tests/test_pqn.py::test_pqn_learns_cartpole
    assert np.mean(greedy[-10:]) >= 300


@pytest.mark.long
def test_pqn_learns_cartpole_in_bf16(tmp_path):
    learns_cartpole(tmp_path, "--precision", "bf16")


@pytest.mark.long
def test_pqn_learns_cartpole_compiled(tmp_path):
    learns_cartpole(tmp_path, "--compile")


def test_benchmark_rows_and_table():
    """benchmarks/speed.py: rows parse, and a script that is not there gets a 'not present' line."""
    import importlib.util

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("speed", ROOT / "benchmarks" / "speed.py")
    speed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(speed)
    row = speed.parse_row("pqn:hadamax:bf16+compile")
    assert (row["module"], row["encoder"], row["precision"], row["compile"]) == ("pqn_hadamax", "hadamax", "bf16", True)
    meta = dict(
        machine="test machine",
        peak={"fp32": 100.0, "bf16": 500.0},
        load_start="1",
        load_end="1",
        mode="quick",
        env_id="Breakout-v5",
        date="today",
    )
    measured = dict(
        row,
        switches="bf16+compile",
        env_sps=3000.0,
        learner_sps=100.0,
        bound_sps=96.8,
        e2e_sps=90.0,
        e2e_steady_sps=99.0,
        efficiency=0.93,
        flops_per_step=2.2e9,
        gflops=198.0,
        peak_share=0.4,
        peak_rss_mb=1500.0,
    )
    missing = dict(speed.parse_row("dqn:nature:fp32"), switches="fp32", status="not present")
    table = speed.markdown(meta, [measured, missing])
    assert (
        "| pqn_hadamax.py | hadamax | bf16+compile | 3,000 | 100 | 97 | 90 | 99 | 93% | 2.200 | 198.0 | 40% | 1,500 |"
    ) in table
    assert "| dqn_hadamax.py | nature | fp32 | not present |" in table
    assert "test machine" in table


# --------------------------------------------------------------------------------------------------
# The DQN family: --compile compiles the no-grad passes on the CPU; compiled passes equal eager ones,
# and with either opt-in switch each script still learns CartPole (long runs: python -m pytest -m long).
# --------------------------------------------------------------------------------------------------
import c51_hadamax as c51  # noqa: E402
import dqn_hadamax as dqn  # noqa: E402
import rainbow_hadamax as rainbow  # noqa: E402
import test_c51  # noqa: E402
import test_dqn  # noqa: E402
import test_rainbow  # noqa: E402


def replay_agent_networks(module):
    torch.manual_seed(0)
    if module is rainbow:
        args = rainbow.Args(env_id="CartPole-v1", v_min=0, v_max=100)
        return [rainbow.make_network((4,), 2, args) for _ in range(2)]
    return [module.QNetwork(module.make_encoder((4,), "hadamax"), 2) for _ in range(2)]


@pytest.mark.parametrize("module", [dqn, c51, rainbow], ids=["dqn", "c51", "rainbow"])
def test_dqn_family_compiled_passes_match_eager(module):
    online, target = replay_agent_networks(module)
    *passes, note = module.compile_networks(online, target, torch.device("cpu"))
    assert note == "--compile: no-grad passes compiled"
    eager = {
        dqn: lambda: (online, online, target),
        c51: lambda: (online, online.logits, target.logits),
        rainbow: lambda: (online.act, online, target, online.q_values),
    }[module]()
    assert passes[1] == eager[1]  # on the CPU training stays eager (bound methods compare equal)
    if module is rainbow:
        online.reset_noise()
        target.reset_noise()
    for batch in (5, 3, 32):  # acting batches vary with the number of exploiting envs
        obs = torch.randn(batch, 4)
        with torch.no_grad():
            if module is rainbow:
                torch.testing.assert_close(passes[0](obs, 2), eager[0](obs, 2), rtol=1e-5, atol=1e-5)
                torch.testing.assert_close(passes[3](obs), eager[3](obs), rtol=1e-5, atol=1e-5)
            else:
                torch.testing.assert_close(passes[0](obs), eager[0](obs), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(passes[2](obs), eager[2](obs), rtol=1e-5, atol=1e-5)


REPLAY_CARTPOLE = {
    "dqn_hadamax.py": (test_dqn.CARTPOLE_FLAGS, 20),
    "c51_hadamax.py": (test_c51.CARTPOLE_FLAGS, 20),
    "rainbow_hadamax.py": (test_rainbow.CARTPOLE_FLAGS, 10),
}


@pytest.mark.long
@pytest.mark.parametrize("switch", [("--precision", "bf16"), ("--compile",)], ids=["bf16", "compile"])
@pytest.mark.parametrize("script", list(REPLAY_CARTPOLE))
def test_dqn_family_learns_cartpole_with_the_opt_in_switches(tmp_path, script, switch):
    """The thresholds of each script's own CartPole learning test, with the switch on."""
    flags, greedy_games = REPLAY_CARTPOLE[script]
    train, greedy = cartpole_returns(script, flags + list(switch), tmp_path, timeout=1800)
    print(
        f"{script} CartPole {' '.join(switch)}: mean of the last 20 training games {np.mean(train[-20:]):.1f}, "
        f"last {greedy_games} greedy games {np.mean(greedy[-greedy_games:]):.1f}"
    )
    assert np.mean(train[-20:]) >= 300


@pytest.mark.parametrize("module", [dqn, c51, rainbow], ids=["dqn", "c51", "rainbow"])
def test_dqn_family_fused_adam_matches_the_per_tensor_loop(module):
    """make_optimizer's fused Adam is the same update as the default loop (up to rounding)."""
    nets = replay_agent_networks(module)
    nets[1].load_state_dict(nets[0].state_dict())
    optimizers = [
        module.make_optimizer(nets[0], 1e-3, 0.01 / 32),
        torch.optim.Adam(nets[1].parameters(), lr=1e-3, eps=0.01 / 32, foreach=False),
    ]
    rng = torch.Generator().manual_seed(1)
    for _ in range(30):
        obs = torch.randn(64, 4, generator=rng)
        for net, optimizer in zip(nets, optimizers):
            out = net.q_values(obs) if module is rainbow else net(obs)
            optimizer.zero_grad(set_to_none=True)
            out.square().mean().backward()
            optimizer.step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
