"""The defects a review of the scripts found (issue 42), each held by a test that failed before its fix."""

import json
import subprocess
import sys
import textwrap
from dataclasses import asdict

import numpy as np
import pytest
import torch

import c51_hadamax as c51
import dqn_hadamax as dqn
import pqn_hadamax as pqn
import rainbow_hadamax as rainbow
from conftest import ROOT, run_script

MODULES = {"pqn_hadamax.py": pqn, "dqn_hadamax.py": dqn, "c51_hadamax.py": c51, "rainbow_hadamax.py": rainbow}


def fuse_eagerly(module, network):
    """fuse_hadamax_blocks with the kernels left eager (the same functions, no compilation to wait for)."""
    swapped = 0
    for parent in list(network.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, module.HadamaxBlock) and child.pool and child.pool == child.pool_stride:
                kernels = (module.hadamax_pool_forward, module.hadamax_pool_backward)
                setattr(parent, name, module.FusedHadamaxBlock(child, kernels))
                swapped += 1
    return swapped


def test_representation_metrics_measure_every_block_of_a_fused_encoder():
    """With --compile on the CPU the first two blocks are FusedHadamaxBlocks: the metrics still hook all three
    (they hooked block 3 alone, logged as srank_layer1), and give the reference encoder's values."""
    torch.manual_seed(0)
    encoder = pqn.make_encoder((4, 84, 84))
    obs = torch.randint(0, 256, (24, 4, 84, 84), dtype=torch.uint8)
    reference = pqn.representation_metrics(encoder, obs)
    assert fuse_eagerly(pqn, encoder) == 2
    fused = pqn.representation_metrics(encoder, obs)
    assert [k for k in fused if "layer" in k] == [f"representation/srank_layer{i}" for i in (1, 2, 3)]
    assert fused == reference


@pytest.mark.parametrize("script", sorted(MODULES))
def test_eval_model_of_a_compiled_run_plays_the_fused_network(tmp_path, monkeypatch, script):
    """A run trained with --compile on the CPU played its final evaluation on fused blocks; --eval-model of its
    file plays the same network (it played the reference one, whose bf16 rounding differs), and says so."""
    module = MODULES[script]
    monkeypatch.chdir(tmp_path)
    args = module.Args(env_id="Breakout-v5", compile=True, eval_model="model.pt", cuda=False)
    probe = module.VecEnv(args.env_id, 1, 1)
    network = module.make_network(probe.single_observation_space.shape, probe.num_actions, args)
    probe.close()
    played, built = [], []
    real_make = module.make_network
    monkeypatch.setattr(module, "make_network", lambda *a: built.append(real_make(*a)) or built[-1])
    monkeypatch.setattr(module, "final_evaluation", lambda q_values, *a, **k: played.append(q_values))
    module.evaluate_saved_model(args, {"model": network.state_dict()}, torch.device("cpu"), "fp32")
    (evaluated,) = built
    assert len(played) == 1
    kinds = [type(m).__name__ for m in evaluated.modules() if "HadamaxBlock" in type(m).__name__]
    assert kinds == ["FusedHadamaxBlock", "FusedHadamaxBlock", "HadamaxBlock"], kinds
    without = module.Args(env_id="Breakout-v5", eval_model="model.pt", cuda=False)
    built.clear()
    module.evaluate_saved_model(without, {"model": network.state_dict()}, torch.device("cpu"), "fp32")
    assert not any(type(m).__name__ == "FusedHadamaxBlock" for m in built[0].modules())


def test_eval_model_refuses_compile_with_its_reason(tmp_path):
    """--compile belongs to the file (it decides which network the evaluation plays); the refusal says so instead
    of calling it part of the network."""
    path = tmp_path / "m.pt"
    run = dqn.Args(env_id="CartPole-v1", compile=False)
    torch.save({"model": {}, "args": asdict(run), "num_actions": 2, "script": "dqn_hadamax.py"}, path)
    argv = ["--eval-model", str(path), "--compile"]
    with pytest.raises(SystemExit, match=r"plays its network as its run's final evaluation did .*--compile False"):
        dqn.load_saved_model(dqn.tyro.cli(dqn.Args, args=argv), argv, "dqn_hadamax.py")


def test_rainbow_acting_under_no_grad_reuses_the_noisy_weights():
    """The loop acts under no_grad: its noisy weights are built once per change, not at every env step (the cache
    served inference mode alone, so the loop rebuilt them every time)."""
    torch.manual_seed(0)
    net = rainbow.RainbowNetwork(rainbow.MLPEncoder(4), num_actions=3, n_atoms=11, v_min=-5, v_max=5)
    layers = [m for m in net.modules() if isinstance(m, rainbow.NoisyLinear)]
    builds = []
    for layer in layers:
        layer.noisy_weight = (lambda f: lambda: builds.append(1) or f())(layer.noisy_weight)
    obs = torch.randn(6, 4)
    with torch.no_grad():
        first = [net.act(obs, 4) for _ in range(5)]
    assert len(builds) == len(layers) == 4 and all(torch.equal(q, first[0]) for q in first)
    net.reset_noise()
    with torch.no_grad():
        net.act(obs, 4)
    assert len(builds) == 2 * len(layers)


@pytest.mark.parametrize("script", ["dqn_hadamax.py", "c51_hadamax.py"])
def test_replay_sampling_and_actions_draw_independent_streams(tmp_path, script):
    """A run's replay sampler and its action generator are two streams spawned from the seed (both were PCG64 of
    the seed itself, one stream). A PCG64's increment never changes with draws: the checkpoint shows the streams."""
    flags = (
        "--env-id CartPole-v1 --num-envs 2 --total-timesteps 400 --learning-starts 100"
        " --buffer-size 400 --batch-size 8 --checkpoint-every 400 --no-cuda --seed 5"
    ).split()
    if script == "c51_hadamax.py":
        flags += ["--n-atoms", "11"]
    run_script(script, *flags, cwd=tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    replay_inc = checkpoint["replay"]["rng"]["state"]["inc"]
    action_inc = checkpoint["action_rng"]["state"]["inc"]
    seed_inc = np.random.default_rng(5).bit_generator.state["state"]["inc"]
    assert len({replay_inc, action_inc, seed_inc}) == 3
    replay_seed, action_rng = MODULES[script].spawn_streams(5)
    assert np.random.default_rng(replay_seed).bit_generator.state["state"]["inc"] == replay_inc
    assert action_rng.bit_generator.state["state"]["inc"] == action_inc


def test_eval_model_of_a_checkpoint_does_not_read_its_replay_memory(tmp_path):
    """--eval-model of a DQN-family checkpoint.pt maps the file: the replay memory (here 400 MB of frames; about
    7 GB at 1M Atari transitions) stays on disk, and the process grows by far less than the memory's size."""
    path = tmp_path / "checkpoint.pt"
    run = dqn.Args(env_id="CartPole-v1")
    torch.save(
        {
            "script": "dqn_hadamax.py",
            "args": asdict(run),
            "model": {"w": torch.zeros(3)},
            "global_step": 1,
            "replay": {"frames": torch.ones(400 << 20, dtype=torch.uint8)},
        },
        path,
    )
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        import dqn_hadamax as dqn
        def resident_mb():  # now, not the peak: a child's ru_maxrss starts at its parent's peak
            return int(open("/proc/self/statm").read().split()[1]) * 4096 >> 20
        before = resident_mb()
        argv = ["--eval-model", {str(path)!r}]
        args, saved = dqn.load_saved_model(dqn.tyro.cli(dqn.Args, args=argv), argv, "dqn_hadamax.py")
        assert saved["model"]["w"].tolist() == [0.0, 0.0, 0.0]
        print(resident_mb() - before)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    grown_mb = int(proc.stdout.split()[-1])
    assert grown_mb < 100, f"loading the weights read {grown_mb} MB"


def test_rainbow_replay_state_is_tensors_and_old_numpy_states_still_load():
    memory = rainbow.PrioritizedReplay(2, 64, (3,), np.float32, 1, 3, 0.99, 0.5, 1e-6, seed=1)
    for step in range(20):
        obs = np.full((2, 3), step, np.float32)
        memory.add(obs, np.zeros(2, int), np.ones(2), np.zeros(2, bool), np.zeros(2, bool), obs, np.zeros(2, bool))
    state = memory.state()
    assert all(isinstance(state[name], torch.Tensor) for name in memory.STATE)
    old = {k: (v.numpy().copy() if isinstance(v, torch.Tensor) else v) for k, v in state.items()}  # before the fix
    for saved in (state, old):
        other = rainbow.PrioritizedReplay(2, 64, (3,), np.float32, 1, 3, 0.99, 0.5, 1e-6, seed=2)
        other.load_state(saved)
        for name in memory.STATE:
            assert np.array_equal(getattr(other, name), getattr(memory, name)), name
        assert np.array_equal(other.tree.sum, memory.tree.sum) and other.max_priority == memory.max_priority
        assert json.dumps(other.rng.bit_generator.state) == json.dumps(memory.rng.bit_generator.state)
