"""Environment construction: every game of the Atari-57 table, both id forms, and whole-game accounting."""

import csv
import pathlib

import numpy as np
import pytest

import pqn_hadamax as pqn

GAMES = [row["game"] for row in csv.DictReader(open(pathlib.Path(__file__).parent.parent / "tools" / "atari57_random_human.csv"))]


def test_the_table_has_57_games():
    assert len(GAMES) == 57


@pytest.mark.slow
def test_every_atari57_game_constructs_resets_and_steps():
    for game in GAMES:
        envs = pqn.VecEnv(f"{game}-v5", 2, seed=0)
        obs = envs.reset()
        assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8, game
        for _ in range(3):
            obs, reward, terminated, truncated, final_obs, _ = envs.step(np.random.randint(0, envs.num_actions, 2))
        assert obs.shape == final_obs.shape == (2, 4, 84, 84) and reward.shape == (2,), game
        envs.close()


@pytest.mark.parametrize("env_id, rom", [("Pong-v5", "pong"), ("ALE/Pong-v5", "pong"), ("MontezumaRevenge-v5", "montezuma_revenge"),
                                         ("UpNDown-v5", "up_n_down"), ("CartPole-v1", None), ("Pong-v4", None)])
def test_env_id_forms(env_id, rom):
    assert pqn.atari_rom(env_id) == rom


def test_unknown_id_suggests_close_matches():
    with pytest.raises(SystemExit, match="Did you mean.*Breakout-v5"):
        pqn.check_env_id("Breakot-v5")


def test_settings_follow_the_paper():
    envs = pqn.VecEnv("Pong-v5", 1, seed=0)
    assert envs.num_actions == 6  # the minimal action set
    assert pqn.ATARI_SETTINGS["repeat_action_probability"] == 0.0 and pqn.ATARI_SETTINGS["noop_max"] == 30
    assert pqn.ATARI_SETTINGS["max_num_frames_per_episode"] == 108_000 and pqn.ATARI_SETTINGS["frameskip"] == 4
    envs.close()


def test_life_loss_ends_training_episodes_but_scores_count_whole_games():
    """The same seed and actions with and without life-loss termination give the same frames; the whole
    games (terminations of the env without life loss) are exactly the games VecEnv reports as ended."""
    with_lives, whole_games = pqn.VecEnv("Breakout-v5", 3, seed=5), pqn.VecEnv("Breakout-v5", 3, seed=5, life_loss=False)
    obs_a, obs_b = with_lives.reset(), whole_games.reset()
    rng = np.random.default_rng(0)
    life_losses, games, score, previous = 0, 0, np.zeros(3), obs_a
    for _ in range(700):
        actions = rng.integers(0, with_lives.num_actions, 3)
        obs_a, rew_a, term_a, trunc_a, final_a, (ended_a, scores_a, lengths_a) = with_lives.step(actions)
        obs_b, rew_b, term_b, trunc_b, final_b, (ended_b, scores_b, lengths_b) = whole_games.step(actions)
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(final_a, final_b)
        np.testing.assert_array_equal(rew_a, rew_b)
        score += rew_b
        np.testing.assert_array_equal(ended_a, np.flatnonzero(term_b | trunc_b))
        np.testing.assert_array_equal(scores_a, score[ended_b])
        np.testing.assert_array_equal(scores_a, scores_b)
        np.testing.assert_array_equal(lengths_a, lengths_b)
        score[ended_b] = 0
        life_losses += int((term_a & ~term_b).sum())
        games += len(ended_a)
        if len(ended_a):  # a finished game's real last frames are not the new game's first ones
            assert not np.array_equal(final_a[ended_a], obs_a[ended_a])
            np.testing.assert_array_equal(final_a[ended_a, :3], previous[ended_a, 1:])
        life_lost = term_a & ~term_b
        # After a life loss the game goes on: the next observation is obs itself, one frame further.
        np.testing.assert_array_equal(final_a[life_lost], obs_a[life_lost])
        np.testing.assert_array_equal(obs_a[life_lost, :3], previous[life_lost, 1:])
        previous = obs_a
    assert games >= 3 and life_losses >= 4 * games  # Breakout has 5 lives
    assert (np.abs(rew_a) <= 7).all()  # raw rewards: bricks are worth up to 7 points


def test_gymnasium_envs_return_the_real_final_observation():
    envs = pqn.VecEnv("CartPole-v1", 4, seed=0)
    obs = envs.reset()
    seen_end = False
    for _ in range(200):
        obs, reward, terminated, truncated, final_obs, (ended, scores, lengths) = envs.step(np.random.randint(0, 2, 4))
        done = terminated | truncated
        if done.any():
            seen_end = True
            assert (np.abs(final_obs[done, 2]) > 0.2).all() or truncated[done].any()  # the pole had fallen
            np.testing.assert_array_equal(scores, lengths)  # CartPole pays 1 per step
        np.testing.assert_array_equal(final_obs[~done], obs[~done])
    assert seen_end


def test_continuous_actions_are_refused():
    with pytest.raises(SystemExit, match="Box action space"):
        pqn.VecEnv("Pendulum-v1", 1, seed=0)
