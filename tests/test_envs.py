"""Environment construction: every game of the Atari-57 table, both id forms, whole-game accounting, and the
relaunch after a lost life checked against the reference programs' resets on real ROMs."""

import csv
import pathlib

import numpy as np
import pytest

import pqn_hadamax as pqn

GAMES = [
    row["game"]
    for row in csv.DictReader(open(pathlib.Path(__file__).parent.parent / "tools" / "atari57_random_human.csv"))
]


def test_the_table_has_57_games():
    assert len(GAMES) == 57


@pytest.mark.slow
def test_every_atari57_game_constructs_resets_and_steps():
    for game in GAMES:
        envs = pqn.VecEnv(f"{game}-v5", 2, seed=0)
        obs = envs.reset()
        assert obs.shape == (2, 4, 84, 84) and obs.dtype == np.uint8, game
        for _ in range(3):
            obs, reward, terminated, truncated, final_obs, _, _ = envs.step(np.random.randint(0, envs.num_actions, 2))
        assert obs.shape == final_obs.shape == (2, 4, 84, 84) and reward.shape == (2,), game
        envs.close()


@pytest.mark.parametrize(
    "env_id, rom",
    [
        ("Pong-v5", "pong"),
        ("ALE/Pong-v5", "pong"),
        ("MontezumaRevenge-v5", "montezuma_revenge"),
        ("UpNDown-v5", "up_n_down"),
        ("CartPole-v1", None),
        ("Pong-v4", None),
    ],
)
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
    with_lives, whole_games = (
        pqn.VecEnv("Breakout-v5", 3, seed=5),
        pqn.VecEnv("Breakout-v5", 3, seed=5, life_loss=False),
    )
    obs_a, obs_b = with_lives.reset(), whole_games.reset()
    rng = np.random.default_rng(0)
    life_losses, games, score, previous = 0, 0, np.zeros(3), obs_a
    for _ in range(700):
        actions = rng.integers(0, with_lives.num_actions, 3)
        obs_a, rew_a, term_a, trunc_a, final_a, (ended_a, scores_a, lengths_a), executed_a = with_lives.step(actions)
        obs_b, rew_b, term_b, trunc_b, final_b, (ended_b, scores_b, lengths_b), executed_b = whole_games.step(actions)
        np.testing.assert_array_equal(executed_a, executed_b)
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
        obs, reward, terminated, truncated, final_obs, (ended, scores, lengths), executed = envs.step(
            np.random.randint(0, 2, 4)
        )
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


def noop_play(env_id: str, relaunch: str, steps: int, relaunch_off: bool = False):
    """Plays NOOP (action 0) in one env; the steps at which lives were lost, the game's end, the actions executed."""
    envs = pqn.VecEnv(env_id, 1, seed=0, life_loss=False, relaunch=relaunch)
    envs.reset()
    lives, losses, executed_actions, end = envs.lives[0], [], [], None
    for step in range(steps):
        _, _, _, _, _, (ended, _, _), executed = envs.step(np.zeros(1, dtype=np.int64))
        if relaunch_off:
            envs.presses[:] = -1  # drop the presses the life loss just queued
        executed_actions.append(int(executed[0]))
        if len(ended):
            end = step
            break
        if envs.lives[0] < lives:
            losses.append(step)
        lives = envs.lives[0]
    envs.close()
    return losses, end, executed_actions


@pytest.mark.parametrize("relaunch, presses", [("envpool", [1]), ("cleanrl", [0, 1, 2])])
def test_play_is_relaunched_after_every_life_loss(relaunch, presses):
    """NOOP-only Breakout: without the relaunch the ball never comes back after the first lost life; with it
    all 5 lives are lost within a few hundred steps, and the executed actions show exactly the relaunch
    presses (FIRE, or CleanRL's NOOP, FIRE, 2) on the steps after each life loss."""
    losses, end, executed = noop_play("Breakout-v5", relaunch, 3000)
    assert len(losses) == 4 and end is not None and end < 400, (losses, end)
    expected = np.zeros(len(executed), dtype=int)
    for loss in losses:
        expected[loss + 1 : loss + 1 + len(presses)] = presses
    np.testing.assert_array_equal(executed, expected)

    frozen_losses, frozen_end, frozen_executed = noop_play("Breakout-v5", relaunch, 3000, relaunch_off=True)
    assert len(frozen_losses) == 1 and frozen_end is None and not any(frozen_executed)


def test_beam_rider_needs_cleanrl_s_second_press():
    """BeamRider resumes after a lost life on UP (action 2), not on FIRE: CleanRL's NOOP, FIRE, 2 relaunches
    it; envpool's FIRE alone leaves it waiting for the agent, as in purejaxql (docs/envs-and-fidelity.md says so)."""
    cleanrl_losses, cleanrl_end, _ = noop_play("BeamRider-v5", "cleanrl", 3000)
    envpool_losses, envpool_end, _ = noop_play("BeamRider-v5", "envpool", 3000)
    assert cleanrl_end is not None and len(cleanrl_losses) == 2
    assert envpool_end is None and len(envpool_losses) == 1


def play(env_id: str, relaunch: str, agent_actions: np.ndarray, relaunch_at: int | None = None):
    """One env on the agent's actions, one a step; per step (executed action, terminated, lives counter
    went down within a game), and the game's end. `relaunch_at` puts the relaunch presses in flight from
    that step, as a life loss would."""
    envs = pqn.VecEnv(env_id, 1, seed=0, relaunch=relaunch)
    envs.reset()
    trace, end = [], None
    for step, action in enumerate(agent_actions):
        if step == relaunch_at:
            envs.presses[0] = envs.relaunch_actions
        lives = envs.lives[0]
        _, _, terminated, _, _, (ended, _, _), executed = envs.step(np.full(1, action))
        trace.append((int(executed[0]), bool(terminated[0]), bool(envs.lives[0] < lives and not len(ended))))
        if len(ended):
            end = step
            break
    envs.close()
    return trace, end


@pytest.mark.parametrize("relaunch", ["envpool", "cleanrl"])
def test_games_without_fire_play_one_noop_after_a_life_loss(relaunch):
    """MsPacman has no FIRE. CleanRL's EpisodicLifeEnv.reset steps NOOP once after a lost life; envpool's
    per-life reset plays 1-30 NOOP frames, one 4-frame NOOP step here. The agent holds UP: the executed
    actions are UP except exactly one NOOP on the step after each lost life, and every loss is a done."""
    trace, end = play("MsPacman-v5", relaunch, np.ones(2000, dtype=int))
    executed, terminated, lost = (np.array(column) for column in zip(*trace))
    losses = np.flatnonzero(lost)
    assert end is not None and len(losses) == 2  # 3 lives
    expected = np.ones(len(trace), dtype=int)
    expected[losses + 1] = 0
    np.testing.assert_array_equal(executed, expected)
    np.testing.assert_array_equal(np.flatnonzero(terminated), np.append(losses, end))


@pytest.mark.parametrize(
    "relaunch, at, presses",
    [
        ("envpool", 0, [1]),  # envpool's Reset checks no lives: the FIRE step ends the relaunch, no done
        ("cleanrl", 0, [0, 1, 2]),  # lost on EpisodicLifeEnv.reset's NOOP, which steps below the life check
        ("cleanrl", 1, [0, 1, 0, 2]),  # lost on FIRE: FireResetEnv calls EpisodicLifeEnv.reset, one more NOOP, then 2
        ("cleanrl", 2, [0, 1, 2, 0]),  # lost on 2: the same NOOP, and the reset is over
    ],
)
def test_a_life_lost_during_the_presses_is_absorbed_as_in_the_reference(relaunch, at, presses):
    """The references play the relaunch inside their reset, so a life lost there is no done. On the real
    Breakout ROM with the agent holding LEFT, the presses are put in flight so that press `at` falls on the
    step of the second lost life; the hand-worked sequence of each reference's reset (SB3 atari_wrappers.py
    FireResetEnv.reset and EpisodicLifeEnv.reset; envpool atari_env.h Reset) is what must be executed."""
    base, _ = play("Breakout-v5", relaunch, np.full(600, 3))
    loss = [step for step, (_, _, lost) in enumerate(base) if lost][1]
    start = loss - at
    trace, end = play("Breakout-v5", relaunch, np.full(600, 3), relaunch_at=start)
    executed, terminated, lost = (np.array(column) for column in zip(*trace))
    assert lost[loss] and not lost[start:loss].any()  # the life is still lost on that step
    assert not terminated[loss]
    np.testing.assert_array_equal(executed[start - 1 : start + len(presses) + 1], [3] + presses + [3])
    later = np.flatnonzero(lost[loss + 1 :]) + loss + 1
    if presses[-1] == 0:  # no FIRE after the lost life: Breakout waits for the agent, in CleanRL too
        assert len(later) == 0
    else:  # the next lost life is a done again, relaunched by the full presses
        assert len(later) >= 1 and terminated[later].all()
        full = [1] if relaunch == "envpool" else [0, 1, 2]
        np.testing.assert_array_equal(executed[later[0] + 1 : later[0] + 1 + len(full)], full)


@pytest.mark.parametrize("relaunch", ["envpool", "cleanrl"])
def test_a_lives_counter_that_drops_to_zero_loses_no_life(relaunch):
    """BankHeist's counter reaches 0 while the last life is still in play. The references count a lost
    life only while lives stay above 0 (SB3 EpisodicLifeEnv.step `0 < lives < self.lives`, envpool
    atari_env.h `0 < lives && lives < lives_`), so that step is no done and nothing is pressed after it;
    the earlier losses are dones followed by the presses. Random play, one env, seed 0."""
    actions = np.random.default_rng(0).integers(0, 18, 3000)  # BankHeist's minimal action set has all 18
    trace, end = play("BankHeist-v5", relaunch, actions)
    executed, terminated, dropped = (np.array(column) for column in zip(*trace))
    drops = np.flatnonzero(dropped)
    assert end is not None and len(drops) == 4, drops  # 4 -> 3 -> 2 -> 1 -> 0, then the game ends
    presses = [1] if relaunch == "envpool" else [0, 1, 2]
    expected = actions[: len(trace)].copy()
    for drop in drops[:3]:
        expected[drop + 1 : drop + 1 + len(presses)] = presses
    np.testing.assert_array_equal(executed, expected)  # after the last drop the agent plays on at once
    np.testing.assert_array_equal(np.flatnonzero(terminated), np.append(drops[:3], end))
