"""Tests of tools/atari_report.py and tools/sweep.py.

The sweep tests drive a tiny fake training script (written into tmp_path) that takes the real
scripts' flags and writes what they write (runs/{run_name}/args.json and a TensorBoard event file
with charts/episodic_return), so they run in seconds and do not depend on the agents' code.
"""

import csv
import importlib.metadata
import json
import logging
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
sys.path.insert(0, str(TOOLS))
import atari_report as ar  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_random_human_copy_matches_shared():
    """The project ships its own copy of the table; on dev machines and in CI ../shared has the source."""
    shared = REPO.parent / "shared" / "data" / "atari57_random_human.csv"
    if not shared.exists():
        pytest.skip("no ../shared beside this clone (a user's checkout)")
    assert (TOOLS / "atari57_random_human.csv").read_text() == shared.read_text()


def test_paper_aggregates():
    summary = ar.aggregate(ar.read_scores_csv(TOOLS / "paper_200M_scores.csv"))
    expected = {"hadamax_pqn": (3.07, 280), "pqn_resnet15": (2.27, 159), "pqn": (1.79, 194)}
    for agent, (median, atari10) in expected.items():
        assert summary[agent]["num_games"] == 57
        assert round(summary[agent]["median_hns"], 2) == median
        assert round(summary[agent]["atari10_pct"]) == atari10


def test_paper_per_game_improvement_counts():
    """The paper: more than 17 games above +100% and one game below -50% (Hadamax-PQN over PQN)."""
    z = ar.normalized(ar.read_scores_csv(TOOLS / "paper_200M_scores.csv"))
    imp = np.array(list(ar.improvement(z["hadamax_pqn"], z["pqn"]).values()))
    assert (imp > 100).sum() == 17 and (imp < -50).sum() == 1


def tiny_table() -> dict:
    """Raw scores chosen so that the Z values are round numbers."""

    def raw(game, z):
        random, human = ar.RANDOM_HUMAN[game]
        return random + z * (human - random)

    z = {"BattleZone": 1.0, "NameThisGame": 0.5, "Phoenix": -0.2}
    return {"a": {g: [raw(g, v)] for g, v in z.items()}}


def test_atari3_estimate_by_hand():
    z = ar.normalized(tiny_table())["a"]
    assert z == pytest.approx({"BattleZone": 1.0, "NameThisGame": 0.5, "Phoenix": -0.2})
    # Z in percent 100, 50, -20 -> phi = log10(101), log10(51), log10(1) = 0
    f = 0.3706 * math.log10(101) + 0.5133 * math.log10(51) + 0.1015 * 0.0
    s = ar.aggregate(tiny_table())["a"]
    assert s["atari3_pct"] == pytest.approx(10**f - 1)
    assert math.isnan(s["atari10_pct"])  # 7 of its games are missing
    assert s["median_hns"] == pytest.approx(0.5)
    assert s["games_above_human"] == 0  # Z > 1 strictly


def test_atari10_estimate_by_hand():
    z = {g: 0.01 * i for i, g in enumerate(ar.ATARI10)}  # 0%, 1%, ..., 9%
    f = sum(c * math.log10(1 + i) for i, c in enumerate(ar.ATARI10.values()))
    assert ar.subset_estimate(z, ar.ATARI10) == pytest.approx(10**f - 1)
    # the weights sum to 0.9809, so an agent at exactly human level everywhere is estimated at 91%
    assert ar.subset_estimate({g: 1.0 for g in ar.ATARI10}, ar.ATARI10) == pytest.approx(101**0.9809 - 1)
    assert ar.subset_estimate({g: -0.5 for g in ar.ATARI10}, ar.ATARI10) == 0.0  # below random clips to 0


def iqm_brute_force(values):
    """Peel the minimum and the maximum off floor(n/4) times, average what is left."""
    x = list(values)
    for _ in range(len(values) // 4):
        x.remove(min(x))
        x.remove(max(x))
    return sum(x) / len(x)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 11, 57, 285])
def test_iqm_matches_brute_force(n):
    values = np.random.default_rng(n).lognormal(size=n)
    values[: n // 3] = values[0]  # ties
    assert ar.iqm(values) == pytest.approx(iqm_brute_force(values))


def test_iqm_pools_seeds_and_games():
    scores = {"a": {g: [ar.RANDOM_HUMAN[g][0]] * 3 for g in ar.ATARI3}}  # 9 runs at Z=0
    scores["a"]["Pong"] = [ar.RANDOM_HUMAN["Pong"][1]]  # one at Z=1
    s = ar.aggregate(scores)["a"]
    assert s["num_runs"] == 10 and s["num_games"] == 4 and s["iqm_hns"] == 0.0


def test_score_profile():
    z = [-0.5, 0.0, 0.5, 1.0, 2.0, 10.0]
    assert ar.score_profile(z, [-1, 0, 0.5, 1, 5, 10]).tolist() == [1, 4 / 6, 3 / 6, 2 / 6, 1 / 6, 0]


def test_improvement_definition():
    imp = ar.improvement({"x": 3.0, "y": -0.5, "w": 0.2}, {"x": 1.5, "y": -1.0, "w": 0.0, "only_b": 1})
    assert imp == pytest.approx({"x": 100.0, "y": 50.0, "w": 2000.0})  # |Z_B| floored at 0.01


def test_game_names():
    for name in ["ALE/Pong-v5", "Pong-v5", "ALE_Pong-v5", "PongNoFrameskip-v4", "pong"]:
        assert ar.game_name(name) == "Pong"
    assert ar.game_name("ALE/MontezumaRevenge-v5") == "MontezumaRevenge"
    assert ar.game_name("CartPole-v1") == "CartPole"


def is_png(path: Path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG_MAGIC


def test_cli_on_paper_csv_writes_plots_and_json(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            TOOLS / "atari_report.py",
            TOOLS / "paper_200M_scores.csv",
            "--out",
            tmp_path,
            "--compare",
            "hadamax_pqn",
            "pqn",
            "--csv-out",
            tmp_path / "t.csv",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "| hadamax_pqn | 57 | 3.07 |" in out
    assert is_png(tmp_path / "score_profile.png")
    assert is_png(tmp_path / "improvement_hadamax_pqn_vs_pqn.png")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert round(summary["summary"]["pqn"]["atari10_pct"]) == 194
    assert ar.read_scores_csv(tmp_path / "t.csv") == ar.read_scores_csv(TOOLS / "paper_200M_scores.csv")


def write_fake_tb_run(
    root: Path, env_id, seed, encoder, points, eval_points=None, total=1000, script="pqn_hadamax.py", **switches
):
    """A run folder as the training scripts write it, through torch's SummaryWriter."""
    from torch.utils.tensorboard import SummaryWriter

    exp_name = script[:-3]
    name = f"{env_id.replace('ALE/', '')}__{exp_name}__{seed}__{1700000000 + len(list(root.iterdir()))}"
    writer = SummaryWriter(str(root / name))
    for step, value in points:
        writer.add_scalar(ar.TRAIN_TAG, value, step)
    for step, value in eval_points or []:
        writer.add_scalar(ar.EVAL_TAG, value, step)
    writer.add_scalar("charts/SPS", 1.0, total)
    writer.close()
    args = {
        "env_id": env_id,
        "exp_name": exp_name,
        "seed": seed,
        "encoder": encoder,
        "total_timesteps": total,
        "script": script,
        **switches,  # ablation switches (maxpool, hadamard, activation, depth) as args.json holds them
    }
    (root / name / "args.json").write_text(json.dumps(args))


@pytest.fixture(scope="module")
def fake_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    pong_random, pong_human = ar.RANDOM_HUMAN["Pong"]
    for seed, last in [(1, 10.0), (2, 20.0)]:
        # training returns only; the last 10% of 1000 steps holds steps 900 and 1000
        write_fake_tb_run(root, "Pong-v5", seed, "hadamax", [(100, -21), (500, 0), (900, last - 2), (1000, last + 2)])
    # PQN's reference (purejaxql) reports its test envs: eval returns are scored where logged
    write_fake_tb_run(
        root, "ALE/Pong-v5", 1, "nature", [(950, 99.0)], eval_points=[(800, 0.0), (920, -5.0), (990, -3.0)]
    )
    # CartPole is not an Atari game: kept raw
    write_fake_tb_run(root, "CartPole-v1", 1, "hadamax", [(10, 20.0), (990, 500.0)])
    return root


def test_read_runs_final_scores(fake_runs):
    runs = ar.read_runs(fake_runs)
    finals = {(r["label"], r["game"], r["seed"]): r["final"] for r in runs}
    assert finals == {
        ("pqn_hadamax_hadamax", "Pong", 1): 10.0,
        ("pqn_hadamax_hadamax", "Pong", 2): 20.0,
        ("pqn_hadamax_nature", "Pong", 1): -4.0,
        ("pqn_hadamax_hadamax", "CartPole", 1): 500.0,
    }
    scores = ar.runs_to_scores(runs)
    assert scores["pqn_hadamax_hadamax"] == {"CartPole": [500.0], "Pong": [10.0, 20.0]}
    s = ar.aggregate(scores)["pqn_hadamax_hadamax"]
    assert s["num_games"] == 1 and s["num_runs"] == 2
    assert s["median_hns"] == pytest.approx(ar.normalize("Pong", 15.0))


def test_cli_on_runs_folder(fake_runs, tmp_path):
    out = subprocess.run(
        [sys.executable, TOOLS / "atari_report.py", fake_runs, "--out", tmp_path, "--csv-out", tmp_path / "scores.csv"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    # the per-game table: CartPole has no random/human score and one run, so no interval
    assert "| CartPole | - | - | 500.0 (1) | - |" in out
    assert "| Pong | -20.7 | 14.6 | 15.0 [10.0, 20.0] (2) | -4.0 (1) |" in out
    for png in [
        "score_profile.png",
        "learning_curves.png",
        "improvement_pqn_hadamax_hadamax_vs_pqn_hadamax_nature.png",
    ]:
        assert is_png(tmp_path / png), png
    with open(tmp_path / "scores.csv") as f:
        rows = {r["game"]: r for r in csv.DictReader(f)}
    assert float(rows["Pong"]["pqn_hadamax_hadamax"]) == 15.0
    assert float(rows["Pong"]["pqn_hadamax_nature"]) == -4.0
    assert rows["CartPole"]["pqn_hadamax_nature"] == ""


@pytest.fixture
def figures(monkeypatch) -> list:
    """The figures the plots draw, kept open for inspection instead of being closed after saving."""
    kept = []
    monkeypatch.setattr(ar._pyplot(), "close", kept.append)
    return kept


def test_raw_learning_curves_keep_game_scores_beside_random_and_human(fake_runs, figures):
    runs = [r for r in ar.read_runs(fake_runs) if r["game"] == "Pong"]
    ar.plot_curves(runs, Path(os.devnull), bins=4, raw=True)
    ar.plot_curves(runs, Path(os.devnull), bins=4)
    (raw_ax,), (z_ax,) = figures[0].axes, figures[1].axes
    dashed = sorted(line.get_ydata()[0] for line in raw_ax.lines if line.get_linestyle() == "--")
    assert dashed == sorted(ar.RANDOM_HUMAN["Pong"])
    curves = [line.get_ydata() for line in raw_ax.lines if line.get_linestyle() != "--"]
    z_curves = [line.get_ydata() for line in z_ax.lines]
    assert len(curves) == len(z_curves) == 2 and not any(line.get_linestyle() == "--" for line in z_ax.lines)
    for raw, z in zip(curves, z_curves):
        np.testing.assert_allclose(ar.normalize("Pong", np.asarray(raw)), z)
    assert max(max(c) for c in curves) > 1.5  # game scores, not normalized ones


def test_a_panel_whose_seed_counts_differ_from_the_first_gets_its_own_legend(fake_runs, figures):
    """The legend names each agent's seed count; one legend (the first panel's) serves only the panels
    with the same counts, so a game with fewer seeds of an agent shows its own."""
    runs = ar.read_runs(fake_runs)  # CartPole: hadamax 1 seed; Pong: hadamax 2, nature 1
    breakout = [dict(r, game="Breakout") for r in runs if r["game"] == "Pong"]  # Pong's counts
    ar.plot_curves(breakout + runs, Path(os.devnull), bins=4)
    by_title = {ax.get_title(): ax.get_legend() for ax in figures[0].axes}
    assert by_title["Pong"] is None  # the same counts as Breakout, the first panel
    labels = {
        title: sorted(t.get_text() for t in legend.get_texts())
        for title, legend in by_title.items()
        if legend is not None
    }
    assert labels == {
        "Breakout": ["pqn_hadamax_hadamax (2 seeds)", "pqn_hadamax_nature (1 seed)"],
        "CartPole": ["pqn_hadamax_hadamax (1 seed)"],
    }


def test_a_resumed_run_is_marked_where_it_was_resumed(tmp_path, figures, caplog):
    import time

    from torch.utils.tensorboard import SummaryWriter

    write_fake_tb_run(tmp_path, "Breakout-v5", 1, "nature", [(100, 2.0), (400, 5.0)], total=1000)
    (run_dir,) = tmp_path.iterdir()
    assert ar.resume_steps(run_dir) == []
    time.sleep(1.1)  # event files are ordered by the second they were opened in
    writer = SummaryWriter(str(run_dir), purge_step=501)  # as a script resumed from its checkpoint at 500 opens it
    for step, value in [(600, 4.0), (1000, 9.0)]:
        writer.add_scalar(ar.TRAIN_TAG, value, step)
    writer.close()
    assert ar.resume_steps(run_dir) == [500]  # the checkpoint's step, not the first one logged after it
    (run,) = ar.read_runs(tmp_path)
    assert list(run["steps"]) == [100, 400, 600, 1000] and run["resumed_at"] == [500]
    assert "TensorFlow restart" not in caplog.text  # TensorBoard's word for the purge, not shown
    logging.getLogger("tensorboard").warning("a corrupt event file")  # its other warnings still show
    assert "a corrupt event file" in caplog.text
    ar.plot_curves([run], Path(os.devnull), bins=4, raw=True)
    (ax,) = figures[0].axes
    assert [line.get_xdata()[0] for line in ax.lines if line.get_linestyle() == ":"] == [500]
    time.sleep(1.1)
    # a run resumed after its last update (checkpoint at 1000) plays only its final evaluation
    writer = SummaryWriter(str(run_dir), purge_step=1001)
    for game, value in enumerate([3.0, 7.0]):
        writer.add_scalar(ar.FINAL_TAG, value, game)
    writer.close()
    assert ar.resume_steps(run_dir) == [500]
    time.sleep(1.1)
    writer = SummaryWriter(str(run_dir))  # a file opened without purge_step: its first logged step
    writer.add_scalar(ar.TRAIN_TAG, 8.0, 1200)
    writer.close()
    assert ar.resume_steps(run_dir) == [500, 1200]


def test_a_run_resumed_too_late_for_a_game_to_end_is_scored_on_the_window_before_its_resume_and_says_why(
    tmp_path, capsys
):
    """NameThisGame's games last about 2,700 steps per env: resumed at 352k of 500k with 128 envs, no new
    game ends before the run does. The 10% window then moves back to end at the last game before the
    resume (here 750-850 of 1,000 steps: the games at 780 and 850, not the one at 300), and says so."""
    import time

    from torch.utils.tensorboard import SummaryWriter

    write_fake_tb_run(
        tmp_path,
        "NameThisGame-v5",
        1,
        "hadamax",
        [(300, 1000.0), (749, 500.0), (780, 1500.0), (850, 2160.0)],
        total=1000,
    )
    (run_dir,) = tmp_path.iterdir()
    time.sleep(1.1)  # event files are ordered by the second they were opened in
    writer = SummaryWriter(str(run_dir), purge_step=861)  # resumed from a checkpoint at step 860
    for step in (880, 1000):
        writer.add_scalar("charts/SPS", 30.0, step)  # progress, but no game ends
    writer.close()
    run = ar.read_run(run_dir, "training")
    assert (
        run["final"] == (1500.0 + 2160.0) / 2 and run["games"] == 2 and run["fallback"] and run["resumed_at"] == [860]
    )
    assert (
        "no episode ended in the last 10% of steps (resumed at 860: the games in flight were lost); "
        "scoring the 2 that ended in the 10% of steps up to its last one, at step 850"
    ) in capsys.readouterr().err
    # a run with games in its window is scored on all of them, without the fallback
    write_fake_tb_run(tmp_path, "Phoenix-v5", 1, "hadamax", [(100, 1.0), (900, 3.0), (950, 5.0)], total=1000)
    out = tmp_path / "report"
    ar.main([str(tmp_path), "--returns", "training", "--out", str(out), "--resamples", "10"])
    runs = {r["game"]: r for r in json.loads((out / "summary.json").read_text())["runs"]}
    assert {k: runs["NameThisGame"][k] for k in ("score", "games", "fallback", "resumed_at")} == {
        "score": 1830.0,
        "games": 2,
        "fallback": True,
        "resumed_at": [860],
    }
    assert {k: runs["Phoenix"][k] for k in ("score", "games", "fallback", "resumed_at")} == {
        "score": 4.0,
        "games": 2,
        "fallback": False,
        "resumed_at": [],
    }


def test_each_script_is_scored_on_the_returns_its_reference_reports(tmp_path, capsys):
    """PQN on its eval envs (purejaxql's test envs), the DQN family on its training games (CleanRL's curves);
    --returns picks one for all, and the report's first line says which was scored."""
    write_fake_tb_run(tmp_path, "Pong-v5", 1, "nature", [(950, 5.0)], eval_points=[(960, 9.0)], script="dqn_hadamax.py")
    write_fake_tb_run(tmp_path, "Pong-v5", 1, "nature", [(950, 1.0)], eval_points=[(960, 3.0)], script="pqn_hadamax.py")
    write_fake_tb_run(tmp_path, "Pong-v5", 2, "nature", [(950, 7.0)], script="c51_hadamax.py")
    finals = lambda returns: {r["label"]: r["final"] for r in ar.read_runs(tmp_path, returns)}  # noqa: E731
    assert finals("reference") == {"dqn_hadamax_nature": 5.0, "pqn_hadamax_nature": 3.0, "c51_hadamax_nature": 7.0}
    assert finals("training") == {"dqn_hadamax_nature": 5.0, "pqn_hadamax_nature": 1.0, "c51_hadamax_nature": 7.0}
    assert finals("eval") == {"dqn_hadamax_nature": 9.0, "pqn_hadamax_nature": 3.0}  # C51 logged no eval returns
    assert "c51_hadamax__2" in capsys.readouterr().err
    line = ar.returns_line(ar.read_runs(tmp_path))
    assert line == (
        "scored: c51_hadamax_nature: charts/episodic_return (training games); dqn_hadamax_nature: "
        "charts/episodic_return (training games); pqn_hadamax_nature: eval/episodic_return (eval envs)"
    )
    out = subprocess.run(
        [sys.executable, TOOLS / "atari_report.py", tmp_path, "--returns", "training"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.startswith("scored: c51_hadamax_nature: charts/episodic_return (training games); ")
    assert "eval/episodic_return" not in out.splitlines()[0]


# ---------------------------------------------------------------- sweep

FAKE_SCRIPT = '''
"""Stands in for a training script: same flags, same outputs, final return = 100 * seed."""
import argparse, json, os, sys, time
from pathlib import Path
from tensorboard.summary.writer.event_file_writer import EventFileWriter
from tensorboard.compat.proto import event_pb2, summary_pb2

p = argparse.ArgumentParser()
p.add_argument("--env-id"); p.add_argument("--seed", type=int); p.add_argument("--encoder")
p.add_argument("--exp-name", default="fake_agent"); p.add_argument("--total-timesteps", type=int, default=100)
p.add_argument("--resume")
args = p.parse_args()
with open(CALLS, "a") as f:
    f.write(f"{os.getcwd()} {' '.join(sys.argv[1:])}\\n")
try:
    Path(FAIL_ONCE).unlink()  # only one run can win this, even with parallel workers
    raise SystemExit("simulated crash")
except FileNotFoundError:
    pass
if args.resume:  # like the scripts: the checkpoint gives the settings and the run folder
    run, args = Path(args.resume).parent, argparse.Namespace(**json.loads(Path(args.resume).read_text()))
else:
    run = Path("runs") / f"{args.env_id.replace('ALE/', '')}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run.mkdir(parents=True)
    (run / "args.json").write_text(json.dumps(vars(args)))
    try:
        Path(CRASH_AFTER_CHECKPOINT).unlink()
        (run / "checkpoint.pt").write_text(json.dumps(vars(args)))
        print(f"checkpoint saved to {run / 'checkpoint.pt'} at step {args.total_timesteps // 2:,}", flush=True)
        raise SystemExit("simulated crash after a checkpoint")
    except FileNotFoundError:
        pass
writer = EventFileWriter(str(run))
for step, value in [(0, 0.0), (args.total_timesteps, 100.0 * args.seed)]:
    summary = summary_pb2.Summary(value=[summary_pb2.Summary.Value(tag="charts/episodic_return", simple_value=value)])
    writer.add_event(event_pb2.Event(wall_time=time.time(), step=step, summary=summary))
writer.close()
'''


@pytest.fixture
def fake_script(tmp_path):
    path = tmp_path / "fake_agent.py"
    calls, fail_once = tmp_path / "calls.txt", tmp_path / "fail_once"
    path.write_text(
        f"CALLS, FAIL_ONCE = {str(calls)!r}, {str(fail_once)!r}\n"
        f"CRASH_AFTER_CHECKPOINT = {str(tmp_path / 'crash_after_checkpoint')!r}\n" + textwrap.dedent(FAKE_SCRIPT)
    )
    return path, calls, fail_once


def sweep(tmp_path, *args, check=True):
    cmd = [sys.executable, str(TOOLS / "sweep.py"), *map(str, args)]
    result = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True)
    assert not check or result.returncode == 0, result.stdout + result.stderr
    return result


def test_sweep_local_resume_and_collect(tmp_path, fake_script):
    script, calls, fail_once = fake_script
    grid = [
        "--name",
        "s",
        "--scripts",
        script,
        "--games",
        "Pong,CartPole-v1",
        "--seeds",
        1,
        2,
        "--workers",
        2,
        "--",
        "--total-timesteps",
        50,
    ]
    fail_once.touch()  # the first run to start crashes, and leaves no marker
    assert sweep(tmp_path, *grid, check=False).returncode == 1
    markers = sorted((tmp_path / "sweeps" / "s").glob("*/done.json"))
    assert len(markers) == 3 and len(calls.read_text().splitlines()) == 4
    done = json.loads(markers[0].read_text())
    assert done["final_score"] == 100.0 * done["seed"] and done["label"] == "fake_agent_hadamax"
    assert Path(done["tb_run"]).parent == Path(done["run_dir"]) / "runs"
    assert done["extra"] == ["--total-timesteps", "50"]

    out = sweep(tmp_path, *grid).stdout  # resume: only the crashed run runs again
    assert "4 runs, 3 already done, 1 to run" in out
    assert len(calls.read_text().splitlines()) == 5
    mtimes = {m: m.stat().st_mtime_ns for m in markers}
    assert "0 to run" in sweep(tmp_path, *grid).stdout
    assert len(calls.read_text().splitlines()) == 5
    assert all(m.stat().st_mtime_ns == t for m, t in mtimes.items())
    # other extra flags are another run, in another folder
    assert "4 runs, 0 already done, 4 to run" in sweep(tmp_path, "--dry-run", *grid[:-1], 60).stdout

    out = sweep(tmp_path, "collect", tmp_path / "sweeps" / "s", "--csv-out", tmp_path / "scores.csv").stdout
    assert "4 finished runs" in out
    with open(tmp_path / "scores.csv") as f:
        rows = {r["game"]: r for r in csv.DictReader(f)}
    assert rows == {
        "CartPole": {"game": "CartPole", "fake_agent_hadamax": "150.0"},
        "Pong": {"game": "Pong", "fake_agent_hadamax": "150.0"},
    }
    # atari_report reads the sweep folder's TensorBoard runs directly, to the same table
    assert ar.runs_to_scores(ar.read_runs(tmp_path / "sweeps" / "s")) == {
        "fake_agent_hadamax": {"CartPole": [100.0, 200.0], "Pong": [100.0, 200.0]}
    }


def test_a_run_that_another_process_trains_is_refused_in_one_line(tmp_path, fake_script):
    """Two sweeps (or two jobs) on one run folder would train into one TensorBoard run: the second refuses."""
    import fcntl

    script, calls, _ = fake_script
    grid = ["--name", "s", "--scripts", script, "--games", "Pong", "--", "--total-timesteps", 50]
    (run_dir,) = [Path(line.split()[1]) for line in sweep(tmp_path, "--dry-run", *grid).stdout.splitlines()[1:]]
    run_dir.mkdir(parents=True)
    with open(run_dir / "train.lock", "w") as held:  # as a sweep training this run holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        refused = sweep(tmp_path, *grid, check=False)
    assert refused.returncode == 1 and not calls.exists()
    (line,) = refused.stderr.splitlines()
    assert line == f"FAILED {run_dir.name}: another process trains this run now ({run_dir / 'train.lock'})"
    assert "1 to run" in sweep(tmp_path, *grid).stdout and len(calls.read_text().splitlines()) == 1


def test_sweep_resumes_a_run_from_its_checkpoint(tmp_path, fake_script):
    script, calls, _ = fake_script
    grid = ["--name", "r", "--scripts", script, "--games", "CartPole-v1", "--seeds", 2, "--", "--total-timesteps", 70]
    (tmp_path / "crash_after_checkpoint").touch()
    first = sweep(tmp_path, *grid, check=False)
    assert first.returncode == 1
    (run_dir,) = (tmp_path / "sweeps" / "r").iterdir()
    log = run_dir / "log.txt"
    assert (
        first.stderr.strip() == f"FAILED {run_dir.name} exited with 1: simulated crash after a checkpoint (log: {log})"
    )
    (checkpoint,) = run_dir.glob("runs/*/checkpoint.pt")

    sweep(tmp_path, *grid)
    assert calls.read_text().splitlines()[-1] == f"{run_dir} --resume {checkpoint.relative_to(run_dir)}"
    done = json.loads((run_dir / "done.json").read_text())
    assert Path(done["tb_run"]) == checkpoint.parent and done["final_score"] == 200.0
    assert [ln.split(" ")[1] for ln in log.read_text().splitlines() if ln.startswith("sweep.py:")] == [
        "starting",
        "resuming",
    ]


def run_crashed_after_its_checkpoint(tmp_path, script, name, seed, steps):
    """A sweep of one fake run that crashed after its checkpoint: (its grid, its run folder, its checkpoint)."""
    grid = [
        "--name",
        name,
        "--scripts",
        script,
        "--games",
        "CartPole-v1",
        "--seeds",
        seed,
        "--",
        "--total-timesteps",
        steps,
    ]
    (tmp_path / "crash_after_checkpoint").touch()
    assert sweep(tmp_path, *grid, check=False).returncode == 1
    (run_dir,) = (tmp_path / "sweeps" / name).iterdir()
    (checkpoint,) = run_dir.glob("runs/*/checkpoint.pt")
    return grid, run_dir, checkpoint


def test_carry_packs_a_run_at_its_checkpoint_and_a_sweep_on_another_machine_resumes_from_it(tmp_path, fake_script):
    import tarfile

    import sweep as sw

    script, calls, _ = fake_script
    grid, run_dir, checkpoint = run_crashed_after_its_checkpoint(tmp_path, script, "k", 3, 4000)
    (checkpoint.parent / "fake_agent.pt").write_text("a final model: not carried")
    carry_dir = tmp_path / "carry"
    out = sweep(tmp_path, "carry", tmp_path / "sweeps" / "k", carry_dir).stdout
    archive = carry_dir / f"{run_dir.name}.tar.xz"
    assert f"packed at step 2,000 into {archive}" in out
    with tarfile.open(archive) as tar:
        names = tar.getnames()
    tb = checkpoint.parent.relative_to(run_dir)
    # the log first (read for the step without unpacking the rest), then the checkpoint before the events
    assert names[:2] == ["log.txt", str(tb / "checkpoint.pt")] and str(tb / "fake_agent.pt") not in names
    assert sorted(names) == sorted(
        str(p.relative_to(run_dir))
        for p in run_dir.rglob("*")
        if p.is_file() and p.name not in ("fake_agent.pt", "train.lock")  # the model and the lock stay behind
    )
    assert sw.archived_step(archive) == 2000
    mtime = archive.stat().st_mtime_ns
    assert (
        "holds its checkpoint at step 2,000 already"
        in sweep(tmp_path, "carry", tmp_path / "sweeps" / "k", carry_dir).stdout
    )
    assert archive.stat().st_mtime_ns == mtime

    (tmp_path / "sweeps").rename(tmp_path / "lost_machine")  # a new machine: only the committed archive is left
    out = sweep(tmp_path, *grid[:-3], "--carry", carry_dir, *grid[-3:]).stdout
    assert f"restored from {archive} at step 2,000 (the sweep folder's: 0)" in out
    assert calls.read_text().splitlines()[-1] == f"{run_dir} --resume {checkpoint.relative_to(run_dir)}"
    assert json.loads((run_dir / "done.json").read_text())["final_score"] == 300.0
    log = (run_dir / "log.txt").read_text().splitlines()
    assert [ln.split(" ")[1] for ln in log if ln.startswith("sweep.py:")] == ["starting", "restored", "resuming"]
    assert not archive.exists()  # the run is done: nothing left to carry
    assert (
        "no checkpoint" not in out
        and "nothing to carry" not in sweep(tmp_path, "carry", tmp_path / "sweeps" / "k", carry_dir).stdout
    )


def test_a_sweep_keeps_its_own_checkpoint_where_it_is_later_than_the_carried_one(tmp_path, fake_script):
    script, calls, _ = fake_script
    grid, run_dir, checkpoint = run_crashed_after_its_checkpoint(tmp_path, script, "m", 1, 600)
    sweep(tmp_path, "carry", tmp_path / "sweeps" / "m", tmp_path / "carry")
    archive = tmp_path / "carry" / f"{run_dir.name}.tar.xz"
    checkpoint.write_text(checkpoint.read_text())  # the same machine went on to a later checkpoint
    with open(run_dir / "log.txt", "a") as log:
        log.write(f"checkpoint saved to {checkpoint.relative_to(run_dir)} at step 450\n")
    out = sweep(tmp_path, *grid[:-3], "--carry", tmp_path / "carry", *grid[-3:]).stdout
    assert "restored" not in out and "restored" not in (run_dir / "log.txt").read_text()
    assert calls.read_text().splitlines()[-1] == f"{run_dir} --resume {checkpoint.relative_to(run_dir)}"
    assert (run_dir / "done.json").exists() and not archive.exists()


def test_carry_helpers_read_the_last_checkpoint_step_and_restore_a_packed_run(tmp_path):
    import sweep as sw

    run_dir = tmp_path / "sweeps" / "run"
    (run_dir / "runs" / "tb").mkdir(parents=True)
    (run_dir / "runs" / "tb" / "checkpoint.pt").write_text("carried")
    (run_dir / "log.txt").write_text("checkpoint saved to runs/tb/checkpoint.pt at step 1,228,800\nstep 1,300,000\n")
    sw.pack_run(run_dir, tmp_path / "carry" / "run.tar.xz")
    assert sw.archived_step(tmp_path / "carry" / "run.tar.xz") == 1_228_800
    assert sw.local_checkpoint_step(run_dir) == 1_228_800
    (run_dir / "runs" / "tb" / "checkpoint.pt").unlink()  # a log's checkpoint line counts only beside a checkpoint
    assert sw.local_checkpoint_step(run_dir) == 0
    assert (
        sw.checkpoint_step(
            "step 4,096/500,000\ncheckpoint saved to x at step 50,000\ncheckpoint saved to x at step 102,400\n"
        )
        == 102_400
        and sw.checkpoint_step("") == 0
    )
    sw.restore_run(tmp_path / "carry" / "run.tar.xz", run_dir)
    assert (run_dir / "runs" / "tb" / "checkpoint.pt").read_text() == "carried"
    assert (run_dir / "log.txt").read_text().splitlines()[-1].startswith("sweep.py: restored from ")


def test_sweep_results_copies_each_finished_run_without_its_checkpoint(tmp_path, fake_script):
    import sweep as sw

    script, calls, _ = fake_script
    grid = ["--name", "c", "--scripts", script, "--games", "CartPole-v1", "--seeds", 1, 2]
    flags = ["--", "--total-timesteps", 80]
    (tmp_path / "crash_after_checkpoint").touch()  # one run crashes after its checkpoint, then resumes
    assert sweep(tmp_path, *grid, "--results", tmp_path / "results", *flags, check=False).returncode == 1
    assert len(list((tmp_path / "results").iterdir())) == 1  # the run that finished, at once
    sweep(tmp_path, *grid, "--results", tmp_path / "results", *flags)
    runs = sorted((tmp_path / "sweeps" / "c").iterdir())
    assert sorted(d.name for d in (tmp_path / "results").iterdir()) == [d.name for d in runs]
    for run_dir in runs:
        copy = tmp_path / "results" / run_dir.name
        done = json.loads((copy / "done.json").read_text())
        assert done == json.loads((run_dir / "done.json").read_text())
        assert len(done["load_avg_start"]) == 3 and len(done["load_avg_end"]) == 3 and done["wall_s"] >= 0
        assert done["wall_s"] == pytest.approx(sum(a["wall_s"] for a in done["attempts"]), abs=0.11)
        assert set(done["machine"]) == {"cpu", "model", "cores", "flags"} and done["machine"]["cores"] >= 1
        assert done["steal_share"] is None or 0 <= done["steal_share"] <= 1
        starts = [line for line in (run_dir / "log.txt").read_text().splitlines() if line.startswith("sweep.py: ")]
        assert starts and all(line.endswith(" on " + sw.describe(done["machine"])) for line in starts)  # each attempt's
        tb_name = Path(done["tb_run"]).name
        assert sorted(f.name for f in (copy / tb_name).iterdir()) == sorted(
            f.name for f in Path(done["tb_run"]).iterdir() if f.suffix != ".pt"
        )
        assert not list(copy.rglob("*.pt")) and (copy / "log.txt").read_text() == (run_dir / "log.txt").read_text()
    assert any(
        Path(done["tb_run"], "checkpoint.pt").exists()
        for done in (json.loads((d / "done.json").read_text()) for d in runs)
    )  # there was a checkpoint to leave out
    # runs finished before --results was given are copied when it is
    sweep(tmp_path, *grid, "--results", tmp_path / "later", *flags)
    assert sorted(d.name for d in (tmp_path / "later").iterdir()) == [d.name for d in runs]
    assert ar.runs_to_scores(ar.read_runs(tmp_path / "later")) == {"fake_agent_hadamax": {"CartPole": [100.0, 200.0]}}
    # collect scores the copies from their own TensorBoard files once the sweep folder is gone (another machine)
    (tmp_path / "sweeps").rename(tmp_path / "elsewhere")
    # and the sweep, run again on that machine, trains none of them twice: the committed copies mark them done
    n_calls = len(calls.read_text().splitlines())
    assert "2 runs, 2 already done, 0 to run" in sweep(tmp_path, *grid, "--results", tmp_path / "later", *flags).stdout
    assert len(calls.read_text().splitlines()) == n_calls and not (tmp_path / "sweeps" / "c").exists()
    out = sweep(
        tmp_path, "collect", tmp_path / "later", "--returns", "training", "--csv-out", tmp_path / "t.csv"
    ).stdout
    assert "2 finished runs" in out and "scored on their training returns" in out
    with open(tmp_path / "t.csv") as f:
        assert list(csv.DictReader(f)) == [{"game": "CartPole", "fake_agent_hadamax": "150.0"}]
    # the fake runs made no final evaluation: one line that says so, no traceback
    failed = sweep(tmp_path, "collect", tmp_path / "later", "--returns", "final", check=False)
    assert failed.returncode == 1 and failed.stderr.startswith("error: ") and "--save-model" in failed.stderr
    assert "Traceback" not in failed.stderr


def test_machine_names_the_cpu_and_the_instruction_sets_that_set_its_speed(tmp_path):
    """A run's wall time means little without its machine: the first processor's name and which of AVX2, AVX-512,
    AVX512-BF16 and AMX-BF16 it has, read from /proc/cpuinfo (only whole flags count: avx512f is not avx512_bf16)."""
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\ncpu family\t: 25\nmodel\t\t: 17\nmodel name\t: AMD EPYC 9R14\n"
        "flags\t\t: fpu sse2 avx2 avx512f avx512bw\n\n"
        "processor\t: 1\ncpu family\t: 6\nmodel\t\t: 143\nmodel name\t: other\nflags\t\t: amx_bf16\n"
    )
    import sweep as sw

    host = sw.machine(str(cpuinfo))
    assert host["cpu"] == "AMD EPYC 9R14" and host["flags"] == ["avx2", "avx512f"] and host["cores"] >= 1
    assert host["model"] == "family 25 model 17"  # the first processor's, as its name and flags
    assert sw.describe(host) == f"AMD EPYC 9R14 (family 25 model 17; avx2, avx512f), {host['cores']} cores"
    missing = sw.machine(str(tmp_path / "missing"))
    assert missing["flags"] == [] and missing["model"] is None
    # a record written before the model numbers were kept (done.json of 2026-12-21) reads as it did
    assert sw.describe({"cpu": "AMD EPYC", "cores": 2, "flags": ["avx2"]}) == "AMD EPYC (avx2), 2 cores"


def test_steal_share_is_the_hypervisors_part_of_the_cpu_time_between_two_samples(tmp_path):
    """/proc/stat's first line: user nice system idle iowait irq softirq steal guest guest_nice (jiffies). Between
    the two samples below 1,000 jiffies passed, 400 of them stolen: 0.4. Guest time is inside user, not added."""
    import sweep as sw

    stat = tmp_path / "stat"
    stat.write_text("cpu  1000 0 100 500 0 0 0 400 50 0\ncpu0 1 2 3\n")
    first = sw.cpu_jiffies(str(stat))
    assert first == (400, 2000)
    stat.write_text("cpu  1300 0 150 750 0 0 0 800 70 0\n")
    assert sw.steal_share(first, sw.cpu_jiffies(str(stat))) == 0.4
    assert sw.cpu_jiffies(str(tmp_path / "missing")) is None and sw.steal_share(None, first) is None
    assert sw.steal_share(first, first) is None  # no time passed: no share


def test_attempt_spans_time_each_event_file_and_leave_out_the_gaps(tmp_path):
    """A run killed and resumed writes one event file per attempt; its wall time is the sum of their spans,
    not the span from the first event to the last (which would count the hours between attempts)."""
    import time

    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.record_writer import RecordWriter

    import sweep as sw

    base = 1_797_000_000.0
    attempts = {
        "events.out.tfevents.1.a": (0.0, 100.0, 400.0),  # the writer's first event, then two scalars
        "events.out.tfevents.2.b": (5000.0, 5010.0, 5600.0),
    }  # resumed long after the first ended
    for name, offsets in attempts.items():
        with open(tmp_path / name, "wb") as f:
            writer = RecordWriter(f)
            writer.write(Event(wall_time=base + offsets[0], file_version="brain.Event:2").SerializeToString())
            for step, offset in enumerate(offsets[1:]):
                value = Summary(value=[Summary.Value(tag="charts/SPS", simple_value=1.0)])
                writer.write(Event(wall_time=base + offset, step=step, summary=value).SerializeToString())
    spans = sw.attempt_spans(tmp_path)
    utc = [time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(base + t)) for t in (0.0, 400.0, 5000.0, 5600.0)]
    assert spans == [
        {"start": utc[0], "end": utc[1], "wall_s": 400.0},
        {"start": utc[2], "end": utc[3], "wall_s": 600.0},
    ]
    assert sum(s["wall_s"] for s in spans) == 1000.0  # not 5600: the gap between the attempts is left out
    assert sw.attempt_spans(tmp_path / "nothing") == []


def test_last_line_skips_blank_and_box_drawing_lines(tmp_path):
    import sweep as sw

    log = tmp_path / "log.txt"
    log.write_text("training...\n╭─ Unrecognized options ─╮\n│ Unrecognized options: --num-steps, 8 │\n╰────────╯\n\n")
    assert sw.last_line(log) == "Unrecognized options: --num-steps, 8"
    log.write_text("")
    assert sw.last_line(log) == "(empty log)"


@pytest.mark.parametrize(
    "error, line",
    [
        (
            "Job (task=0) failed during processing with trace:\n----------------------\n"
            "Traceback (most recent call last):\n"
            '  File "sweep.py", line 120, in run_one\n'
            "RuntimeError: r1 exited with 1: error: bad flag. (log: /s/r1/log.txt)\n\n"
            "----------------------\nYou can check full logs with 'job.stderr(0)'",
            "r1 (job 7_1) exited with 1: error: bad flag. (log: /s/r1/log.txt)",
        ),
        (
            "Traceback (most recent call last):\n"
            "submitit.core.utils.UncompletedJobError: Job not requeued because: timed-out too many times.",
            "r1 (job 7_1): submitit.core.utils.UncompletedJobError: "
            "Job not requeued because: timed-out too many times.",
        ),
        (
            "Job 7_1 (task: 0) with path /s/7_1_0_result.pkl\nhas not produced any output (state: CANCELLED)",
            "r1 (job 7_1): Job 7_1 (task: 0) with path /s/7_1_0_result.pkl",
        ),
    ],
)
def test_a_failed_job_is_reported_in_one_line(error, line):
    import sweep as sw

    assert sw.job_error({"run_id": "r1"}, "7_1", error) == line


SINFO = """cpu*|2|24105|(null)
gpu|32|256000|gpu:a100:4(S:0-1),shard:8
gpu|64+|512000+|gpu:a100:2,gpu:v100:2
"""


@pytest.mark.parametrize(
    "flags, why",
    [
        ([], None),
        (
            ["--cpus-per-task", "3"],
            "no node of the default partition has --cpus-per-task 3, --mem-gb 1 and --gpus-per-node 0 "
            "for one run (its largest: 2 CPUs, 23 GB, 0 GPUs); ask for what a node has",
        ),
        (
            ["--gpus-per-node", "1"],
            "no node of the default partition has --cpus-per-task 1, --mem-gb 1 and --gpus-per-node 1",
        ),
        (["--slurm-partition", "gpu", "--gpus-per-node", "4", "--cpus-per-task", "64", "--mem-gb", "500"], None),
        (
            ["--slurm-partition", "gpu", "--gpus-per-node", "4", "--cpus-per-task", "65"],
            "(its largest: 64 CPUs, 500 GB, 4 GPUs)",
        ),
        (["--slurm-partition", "gpu", "--gpus-per-node", "5"], "no node of partition gpu has"),
        (["--slurm-partition", "debug"], "partition debug has no nodes (sinfo lists: cpu*, gpu)"),
    ],
)
def test_a_request_is_checked_against_the_nodes_of_its_partition(flags, why):
    import argparse

    import sweep as sw

    p = argparse.ArgumentParser()
    p.add_argument("--cpus-per-task", type=int, default=1)
    p.add_argument("--mem-gb", type=int, default=1)
    p.add_argument("--gpus-per-node", type=int, default=0)
    p.add_argument("--slurm-partition")
    found = sw.unfit_request(p.parse_args(flags), SINFO)
    assert found == why if why is None else why in found


def test_sweep_presets_and_run_ids(tmp_path, fake_script):
    script = fake_script[0]
    grid = ["--name", "p", "--scripts", script, "--games", "atari10", "--seeds", 1, 2, 3]
    grid += ["--encoders", "hadamax", "nature", "--dry-run"]
    out = sweep(tmp_path, *grid).stdout
    assert "60 runs, 0 already done, 60 to run" in out
    assert "--env-id Phoenix-v5 --seed 3 --encoder nature" in out
    out2 = sweep(tmp_path, *grid).stdout
    assert out == out2  # deterministic run ids and order
    assert "57 runs" in sweep(tmp_path, "--name", "p", "--scripts", script, "--games", "atari57", "--dry-run").stdout


def test_sweep_submitit_local(tmp_path, fake_script):
    script, calls, _ = fake_script
    grid = [
        "--name",
        "sub",
        "--scripts",
        script,
        "--games",
        "Breakout",
        "--seeds",
        1,
        3,
        "--launcher",
        "submitit-local",
        "--timeout-min",
        5,
    ]
    sweep(tmp_path, *grid)
    finals = sorted(json.loads(m.read_text())["final_score"] for m in (tmp_path / "sweeps" / "sub").glob("*/done.json"))
    assert finals == [100.0, 300.0]
    assert "0 to run" in sweep(tmp_path, *grid).stdout
    assert len(calls.read_text().splitlines()) == 2


@pytest.mark.skipif(not (REPO / "pqn_hadamax.py").exists(), reason="pqn_hadamax.py not written yet")
def test_sweep_with_pqn_hadamax_on_cartpole(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # two runs share the 2 cores; spare them oversubscription
    sweep(
        tmp_path,
        "--name",
        "cp",
        "--games",
        "CartPole-v1",
        "--seeds",
        1,
        2,
        "--workers",
        2,
        "--",
        "--total-timesteps",
        2048,
        "--num-envs",
        4,
        "--num-steps",
        8,
    )
    done = [json.loads(m.read_text()) for m in sorted((tmp_path / "sweeps" / "cp").glob("*/done.json"))]
    assert [d["seed"] for d in done] == [1, 2]
    assert all(d["label"] == "pqn_hadamax_hadamax" and d["score_tag"] == ar.EVAL_TAG for d in done)
    # each done.json carries its run's provenance: one start each, this checkout's commit and torch
    torch_version = importlib.metadata.version("torch")
    assert all(len(d["provenance"]) == 1 and d["provenance"][0]["torch"] == torch_version for d in done)
    sweep(tmp_path, "collect", tmp_path / "sweeps" / "cp", "--csv-out", tmp_path / "cp.csv")
    scores = ar.read_scores_csv(tmp_path / "cp.csv")
    assert scores["pqn_hadamax_hadamax"]["CartPole"][0] == pytest.approx(np.mean([d["final_score"] for d in done]))
    assert scores["pqn_hadamax_hadamax"]["CartPole"][0] >= 8  # a CartPole game lasts at least 8 steps


def test_the_report_names_the_runs_of_each_commit_when_they_differ(tmp_path, capsys):
    """Runs whose provenance (provenance.jsonl, else args.json) names more than one commit, or a tree with changes,
    are listed by commit; one clean commit, or runs that recorded none, give no line."""
    root = tmp_path / "runs"
    root.mkdir()
    for seed in (1, 2, 3):
        write_fake_tb_run(root, "Pong-v5", seed, "hadamax", [(900, 1.0), (1000, 3.0)])
    a, b, c = sorted(root.iterdir())
    assert ar.commits_line(ar.read_runs(root)) is None  # none recorded
    start = {"git_commit": "a" * 40, "git_dirty": False}
    for run in (a, b, c):
        (run / "provenance.jsonl").write_text(json.dumps(start | {"step": 0}) + "\n")
    assert ar.commits_line(ar.read_runs(root)) is None  # one clean commit
    with open(c / "provenance.jsonl", "a") as f:  # resumed on other code, with changes
        f.write(json.dumps({"git_commit": "b" * 40, "git_dirty": True, "step": 500}) + "\n")
    (b / "provenance.jsonl").unlink()  # args.json's record instead
    args = json.loads((b / "args.json").read_text())
    (b / "args.json").write_text(json.dumps(args | {"provenance": {"git_commit": "not a git checkout"}}))
    runs = {Path(r["path"]).name: r for r in ar.read_runs(root)}
    assert runs[c.name]["commits"] == ["a" * 12, "b" * 12 + "+dirty"]
    line = ar.commits_line(list(runs.values()))
    assert line == (
        f"warning: the runs come from 3 versions of the code: {'a' * 12}: {a.name}, {c.name}; "
        f"{'b' * 12}+dirty: {c.name}; not a git checkout: {b.name}"
    )
    ar.main([str(root)])
    assert line in capsys.readouterr().out
