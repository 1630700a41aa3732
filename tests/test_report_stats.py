"""Tests of tools/atari_report.py's interval estimates (stratified bootstrap, probability of improvement),
checked against exact enumerations of every resample and hand-computed values, and of --returns final; and
that the Atari-3 tables (docs/results.md's of the runs, the README's of the report) hold what the committed
runs under results/runs/atari3 do."""

import functools
import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
sys.path.insert(0, str(TOOLS))
from test_tools import fake_runs, figures, is_png, write_fake_tb_run  # noqa: E402,F401  (fixtures reused)

import atari_report as ar  # noqa: E402


def raw(game, z):
    """The raw score of normalized score z."""
    random, human = ar.RANDOM_HUMAN[game]
    return random + z * (human - random)


def brute_iqm(values):
    """Peel off the minimum and the maximum floor(n/4) times, average the rest."""
    x = sorted(values)
    k = len(x) // 4
    return sum(x[k : len(x) - k]) / (len(x) - 2 * k)


def brute_atari3(means):
    f = sum(c * math.log10(1 + max(0.0, 100 * means[g])) for g, c in ar.ATARI3.items())
    return 10**f - 1


# 3 games x 2 seeds, per-run Z; chosen so that the statistics take many distinct values
RUNS = {"BattleZone": [0.3, 1.7], "NameThisGame": [0.9, 2.6], "Phoenix": [-0.1, 1.2]}


def exact_distribution(runs, statistic):
    """Every stratified resample of `runs` (each game's n runs drawn with replacement: n^n ordered draws per
    game, all games independent, every joint draw equally likely) -> the statistic of each, one per draw."""
    games = list(runs)
    per_game = [list(itertools.product(runs[g], repeat=len(runs[g]))) for g in games]
    return np.array([statistic(dict(zip(games, draw))) for draw in itertools.product(*per_game)])


STATISTICS = {
    "mean_hns": lambda d: np.mean([np.mean(v) for v in d.values()]),
    "median_hns": lambda d: np.median([np.mean(v) for v in d.values()]),
    "iqm_hns": lambda d: brute_iqm([x for v in d.values() for x in v]),
    "atari3_pct": lambda d: brute_atari3({g: np.mean(v) for g, v in d.items()}),
}


def ks_distance(sample, exact):
    """Largest gap between the empirical CDFs of `sample` and of `exact`, at every atom of `exact`. The two
    compute a statistic in different orders (a mean over an axis, a mean of a tuple), so one atom can come
    out a few ulps apart; each CDF is read just above the atom (a relative 1e-9), and every sample value
    must lie that close to an atom."""
    atoms = np.unique(exact)
    above = atoms + 1e-9 * np.maximum(1.0, np.abs(atoms))
    nearest = np.abs(sample[:, None] - atoms[None, :]).min(axis=1)
    assert (nearest <= 1e-9 * np.maximum(1.0, np.abs(sample))).all(), "a replicate that no resample gives"
    cdf = lambda x: np.searchsorted(np.sort(x), above, side="right") / len(x)  # noqa: E731
    return np.abs(cdf(sample) - cdf(exact)).max()


@pytest.mark.parametrize("metric", list(STATISTICS))
def test_bootstrap_distribution_matches_exact_enumeration(metric):
    """4^3 = 64 equally likely joint resamples; 4000 bootstrap replicates must follow their distribution
    (the KS distance of 4000 draws is below 0.03 with probability > 0.99; a non-stratified or
    without-replacement bootstrap is far off)."""
    runs = {g: np.array(v) for g, v in RUNS.items()}
    exact = exact_distribution(RUNS, STATISTICS[metric])
    reps = ar.bootstrap_replicates(runs, resamples=4000, seed=1)[metric]
    assert len(reps) == 4000
    assert ks_distance(reps, exact) < 0.03
    # the percentile interval lies between the exact distribution's 1st-4th and 96th-99th percentiles
    lo, hi = ar.percentile_interval(reps)
    assert np.quantile(exact, 0.01) <= lo <= np.quantile(exact, 0.04)
    assert np.quantile(exact, 0.96) <= hi <= np.quantile(exact, 0.99)


def test_two_games_two_seeds_atoms():
    """2 games x 2 seeds: 16 joint resamples, each of probability 1/16; the frequency of every mean-HNS
    and IQM value matches its exact probability within 0.02 (4 standard errors at 4000 replicates)."""
    runs = {"Pong": [0.0, 1.0], "Breakout": [2.0, 6.0]}
    for metric in ("mean_hns", "iqm_hns"):
        exact = exact_distribution(runs, STATISTICS[metric])
        assert len(exact) == 16
        reps = ar.bootstrap_replicates({g: np.array(v) for g, v in runs.items()}, 4000, seed=3)[metric]
        values, counts = np.unique(np.round(exact, 9), return_counts=True)
        got = np.round(reps, 9)
        assert set(np.unique(got)) <= set(values)
        for v, c in zip(values, counts):
            assert abs((got == v).mean() - c / 16) < 0.02, (metric, v)
    # e.g. the mean HNS is (m_Pong + m_Breakout) / 2 with m in {a, (a+b)/2, b} at 1/4, 1/2, 1/4:
    # 0.5 * (0 + 2) = 1.0 only when both games draw their lower run twice: 1/16
    reps = ar.bootstrap_replicates({g: np.array(v) for g, v in runs.items()}, 4000, seed=3)["mean_hns"]
    assert abs((np.round(reps, 9) == 1.0).mean() - 1 / 16) < 0.02


def test_resample_statistics_are_aggregates_of_the_resample():
    """resample_metrics on the data itself (one 'resample' = the runs) gives aggregate()'s numbers."""
    rng = np.random.default_rng(0)
    scores = {"a": {g: list(raw(g, rng.lognormal(size=int(rng.integers(1, 5))))) for g in ar.ATARI10}}
    scores["a"]["Pong"] = [raw("Pong", 0.4)]
    point = ar.aggregate(scores)["a"]
    runs = ar.run_z(scores["a"])
    once = ar.resample_metrics({g: x[None, :] for g, x in runs.items()})
    for m in ar.INTERVAL_METRICS:
        assert once[m][0] == pytest.approx(point[m]), m


def test_fixed_seed_reproduces_the_interval_and_another_seed_moves_it():
    rng = np.random.default_rng(5)
    scores = {"a": {g: list(raw(g, rng.normal(1, 0.5, size=5))) for g in ar.ATARI10}}
    first = ar.interval_estimates(scores, resamples=1000, seed=7)["a"]
    assert first == ar.interval_estimates(scores, resamples=1000, seed=7)["a"]
    other = ar.interval_estimates(scores, resamples=1000, seed=8)["a"]
    assert all(first[m] != other[m] for m in ar.INTERVAL_METRICS)
    point = ar.aggregate(scores)["a"]
    for m in ar.INTERVAL_METRICS:  # each interval holds its point estimate
        assert first[m][0] <= point[m] <= first[m][1], m


def test_one_run_per_game_has_no_interval():
    scores = ar.read_scores_csv(TOOLS / "paper_200M_scores.csv")
    assert all(v is None for iv in ar.interval_estimates(scores, 200).values() for v in iv.values())
    est = ar.improvement_estimate(scores, "hadamax_pqn", "pqn", 200)
    assert est["ci"] is None and est["num_games"] == 57 and 0 < est["probability"] < 1


def test_probability_of_improvement_by_hand_with_ties():
    # Pong: x = [1, 2], y = [1, 3]; pairs (1,1) tie 0.5, (1,3) 0, (2,1) 1, (2,3) 0 -> 1.5 / 4 = 0.375
    # Breakout: x = [5], y = [2, 5, 7]; pairs (5,2) 1, (5,5) tie 0.5, (5,7) 0 -> 1.5 / 3 = 0.5
    # Alien only in x: left out. P = (0.375 + 0.5) / 2 = 0.4375
    x = {"Pong": [1, 2], "Breakout": [5], "Alien": [9]}
    y = {"Pong": [1, 3], "Breakout": [2, 5, 7]}
    assert ar.probability_of_improvement(x, y) == pytest.approx(0.4375)
    assert ar.probability_of_improvement(y, x) == pytest.approx(1 - 0.4375)  # P(X>Y) + P(Y>X) = 1 with ties halved
    assert ar.probability_of_improvement({"Pong": [4, 4]}, {"Pong": [4]}) == 0.5


def test_probability_of_improvement_bootstrap_matches_exact_enumeration():
    """One game, x = [0, 2], y = [1, 2]: each side's 4 ordered resamples independently, 16 equally likely;
    P of each by the pair formula; 4000 replicates follow that distribution."""
    x, y = [0.0, 2.0], [1.0, 2.0]
    exact = []
    for xs in itertools.product(x, repeat=2):
        for ys in itertools.product(y, repeat=2):
            exact.append(np.mean([(a > b) + 0.5 * (a == b) for a in xs for b in ys]))
    reps = ar.improvement_replicates({"Pong": x}, {"Pong": y}, resamples=4000, seed=2)
    assert ks_distance(reps, np.array(exact)) < 0.03


def test_a_dominating_agent_has_probability_one_and_interval_one():
    rng = np.random.default_rng(0)
    low = {g: list(raw(g, rng.uniform(0, 1, size=3))) for g in ar.ATARI3}
    high = {g: list(raw(g, rng.uniform(2, 3, size=4))) for g in ar.ATARI3}
    est = ar.improvement_estimate({"high": high, "low": low}, "high", "low", resamples=500)
    assert est["probability"] == 1.0 and est["ci"] == [1.0, 1.0] and est["num_games"] == 3
    est = ar.improvement_estimate({"high": high, "low": low}, "low", "high", resamples=500)
    assert est["probability"] == 0.0 and est["ci"] == [0.0, 0.0]


def test_csv_with_a_seed_column(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("game,seed,a,b\nPong,1,1.0,2.0\nPong,2,3.0,\nBreakout,1,5.0,6.0\n")
    assert ar.read_scores_csv(path) == {
        "a": {"Pong": [1.0, 3.0], "Breakout": [5.0]},
        "b": {"Pong": [2.0], "Breakout": [6.0]},
    }
    ar.write_scores_csv(ar.read_scores_csv(path), tmp_path / "t.csv", per_seed=True)
    assert ar.read_scores_csv(tmp_path / "t.csv") == ar.read_scores_csv(path)
    # the existing format still reads as before: one value per game
    assert ar.read_scores_csv(TOOLS / "paper_200M_scores.csv")["pqn"]["Pong"] == [21.0]


def test_runs_are_ordered_by_seed_and_a_row_without_one_seed_gets_its_index(tmp_path):
    runs = [{"label": "a", "game": "Pong", "seed": seed, "final": float(seed)} for seed in (10, 2, 1)]
    runs.append({"label": "b", "game": "Pong", "seed": 3, "final": 30.0})
    scores = ar.runs_to_scores(runs)
    assert scores == {"a": {"Pong": [1.0, 2.0, 10.0]}, "b": {"Pong": [30.0]}}  # 2 before 10
    ar.write_scores_csv(scores, tmp_path / "r.csv", per_seed=True, seeds=ar.runs_to_scores(runs, "seed"))
    # row 0 pairs a's seed 1 with b's seed 3: no one seed, so its index; rows 1, 2 hold a's seeds alone
    assert (tmp_path / "r.csv").read_text().splitlines() == [
        "game,seed,a,b",
        "Pong,0,1.0,30.0",
        "Pong,2,2.0,",
        "Pong,10,10.0,",
    ]


def test_seed_band_matches_exact_enumeration():
    """4 seeds, one bin: the 4^4 = 256 resamples' means; the band's ends lie at the exact 1.5-3.5% and
    96.5-98.5% quantiles, strictly inside min..max (the old band)."""
    seeds = np.array([[0.0], [1.0], [3.0], [10.0]])
    exact = np.array([np.mean(s) for s in itertools.product(seeds[:, 0], repeat=4)])
    lo, hi = ar.seed_interval(seeds, resamples=4000, rng=np.random.default_rng(0))
    assert np.quantile(exact, 0.015) <= lo[0] <= np.quantile(exact, 0.035)
    assert np.quantile(exact, 0.965) <= hi[0] <= np.quantile(exact, 0.985)
    assert 0 < lo[0] and hi[0] < 10


def test_per_game_interval_matches_exact_enumeration_and_is_none_for_one_run():
    """A game of 4 runs: the 4^4 = 256 equally likely resamples' means; the interval's ends lie between the
    exact 1.5-3.5% and 96.5-98.5% quantiles (4 runs, not 3: with 27 resamples the extremes alone hold 3.7%)."""
    runs = [100.0, 400.0, 1600.0, 6400.0]
    exact = np.array([np.mean(r) for r in itertools.product(runs, repeat=4)])
    scores = {"a": {"Pong": runs, "Breakout": [5.0]}, "b": {"Pong": [1.0, 1.0]}}
    ci = ar.per_game_intervals(scores, resamples=20000, seed=0)
    lo, hi = ci["a"]["Pong"]
    assert np.quantile(exact, 0.015) <= lo <= np.quantile(exact, 0.035)
    assert np.quantile(exact, 0.965) <= hi <= np.quantile(exact, 0.985)
    assert ci["a"]["Breakout"] is None and ci["b"]["Pong"] == [1.0, 1.0]
    assert ar.per_game_intervals(scores, resamples=500, seed=3) == ar.per_game_intervals(scores, resamples=500, seed=3)
    # a game's interval depends on its runs alone: not on the agent's other games or the report's other agents
    # (50 resamples of 6 distinct runs, so that another stream of draws would move the ends)
    many = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0]
    alone = ar.per_game_intervals({"a": {"Pong": many}}, resamples=50, seed=0)["a"]["Pong"]
    crowded = {"c": {"Alien": [1.0, 9.0]}, "a": {"Asterix": [2.0, 3.0], "Pong": many}}
    assert ar.per_game_intervals(crowded, resamples=50, seed=0)["a"]["Pong"] == alone
    assert ar.per_game_intervals({"a": {"Pong": many}}, resamples=50, seed=1)["a"]["Pong"] != alone
    table = ar.per_game_table(scores, ci).splitlines()
    assert table[0] == "| game | random | human | a (runs) | b (runs) |"
    assert table[2] == "| Breakout | 1.7 | 30.5 | 5.0 (1) | - |"
    assert table[3] == f"| Pong | -20.7 | 14.6 | 2,125.0 [{lo:,.1f}, {hi:,.1f}] (4) | 1.0 [1.0, 1.0] (2) |"


def test_learning_curve_band_is_the_seed_interval(fake_runs, figures):  # noqa: F811
    runs = [r for r in ar.read_runs(fake_runs) if r["game"] == "Pong"]
    ar.plot_curves(runs, Path(os.devnull), bins=4, resamples=300, seed=4)
    (ax,) = figures[0].axes
    (band,) = ax.collections  # the 2-seed agent only; the 1-seed agent has no band
    hadamax = sorted((r for r in runs if r["label"] == "pqn_hadamax_hadamax"), key=lambda r: r["seed"])
    edges = np.linspace(0, min(r["steps"].max() for r in hadamax), 5)
    curves = ar.normalize("Pong", np.array([ar._binned(r["steps"], r["values"], edges) for r in hadamax]))
    lo, hi = ar.seed_interval(curves, 300, np.random.default_rng(4))
    ys = band.get_paths()[0].vertices[:, 1]
    assert ys.min() == pytest.approx(lo.min()) and ys.max() == pytest.approx(hi.max())
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "pqn_hadamax_hadamax (2 seeds)" in labels and "pqn_hadamax_nature (1 seed)" in labels


def test_cli_writes_intervals_plots_and_json(fake_runs, tmp_path):  # noqa: F811
    cmd = [
        sys.executable,
        TOOLS / "atari_report.py",
        fake_runs,
        "--out",
        tmp_path,
        "--resamples",
        "300",
        "--bootstrap-seed",
        "3",
        "--csv-runs-out",
        tmp_path / "runs.csv",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert ar.read_scores_csv(tmp_path / "runs.csv") == ar.runs_to_scores(ar.read_runs(fake_runs))
    # the seed column holds the runs' seeds: Pong's first row pairs both agents' seed 1
    rows = [line.split(",")[:2] for line in (tmp_path / "runs.csv").read_text().splitlines()[1:]]
    assert rows == [["CartPole", "1"], ["Pong", "1"], ["Pong", "2"]]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["bootstrap"] == {
        "confidence": 0.95,
        "method": "percentile",
        "resamples": 300,
        "seed": 3,
        "resampling": "stratified: the runs of each game, with replacement",
    }
    had = summary["intervals"]["pqn_hadamax_hadamax"]
    point = summary["summary"]["pqn_hadamax_hadamax"]
    for m in ("median_hns", "mean_hns", "iqm_hns"):
        assert had[m][0] <= point[m] <= had[m][1] and had[m][0] < had[m][1]
    assert had["atari10_pct"] is None and had["atari3_pct"] is None  # no Atari-3 games in the folder
    assert all(v is None for v in summary["intervals"]["pqn_hadamax_nature"].values())  # one run
    pong = summary["per_game"]["pqn_hadamax_hadamax"]["Pong"]
    assert pong["mean"] == 15.0 and pong["runs"] == 2 and pong["ci"][0] >= 10.0 and pong["ci"][1] <= 20.0
    assert summary["per_game"]["pqn_hadamax_nature"]["Pong"] == {"mean": -4.0, "ci": None, "runs": 1}
    assert "| Pong | -20.7 | 14.6 | " in out
    poi = summary["probability_of_improvement"]
    assert poi["a"] == "pqn_hadamax_hadamax" and poi["b"] == "pqn_hadamax_nature" and poi["num_games"] == 1
    assert poi["probability"] == 1.0 and poi["ci"] == [1.0, 1.0]  # 10 and 20 both beat -4
    median, (lo, hi) = point["median_hns"], had["median_hns"]
    assert f"| pqn_hadamax_hadamax | 1 | {median:.2f} [{lo:.2f}, {hi:.2f}] |" in out
    assert "P(pqn_hadamax_hadamax > pqn_hadamax_nature) = 1.00 [1.00, 1.00] over 1 games" in out
    for png in [
        "intervals.png",
        "probability_of_improvement_pqn_hadamax_hadamax_vs_pqn_hadamax_nature.png",
        "learning_curves.png",
    ]:
        assert is_png(tmp_path / png), png
    again = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    assert again == out  # the default seed is fixed: the same report each time


def test_returns_final_reads_eval_json(tmp_path, capsys):
    write_fake_tb_run(tmp_path, "Pong-v5", 1, "nature", [(500, 1.0), (950, 5.0)], script="dqn_hadamax.py")
    write_fake_tb_run(tmp_path, "Pong-v5", 2, "nature", [(950, 7.0)], script="dqn_hadamax.py")
    write_fake_tb_run(tmp_path, "Pong-v5", 3, "nature", [(950, 8.0)], script="dqn_hadamax.py")
    with_eval, logged_only, without = sorted(tmp_path.iterdir())
    (with_eval / "eval.json").write_text(json.dumps({"episodic_returns": [10.0, 20.0, 0.0], "mean": 10.0}))
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(logged_only))  # no eval.json, the final evaluation logged only
    for i, score in enumerate([3.0, 4.0]):
        writer.add_scalar(ar.FINAL_TAG, score, i)
    writer.close()
    runs = ar.read_runs(tmp_path, "final")
    assert {r["seed"]: r["final"] for r in runs} == {1: 10.0, 2: 3.5}
    assert "__3__" in capsys.readouterr().err and without.name.startswith("Pong-v5__dqn_hadamax__3")
    assert [list(r["steps"]) for r in sorted(runs, key=lambda r: r["seed"])] == [[500, 950], [950]]  # curves kept
    assert {r["final"] for r in ar.read_runs(tmp_path, "training")} == {5.0, 7.0, 8.0}  # unchanged
    assert (
        ar.returns_line(runs) == "scored: dqn_hadamax_nature: eval/final_episodic_return (final evaluation, eval.json)"
    )
    out = subprocess.run(
        [sys.executable, TOOLS / "atari_report.py", tmp_path, "--returns", "final", "--resamples", "200"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.startswith("scored: dqn_hadamax_nature: eval/final_episodic_return (final evaluation, eval.json)")


SUPERSCRIPTS = str.maketrans("", "", "⁰¹²³⁴⁵⁶⁷⁸⁹")


def results_table_rows(page: Path, header: str) -> dict[tuple, list[str]]:
    """{(game, encoder, seed): its cells, footnote marks dropped} of the Markdown table under `header`."""
    lines = page.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip().translate(SUPERSCRIPTS).strip() for c in line.strip("|").split("|")]
        rows[(cells[0], cells[1], int(cells[2]))] = cells[3:]
    return rows


def test_the_atari3_runs_table_is_the_committed_runs():
    """docs/results.md's table of the Atari-3 runs says what each committed run under results/runs/atari3
    holds, to its printed precision: a run without its row, a row without its run, or a score, wall time or
    load copied wrong fails."""
    rows = results_table_rows(REPO / "docs/results.md", "| game | encoder | seed | final evaluation")
    run_dirs = sorted((REPO / "results/runs/atari3").iterdir())
    assert run_dirs and len(rows) == len(run_dirs)
    number = lambda cell: float(cell.replace(",", ""))  # noqa: E731
    for run_dir in run_dirs:
        done = json.loads((run_dir / "done.json").read_text())
        key = (done["game"], done["encoder"], done["seed"])
        assert key in rows, f"{run_dir.name} has no row"
        final_cell, training_cell, wall_cell, load_cell, random_human_cell = rows[key]
        tb_run = next(p.parent for p in run_dir.rglob("events.out.tfevents.*"))
        final = ar.read_run(tb_run, "final")
        assert final["games"] == 30 and number(final_cell) == round(final["final"], 1), key
        assert number(training_cell) == round(ar.read_run(tb_run, "training")["final"], 1), key
        wall, unit = wall_cell.split()
        assert float(wall) == round(done["wall_s"] / {"min": 60, "h": 3600}[unit], 1), key
        assert load_cell == f"{done['load_avg_start'][0]:.1f} / {done['load_avg_end'][0]:.1f}", key
        assert random_human_cell == "{:,.0f} / {:,.0f}".format(*ar.RANDOM_HUMAN[done["game"]]), key


def test_the_readme_atari3_table_is_the_report_of_the_committed_runs():
    """The README's Atari-3 table is what tools/atari_report.py computes from results/runs/atari3 with its
    defaults (2,000 resamples, seed 0): per game and encoder the mean over seeds [95% interval] (no interval
    with one run), the Atari-3 estimate [interval] and P(Hadamax > Nature) [interval], for --returns final
    and --returns training; and each game's random and human scores."""
    header = "| game | random / human | Hadamax-PQN | Nature-PQN | Hadamax, training | Nature, training |"
    lines = (REPO / "README.md").read_text().splitlines()
    start = lines.index(header)
    table = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        table[cells[0]] = cells[1:]
    agents = ("pqn_hadamax_hadamax", "pqn_hadamax_nature")

    def cell(mean, ci, digits=0):
        return f"{mean:,.{digits}f}" + (f" [{ci[0]:,.{digits}f}, {ci[1]:,.{digits}f}]" if ci else "")

    expected = {game: ["{:,.0f} / {:,.0f}".format(*ar.RANDOM_HUMAN[game])] for game in ar.ATARI3}
    expected["Atari-3 estimate (%)"], expected["P(Hadamax > Nature)"] = [""], [""]
    for returns in ("final", "training"):
        scores = ar.runs_to_scores(ar.read_runs(REPO / "results/runs/atari3", returns))
        assert set(scores) == set(agents) and all(set(scores[a]) == set(ar.ATARI3) for a in agents)
        game_ci, summary, ci = ar.per_game_intervals(scores), ar.aggregate(scores), ar.interval_estimates(scores)
        for agent in agents:
            for game in ar.ATARI3:
                expected[game].append(cell(np.mean(scores[agent][game]), game_ci[agent][game]))
            expected["Atari-3 estimate (%)"].append(cell(summary[agent]["atari3_pct"], ci[agent]["atari3_pct"]))
        poi = ar.improvement_estimate(scores, *agents)
        expected["P(Hadamax > Nature)"] += [cell(poi["probability"], poi["ci"], 2), ""]
    assert table == expected


def test_ablations_are_agents_of_their_own_and_several_pairs_are_compared(tmp_path):
    """Issue 44's report: the Hadamax ablations of one script are labelled by their switches, and repeated
    --compare pairs each get P(A > B) with its interval (by hand: Mann-Whitney over the 3 x 3 runs of the one
    game), a plot each and one plot of all."""
    runs = tmp_path / "runs"
    runs.mkdir()
    finals = {
        "nature": ([1000.0, 2000.0, 6000.0], {"encoder": "nature"}),
        "hadamax": ([7000.0, 8000.0, 9000.0], {}),
        "hadamax-no-maxpool": ([3000.0, 4000.0, 5000.0], {"maxpool": False}),
        "hadamax-no-hadamard": ([5500.0, 6500.0, 7500.0], {"hadamard": False}),
        "hadamax-relu": ([6000.0, 8500.0, 9500.0], {"activation": "relu"}),
    }
    for name, (scores, switches) in finals.items():
        encoder, extra = switches.get("encoder", "hadamax"), {k: v for k, v in switches.items() if k != "encoder"}
        for seed, score in enumerate(scores, 1):
            write_fake_tb_run(runs, "Phoenix-v5", seed, encoder, [(1000, score)], **extra)
    found = {r["label"] for r in ar.read_runs(runs)}
    assert found == {f"pqn_hadamax_{name}" for name in finals}
    pairs = [("hadamax-no-maxpool", "nature"), ("hadamax", "hadamax-no-maxpool"), ("hadamax", "hadamax-relu")]
    cmd = [sys.executable, TOOLS / "atari_report.py", runs, "--out", tmp_path / "report", "--resamples", "200"]
    for a, b in pairs:
        cmd += ["--compare", f"pqn_hadamax_{a}", f"pqn_hadamax_{b}"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout

    def by_hand(a, b):
        x, y = finals[a][0], finals[b][0]
        return sum((i > j) + 0.5 * (i == j) for i in x for j in y) / (len(x) * len(y))

    assert [by_hand(*pair) for pair in pairs] == [6 / 9, 1.0, 4 / 9]
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    listed = summary["probabilities_of_improvement"]
    assert [(e["a"], e["b"]) for e in listed] == [(f"pqn_hadamax_{a}", f"pqn_hadamax_{b}") for a, b in pairs]
    for est, pair in zip(listed, pairs):
        assert est["probability"] == pytest.approx(by_hand(*pair)) and est["num_games"] == 1
        assert est["ci"][0] <= est["probability"] <= est["ci"][1]
        line = f"P(pqn_hadamax_{pair[0]} > pqn_hadamax_{pair[1]}) = {by_hand(*pair):.2f} ["
        assert line in out, line
    assert summary["probability_of_improvement"] == listed[0]
    for a, b in pairs:
        assert is_png(tmp_path / "report" / f"probability_of_improvement_pqn_hadamax_{a}_vs_pqn_hadamax_{b}.png")
    assert is_png(tmp_path / "report" / "probabilities_of_improvement.png")
    assert is_png(tmp_path / "report" / "learning_curves.png")
    bad = subprocess.run([*cmd[:3], "--compare", "pqn_hadamax_hadamax", "nobody"], capture_output=True, text=True)
    assert bad.returncode == 1 and bad.stderr.splitlines()[-1].startswith(
        "--compare pqn_hadamax_hadamax nobody: agents"
    )


def test_runs_of_different_lengths_are_cut_at_one_step_and_scored_by_their_last_games(tmp_path, capsys):
    """--max-step cuts a run's curve and its score's window; --last-games scores the mean of the last games up
    to there (the scripts' return(100)); a final evaluation stays the run's own, with a warning."""
    long_run = [(100 * i, float(i)) for i in range(1, 31)]  # games ending at steps 100..3000 scoring 1..30
    write_fake_tb_run(tmp_path, "Breakout-v5", 1, "nature", long_run, total=3000, script="dqn_hadamax.py")
    write_fake_tb_run(tmp_path, "Breakout-v5", 1, "hadamax", long_run[:20], total=2000, script="c51_hadamax.py")
    runs = {r["label"]: r for r in ar.read_runs(tmp_path, "training", max_step=2000)}
    assert list(runs["dqn_hadamax_nature"]["steps"]) == [100 * i for i in range(1, 21)]
    assert runs["dqn_hadamax_nature"]["final"] == 19.0  # the 10% window: steps 1800, 1900, 2000
    runs = {r["label"]: r for r in ar.read_runs(tmp_path, "training", max_step=2000, last_games=5)}
    assert {label: (r["final"], r["games"]) for label, r in runs.items()} == {
        "dqn_hadamax_nature": (18.0, 5),  # games 16..20
        "c51_hadamax_hadamax": (18.0, 5),
    }
    assert ar.read_runs(tmp_path, "training", last_games=100)[0]["games"] in (20, 30)  # fewer games than asked
    assert {r["final"] for r in ar.read_runs(tmp_path, "training", max_step=250, last_games=100)} == {1.5}
    with pytest.raises(ValueError, match="no game"):
        ar.read_run(next(tmp_path.iterdir()), "training", max_step=50)
    dqn_run = next(p for p in tmp_path.iterdir() if "dqn_hadamax" in p.name)
    (dqn_run / "eval.json").write_text(json.dumps({"episodic_returns": [7.0, 9.0]}))
    capsys.readouterr()
    final = ar.read_run(dqn_run, "final", max_step=2000)
    assert (
        final["final"] == 8.0 and "final evaluation is at step 3,000, after --max-step 2,000" in capsys.readouterr().err
    )
    out = subprocess.run(
        [sys.executable, TOOLS / "atari_report.py", tmp_path, "--returns", "training", "--max-step", "2000"]
        + ["--last-games", "5", "--resamples", "10"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "18" in out
    bad = subprocess.run(
        [sys.executable, TOOLS / "atari_report.py", tmp_path, "--last-games", "0"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "--last-games must be 1 or more" in bad.stderr


def test_several_runs_folders_are_read_as_one(tmp_path):
    """Runs kept in two results folders (two sweeps) make one report; a CSV goes alone."""
    first, second = tmp_path / "dqn", tmp_path / "c51"
    first.mkdir(), second.mkdir()
    write_fake_tb_run(first, "Breakout-v5", 1, "nature", [(900, 3.0), (1000, 5.0)], script="dqn_hadamax.py")
    write_fake_tb_run(second, "Breakout-v5", 1, "nature", [(950, 9.0)], script="c51_hadamax.py")
    out = tmp_path / "report"
    cmd = [sys.executable, TOOLS / "atari_report.py", first, second, "--returns", "training", "--resamples", "10"]
    subprocess.run(cmd + ["--out", out], capture_output=True, text=True, check=True)
    runs = json.loads((out / "summary.json").read_text())["runs"]
    assert {(r["agent"], r["score"]) for r in runs} == {("dqn_hadamax_nature", 4.0), ("c51_hadamax_nature", 9.0)}
    assert is_png(out / "learning_curves.png")
    csv = tmp_path / "scores.csv"
    csv.write_text("game,a\nBreakout,3\n")
    bad = subprocess.run(cmd[:2] + [csv, first], capture_output=True, text=True)
    assert bad.returncode == 2 and "one scores CSV, or one or more folders" in bad.stderr


def test_the_dqn_family_table_is_the_report_of_the_committed_runs():
    """docs/results.md's DQN-family table at 200k steps says what the committed Breakout runs hold: the mean of
    the last 100 training games that ended by step 200k (atari_report's --max-step 200000 --last-games 100) and
    the mean of the final evaluation's games (their number beside it), to the printed precision; a row that
    names no number says the run was not made, and there is then no committed run of that script and encoder."""
    lines = (REPO / "docs/results.md").read_text().splitlines()
    start = lines.index(
        "| script | encoder | last 100 training games at 200k | final evaluation | wall time | machine, load |"
    )
    rows = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[(cells[0].strip("`"), cells[1].split()[0])] = cells[2:]
    assert len(rows) == 6
    runs = [
        r
        for folder in ("breakout_dqn_300k", "breakout_200k")
        for r in ar.read_runs(REPO / "results/runs" / folder, "training", max_step=200_000, last_games=100)
    ]
    made = set()
    for r in runs:
        args = json.loads((Path(r["path"]) / "args.json").read_text())
        key = (args["script"], args["encoder"])
        made.add(key)
        training_cell, final_cell = rows[key][:2]
        assert r["games"] == 100 and float(training_cell) == round(r["final"], 1), key
        final = ar.read_run(Path(r["path"]), "final")
        assert final_cell.startswith(f"{final['final']:.1f} ({final['games']} games"), key
    for key, cells in rows.items():
        assert (key in made) == (cells[0] != "not run"), key


ABLATION_AGENTS = {  # the README's and docs/results.md's names of issue 44's encoders: atari_report's labels
    "Hadamax": "pqn_hadamax_hadamax",
    "`--no-maxpool`": "pqn_hadamax_hadamax-no-maxpool",
    "`--no-hadamard`": "pqn_hadamax_hadamax-no-hadamard",
    "`--activation relu`": "pqn_hadamax_hadamax-relu",
    "Nature CNN": "pqn_hadamax_nature",
}


@functools.cache  # both tests read the same 21 runs twice
def ablation_report(returns: str):
    """The report docs/results.md's command makes of the Atari-3 Phoenix runs and results/runs/atari3_ablation:
    {agent: [scores in seed order]} and {agent: the 95% interval of their mean or None}, on Phoenix."""
    runs = [
        r
        for folder in ("atari3", "atari3_ablation")
        for r in ar.read_runs(REPO / "results/runs" / folder, returns)
        if r["game"] == "Phoenix"
    ]
    scores = ar.runs_to_scores(runs)
    intervals = ar.per_game_intervals(scores)
    return {a: s["Phoenix"] for a, s in scores.items()}, {a: i["Phoenix"] for a, i in intervals.items()}


def test_the_readme_ablation_table_is_the_report_of_the_committed_runs():
    """The README's ablation table (and docs/results.md's, to one decimal) is what tools/atari_report.py computes
    from the committed Phoenix runs (its defaults: 2,000 resamples, seed 0): per encoder the number of seeds and
    the mean greedy and training score [95% interval]; a variant not run yet has a row that says so and no
    committed run."""
    (finals, final_ci), (trainings, training_ci) = ablation_report("final"), ablation_report("training")
    assert set(finals) == set(trainings) and set(finals) <= set(ABLATION_AGENTS.values())
    # the README's table, and docs/results.md's with one more digit (its probability columns aside)
    for page, digits in (("README.md", 0), ("docs/results.md", 1)):
        header = "| encoder | seeds | greedy, 30 games | training, last 10% |"
        lines = (REPO / page).read_text().splitlines()
        start = next(i for i, line in enumerate(lines) if line.startswith(header))
        rows = {}
        for line in lines[start + 2 :]:
            if not line.startswith("|"):
                break
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:4]
        assert list(rows) == list(ABLATION_AGENTS), page

        def cell(scores, ci):
            return f"{np.mean(scores):,.{digits}f}" + (f" [{ci[0]:,.{digits}f}, {ci[1]:,.{digits}f}]" if ci else "")

        for name, agent in ABLATION_AGENTS.items():
            if agent not in finals:
                assert rows[name] == ["0", "not run yet", ""], (page, name)
                continue
            assert len(finals[agent]) == len(trainings[agent]), agent
            expected = [str(len(finals[agent])), cell(finals[agent], final_ci[agent])]
            assert rows[name] == [*expected, cell(trainings[agent], training_ci[agent])], (page, name)


def test_the_ablation_runs_table_is_the_committed_runs():
    """docs/results.md's table of the ablation runs says what each run under results/runs/atari3_ablation holds,
    to its printed precision (greedy and training score, wall time, load at start and end), and its mean rows
    are the report's mean [95% interval] over each variant's seeds."""
    header = "| variant | seed | final evaluation (30 games, epsilon 0) |"
    lines = (REPO / "docs/results.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows, means = {}, {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0].endswith(", mean [95% interval]"):
            means[cells[0].removesuffix(", mean [95% interval]")] = cells[1:4]
        else:
            rows[(cells[0], int(cells[1]))] = cells[2:]
    run_dirs = sorted((REPO / "results/runs/atari3_ablation").iterdir())
    assert run_dirs and len(rows) == len(run_dirs)
    names = {agent: name for name, agent in ABLATION_AGENTS.items()}
    number = lambda cell: float(cell.replace(",", ""))  # noqa: E731
    for run_dir in run_dirs:
        done = json.loads((run_dir / "done.json").read_text())
        key = (names[done["label"]], done["seed"])
        assert key in rows, f"{run_dir.name} has no row"
        final_cell, training_cell, wall_cell, machine_load_cell = rows[key]
        tb_run = next(p.parent for p in run_dir.rglob("events.out.tfevents.*"))
        final = ar.read_run(tb_run, "final")
        assert final["games"] == 30 and number(final_cell) == round(final["final"], 1), key
        assert number(training_cell) == round(ar.read_run(tb_run, "training")["final"], 1), key
        assert wall_cell == f"{done['wall_s'] / 3600:.1f} h", key
        load = machine_load_cell.rsplit(", ", 1)[1]
        assert load == f"{done['load_avg_start'][0]:.1f} / {done['load_avg_end'][0]:.1f}", key
    (finals, final_ci), (trainings, training_ci) = ablation_report("final"), ablation_report("training")

    def cell(scores, ci):
        return f"{np.mean(scores):,.1f}" + (f" [{ci[0]:,.1f}, {ci[1]:,.1f}]" if ci else "")

    variants = {names[json.loads((d / "done.json").read_text())["label"]] for d in run_dirs}
    assert set(means) == variants
    for name in variants:
        agent = ABLATION_AGENTS[name]
        seeds = sorted(s for (n, s) in rows if n == name)
        seeds_cell = (
            f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else ", ".join(map(str, seeds))
        )
        expected = [seeds_cell, cell(finals[agent], final_ci[agent]), cell(trainings[agent], training_ci[agent])]
        assert means[name] == expected, name
