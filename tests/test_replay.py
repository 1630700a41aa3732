"""The replay memory of dqn_hadamax.py and c51_hadamax.py: one frame per transition, stacks rebuilt at
sample time equal to the env's own, truncation kept apart from termination, measured memory, and the
replay code the two scripts share."""

import ast
import os
import resource

import numpy as np
import pytest

import dqn_hadamax as dqn
from conftest import ROOT, refusal, run_script


def play(env_id, num_envs, steps, buffer_size, seed=0):
    """Random play into a ReplayBuffer, recording each transition as the env produced it.

    Returns the buffer, {(env, absolute slot): transition} for every add (obs stack, action, clipped
    reward, terminated, truncated, real next obs, steps since the episode began) and event counts.
    """
    envs = dqn.VecEnv(env_id, num_envs, seed)
    rb = dqn.ReplayBuffer(
        envs.single_observation_space.shape,
        np.uint8 if envs.is_atari else np.float32,
        num_envs,
        buffer_size,
        envs.num_actions,
        seed,
    )
    rng = np.random.default_rng(seed)
    obs, records = envs.reset(), {}
    since_reset = np.zeros(num_envs, dtype=np.int64)
    counts = dict(resets=0, truncations=0, game_overs=0, life_losses=0)
    for _ in range(steps):
        actions = rng.integers(0, envs.num_actions, num_envs)
        next_obs, reward, terminated, truncated, final_obs, (ended, _, _), _ = envs.step(actions)
        reset = np.zeros(num_envs, dtype=bool)
        reset[ended] = True
        # What the buffer relies on: final_obs is the observation right after this step, one frame
        # on from obs, whether or not the env restarted (a life loss goes on in next_obs).
        if envs.is_atari:
            np.testing.assert_array_equal(final_obs[:, :-1], obs[:, 1:])
        np.testing.assert_array_equal(final_obs[~reset], next_obs[~reset])
        for i in range(num_envs):
            records[(i, int(rb.head[i]))] = (
                obs[i].copy(),
                actions[i],
                np.sign(reward[i]),
                terminated[i],
                truncated[i],
                final_obs[i].copy(),
                int(since_reset[i]),
            )
        rb.add(obs, actions, np.sign(reward), terminated, final_obs, reset)
        counts["resets"] += int(reset.sum())
        counts["truncations"] += int(truncated.sum())
        counts["game_overs"] += int((terminated & reset).sum())
        counts["life_losses"] += int((terminated & ~reset).sum())
        since_reset = np.where(reset, 0, since_reset + 1)
        obs = next_obs
    envs.close()
    return rb, records, counts


def expected_slots(rb, records):
    """The transitions whose frames (from the episode's first or 3 back, to the next one) are still in the ring."""
    expected = {}
    for (env, absolute), record in records.items():
        oldest_kept = int(rb.head[env]) - rb.capacity + 1
        first_needed = absolute - min(record[-1], rb.stack - 1)
        if first_needed >= oldest_kept and absolute + 1 <= rb.head[env]:
            expected[(env, absolute % rb.capacity)] = record
    return expected


def check_against_records(rb, records):
    env, slot = np.nonzero(rb.sampleable())
    expected = expected_slots(rb, records)
    assert set(zip(env.tolist(), slot.tolist())) == set(expected)
    obs, actions, rewards, terminated, next_obs = rb.gather(env, slot)
    for k, key in enumerate(zip(env.tolist(), slot.tolist())):
        r_obs, r_action, r_reward, r_terminated, _, r_next, _ = expected[key]
        np.testing.assert_array_equal(obs[k], r_obs)
        np.testing.assert_array_equal(next_obs[k], r_next)
        assert actions[k] == r_action and rewards[k] == r_reward and terminated[k] == r_terminated
    return expected


def test_atari_stacks_match_the_env_across_episode_ends_and_wraparound(monkeypatch):
    """Breakout with a short time limit: life losses, game overs and truncations, a ring that goes round
    8 times; every transition the buffer offers equals what the env produced, frame for frame."""
    monkeypatch.setitem(dqn.ATARI_SETTINGS, "max_num_frames_per_episode", 4 * 150)
    rb, records, counts = play("Breakout-v5", num_envs=2, steps=1600, buffer_size=400)
    assert rb.head.min() > 7 * rb.capacity  # wrapped round
    assert counts["truncations"] >= 2 and counts["game_overs"] >= 2 and counts["life_losses"] >= 8, counts
    expected = check_against_records(rb, records)
    # Among them: stacks that reach back before an episode's first frame (zero-padded as ale-py does after
    # a reset), truncated and terminated transitions, and life losses (no reset: the stack goes on).
    firsts = [r for r in expected.values() if r[-1] < 3]
    assert firsts and all((r[0][: 3 - r[-1]] == 0).all() for r in firsts)
    assert any(r[4] and not r[3] for r in expected.values())  # truncated, not terminated
    assert any(r[3] for r in expected.values())
    # Only the ring's 3 oldest slots (whose older frames were overwritten) and one final-frame slot per
    # episode end are lost: nearly the whole ring is sampleable.
    assert len(rb) >= 2 * (rb.capacity - 1 - 3) - 2 * 4


def test_sample_draws_only_complete_transitions_uniformly(monkeypatch):
    monkeypatch.setitem(dqn.ATARI_SETTINGS, "max_num_frames_per_episode", 4 * 100)
    rb, records, _ = play("Breakout-v5", num_envs=3, steps=500, buffer_size=600)
    expected = expected_slots(rb, records)
    env, slot = rb.sample_slots(20_000)
    drawn = list(zip(env.tolist(), slot.tolist()))
    assert set(drawn) == set(expected)  # every complete transition, and nothing else
    counts = np.array([drawn.count(key) for key in expected])
    mean = 20_000 / len(expected)
    assert counts.min() > 0.4 * mean and counts.max() < 1.8 * mean  # uniform, up to noise
    obs, actions, rewards, terminated, next_obs = rb.sample(32)
    assert obs.shape == next_obs.shape == (32, 4, 84, 84) and obs.dtype == next_obs.dtype == np.uint8
    assert actions.dtype == np.int64 and rewards.dtype == np.float32 and terminated.dtype == bool


def test_vector_observations_are_stored_whole():
    """CartPole: whole observations, no stacking; episode ends and wrap-around as on Atari."""
    rb, records, counts = play("CartPole-v1", num_envs=3, steps=2000, buffer_size=300)
    assert rb.head.min() > 5 * rb.capacity and counts["resets"] >= 20
    expected = check_against_records(rb, records)
    assert rb.frames.shape == (3, rb.capacity, 4) and rb.frames.dtype == np.float32
    assert len(expected) >= 3 * (rb.capacity - 1) - counts["resets"]  # only final-frame slots are lost


def synthetic_episode_buffer(reset_kind):
    """Frames numbered 1, 2, ... (a frame's pixels all equal its number); one env, stack of 4.

    Episode 1: 6 steps, the last ends by `reset_kind` (truncated or terminated) with final frame 100;
    episode 2 starts from frame 200.
    """
    rb = dqn.ReplayBuffer((4, 2, 2), np.uint8, 1, 50, 3, 0)
    stack = lambda *numbers: np.stack([np.full((2, 2), n, np.uint8) for n in numbers])[None]
    frames = [0, 0, 0, 1]
    for t in range(6):
        obs = stack(*frames[-4:])
        last = t == 5
        nxt = frames[-3:] + [100 if last else t + 2]
        rb.add(
            obs,
            np.array([t % 3]),
            np.array([1.0]),
            np.array([last and reset_kind == "terminated"]),
            stack(*nxt),
            np.array([last]),
        )
        frames = nxt
    rb.add(
        stack(0, 0, 0, 200), np.array([1]), np.array([0.0]), np.array([False]), stack(0, 0, 200, 201), np.array([False])
    )
    return rb


@pytest.mark.parametrize("reset_kind", ["truncated", "terminated"])
def test_a_truncated_transition_keeps_its_real_next_observation(reset_kind):
    rb = synthetic_episode_buffer(reset_kind)
    env, slot = np.nonzero(rb.sampleable())
    assert len(slot) == 7  # 6 + 1 transitions; the final frame's slot starts none
    obs, actions, rewards, terminated, next_obs = rb.gather(env, slot)
    newest = lambda x: x[:, :, 0, 0].tolist()
    assert newest(obs) == [
        [0, 0, 0, 1],
        [0, 0, 1, 2],
        [0, 1, 2, 3],
        [1, 2, 3, 4],
        [2, 3, 4, 5],
        [3, 4, 5, 6],
        [0, 0, 0, 200],
    ]
    assert newest(next_obs)[5] == [4, 5, 6, 100]  # the real last observation, not the next episode's first
    assert newest(next_obs)[6] == [0, 0, 200, 201]
    assert terminated.tolist() == [False] * 5 + [reset_kind == "terminated", False]
    assert actions.tolist() == [0, 1, 2, 0, 1, 2, 1]


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="measures RSS through /proc")
def test_memory_per_transition_measured_on_a_real_fill():
    """Fill a 200k-transition Atari buffer through `add` and measure what the process really holds."""
    size, num_envs = 200_000, 4
    pool = np.random.default_rng(0).integers(0, 256, (9, num_envs, 4, 84, 84), dtype=np.uint8)
    before = rss_bytes()
    rb = dqn.ReplayBuffer((4, 84, 84), np.uint8, num_envs, size, 6, 0)
    actions, rewards = np.arange(num_envs) % 6, np.ones(num_envs)
    no, resets = (
        np.zeros(num_envs, dtype=bool),
        np.random.default_rng(1).random((size // num_envs + 8, num_envs)) < 1e-3,
    )
    for t in range(size // num_envs + 8):
        rb.add(pool[t % 9], actions, rewards, no, pool[(t + 1) % 9], resets[t])
    grown = rss_bytes() - before
    assert rb.head.min() >= rb.capacity  # every slot written
    held = sum(a.nbytes for a in (rb.frames, rb.actions, rb.rewards, rb.terminated, rb.valid, rb.age))
    per_transition = grown / size
    print(
        f"\nreplay memory: {per_transition:,.0f} bytes per transition measured (RSS growth over a {size:,} fill), "
        f"{held / size:,.0f} allocated; 1M transitions: {per_transition * 1e6 / 1e9:.3f} GB "
        f"({per_transition * 1e6 / 2**30:.3f} GiB)"
    )
    assert held == rb.nbytes
    assert 84 * 84 <= per_transition <= 84 * 84 + 64
    assert per_transition * 1_000_000 < 7.2e9


def test_a_buffer_larger_than_free_memory_is_refused_before_allocating():
    with pytest.raises(
        SystemExit, match=r"error: a replay buffer of 10,000,000,000 transitions needs .* GB .* lower --buffer-size"
    ):
        dqn.ReplayBuffer((4, 84, 84), np.uint8, 1, 10**10, 6, 0)


@pytest.mark.parametrize("script", ["dqn_hadamax.py", "c51_hadamax.py"])
def test_the_scripts_refuse_a_buffer_larger_than_free_memory(tmp_path, script):
    proc = run_script(
        script, "--env-id", "Pong-v5", "--no-cuda", "--buffer-size", str(10**10), cwd=tmp_path, timeout=120, check=False
    )
    assert refusal(proc).startswith("error: a replay buffer of 10,000,000,000 transitions")
    assert not (tmp_path / "runs").exists()


def top_level_sources(script: str) -> dict[str, str]:
    """{name: ast dump} of a script's top-level functions, classes and assignments."""
    tree = ast.parse((ROOT / script).read_text())
    out = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out[node.name] = ast.dump(node)
        elif isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            out[node.targets[0].id] = ast.dump(node)
    return out


REPLAY_BLOCKS = ["available_memory", "ReplayBuffer", "linear_schedule", "steps_due", "evaluate"]


def test_dqn_and_c51_share_the_replay_code():
    """Their copies of the replay code are identical (the Hadamax module and the other pieces every
    script repeats are checked against pqn_hadamax.py in tests/test_shared_code.py)."""
    dqn_src, c51_src = top_level_sources("dqn_hadamax.py"), top_level_sources("c51_hadamax.py")
    for name in REPLAY_BLOCKS:
        assert dqn_src[name] == c51_src[name], name
    assert dqn_src["evaluate"] == top_level_sources("pqn_hadamax.py")["evaluate"]
