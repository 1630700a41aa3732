"""The final evaluation: a fixed share of games per env (no bias towards short games), epsilon, and the
RGB recording of real play that --capture-video saves."""

import gymnasium as gym
import numpy as np
import torch

import pqn_hadamax as pqn


class LengthIsScore(gym.Env):
    """A game that pays 1 per step and lasts 1 or 30 steps at random: longer games score more."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.length, self.t = int(self.np_random.choice([1, 30])), 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(2, np.float32), 1.0, self.t == self.length, False, {}


gym.register("LengthIsScore-v0", entry_point=LengthIsScore)


def first_to_finish(episodes: int, seed: int) -> list[float]:
    """The evaluation as it was: the first `episodes` games to end across min(episodes, 8) envs."""
    envs = pqn.VecEnv("LengthIsScore-v0", min(episodes, 8), seed, life_loss=False)
    envs.reset()
    scores = []
    while len(scores) < episodes:
        scores += envs.step(np.zeros(envs.num_envs, dtype=np.int64))[5][1].tolist()
    envs.close()
    return scores[:episodes]


def test_evaluation_is_not_biased_towards_short_games():
    """Game scores here are 1 or 30 with equal odds (mean 15.5). Keeping the first 8 games to end over 8
    envs favours the 1-step games; giving each env a fixed share of games does not."""
    zeros = lambda obs: torch.zeros(obs.shape[0], 2)  # noqa: E731
    ours = [
        np.mean(pqn.evaluate(zeros, "LengthIsScore-v0", 8, seed, torch.device("cpu"), 0.0, "envpool")[0])
        for seed in range(0, 4000, 8)
    ]
    old = [np.mean(first_to_finish(8, seed)) for seed in range(0, 4000, 8)]
    # 500 evaluations of 8 games: the standard error of the mean is about 14.5 / sqrt(4000) = 0.23.
    assert abs(np.mean(ours) - 15.5) < 1.0, np.mean(ours)
    assert np.mean(old) < 13.0, np.mean(old)  # the bias the fixed shares remove


class ScoreIsEnvSeed(gym.Env):
    """One-step games that score the seed of the env's first reset: a score tells which env played it."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.env_seed = seed
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), float(self.env_seed), True, False, {}


gym.register("ScoreIsEnvSeed-v0", entry_point=ScoreIsEnvSeed)


def test_each_env_plays_its_share_of_the_games():
    """11 games over 8 envs: the first three envs play two, the others one, however fast their games end."""
    zeros = lambda obs: torch.zeros(obs.shape[0], 2)  # noqa: E731
    scores, frames = pqn.evaluate(zeros, "ScoreIsEnvSeed-v0", 11, 100, torch.device("cpu"), 0.0, "envpool")
    assert scores == [100, 100, 101, 101, 102, 102, 103, 104, 105, 106, 107] and frames == []


def test_eval_epsilon_draws_random_actions():
    """Greedy play of an always-0 network only ever picks 0; at epsilon 1 every action is random."""
    seen = []

    def spy(obs):
        return torch.zeros(obs.shape[0], 2)

    class Recording(pqn.VecEnv):
        def step(self, actions):
            seen.append(actions.copy())
            return super().step(actions)

    original = pqn.VecEnv
    try:
        pqn.VecEnv = Recording
        for epsilon in (0.0, 1.0):
            seen.clear()
            pqn.evaluate(spy, "CartPole-v1", 4, 0, torch.device("cpu"), epsilon, "envpool")
            actions = np.concatenate(seen)
            assert (actions == 0).all() if epsilon == 0.0 else 0.4 < actions.mean() < 0.6
    finally:
        pqn.VecEnv = original


def test_the_recording_replays_the_game_in_rgb():
    """The emulator beside the vector env plays the same Pong game (its rewards, lives and end are checked
    against the env's at every step) and records one RGB screen per agent step."""
    envs = pqn.VecEnv("Pong-v5", 1, seed=3, life_loss=False)
    envs.reset()
    recorder = pqn.GameRecorder(envs, "pong")
    rng = np.random.default_rng(0)
    steps, points = 0, 0
    while recorder.recording:
        _, reward, _, _, _, (ended, _, _), executed = envs.step(rng.integers(0, envs.num_actions, 1))
        recorder.step(int(executed[0]), float(reward[0]), int(envs.lives[0]), 0 in ended)
        steps, points = steps + 1, points + int(reward[0] != 0)
        assert steps < 30_000
    envs.close()
    assert len(ended) == 1 and points >= 21  # a whole game, every point matched
    assert len(recorder.frames) == steps + 1 and recorder.frames[0].shape == (210, 160, 3)
    assert len({frame.tobytes() for frame in recorder.frames[::50]}) > 10  # real play, not a still


def test_the_recording_follows_the_relaunch_presses(capsys):
    """Breakout under an always-NOOP network: the relaunch FIRE after each lost life is replayed too, so the
    recorded game runs to its end without the emulator falling out of step."""
    noop = lambda obs: torch.zeros(obs.shape[0], 4)  # noqa: E731
    scores, frames = pqn.evaluate(noop, "Breakout-v5", 1, 0, torch.device("cpu"), 0.0, "cleanrl", record=True)
    assert "fell out of step" not in capsys.readouterr().err
    assert len(scores) == 1 and 100 < len(frames) < 1000 and frames[-1].shape == (210, 160, 3)


def test_a_desynchronised_recording_stops_with_a_warning(capsys):
    envs = pqn.VecEnv("Pong-v5", 1, seed=3, life_loss=False)
    envs.reset()
    recorder = pqn.GameRecorder(envs, "pong")
    recorder.step(0, 5.0, int(envs.lives[0]), False)  # a reward the emulator did not see
    envs.close()
    assert not recorder.recording and len(recorder.frames) == 1
    assert "fell out of step" in capsys.readouterr().err
