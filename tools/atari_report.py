"""Human-normalized Atari report: aggregates with 95% bootstrap intervals, Atari-10/Atari-3 estimates,
the probability of improvement and plots.

    python tools/atari_report.py SCORES.csv [--out DIR] [--compare A B] [--csv-out FILE] [--resamples N]
    python tools/atari_report.py RUNS_DIR [RUNS_DIR ...] [--out DIR] [--compare A B] [--csv-out FILE] [--returns final]

SCORES.csv has one row per game and one column per agent (raw game scores; an empty cell means the
agent has no score for that game), e.g. `tools/paper_200M_scores.csv`. With a second column named
`seed` it has one row per game and seed instead (`game,seed,A,B`; a game's rows repeat, one per run;
an empty cell means that agent has no run in that row; the seed values only label rows, agents are not
paired by them). `--csv-runs-out FILE` writes this format from a runs folder, a game's runs in the order
of their seeds (the seed column holds a row's seed where all its runs share it, else the row's index).
RUNS_DIR is any folder containing TensorBoard runs written by the training scripts
(`runs/{env}__{exp_name}__{seed}__{time}/` with an `args.json` beside the event file); it is searched
recursively, so a sweep folder works too; several folders give the runs of all of them.

Metrics (paper appendix, SPEC section 4), per agent:
- Z = (score - random) / (human - random) with this folder's `atari57_random_human.csv`. A game's
  score is the mean over its seeds. Games missing from that table (CartPole, ...) are left out of
  every aggregate but still appear in --csv-out and in the learning curves (raw returns).
- median / mean HNS: over games of the per-game Z.
- IQM: mean of the middle 50% (the lowest and highest floor(n/4) values dropped, as
  scipy.stats.trim_mean(x, 0.25) and rliable do) of the per-run Z, i.e. over seeds x games; from a
  CSV there is one value per game.
- Atari-10 / Atari-3: the Aitchison et al. estimates of the 57-game median, from Z in percent:
  phi_i = log10(1 + max(0, Z_i)), f = sum_i c_i phi_i, estimate = 10^f - 1 (a percent). Undefined
  (shown as "-") unless the agent has every game of the subset.
- > human: number of games with Z > 1.

Intervals (Agarwal et al., 2021, "Deep RL at the Edge of the Statistical Precipice", as rliable computes
them): each of median, mean, IQM, Atari-10 and Atari-3 is printed with its 95% interval, `2.31 [1.90, 2.75]`.
- Stratified bootstrap: a resample draws, within each game, as many runs as the game has, with
  replacement (games are kept, never resampled); the metric is computed from the resample exactly as
  from the data (per-game means over the drawn seeds, then their median, mean or Atari-3/10 estimate;
  IQM over all drawn runs). --resamples N of them (default 2000) from numpy's default_rng(--bootstrap-seed)
  (default 0: the same report each time).
- Per game, below the aggregate table: the mean raw score over the game's runs with the same percentile
  interval of that mean (its runs resampled with replacement), the number of runs, and the game's random
  and human scores.
- Percentile intervals (rliable's default method): the 2.5% and 97.5% quantiles of the resampled metric.
  No bias correction; with few seeds the interval is narrower than the uncertainty it should reflect.
- An agent with one run per game (a CSV of means, like the paper's table) has none: every resample is
  the data itself, so the interval would be the point; it is reported as n/a (no brackets, null in
  summary.json). Games with one run among games with several simply contribute no spread.
- Probability of improvement P(A > B), A, B from --compare, else the first two agents (--compare may be
  repeated: each pair gets its line and its plots, and probabilities_of_improvement.png shows all): for each game m
  both have (with random/human scores), P(A_m > B_m) = the mean over all N x K pairs (i, j) of their
  runs of [a_i > b_j] + 0.5 [a_i == b_j] (Mann-Whitney U / NK); P(A > B) is the mean over those games.
  Its interval: the same percentile bootstrap, A's and B's runs resampled independently within each game.
  No interval when every common game has one run of each.

Plots and files written by --out DIR:
- score_profile.png: fraction of games with Z > tau for tau from 0 to the best Z (at least 1,
  at most 8), one line per agent.
- intervals.png: one panel per metric (those some agent has), one row per agent: the point estimate (|)
  and its 95% interval (bar).
- probability_of_improvement_A_vs_B.png: P(A > B) and its interval on [0, 1], 0.5 dashed; with several
  --compare pairs, probabilities_of_improvement.png: every pair's, one row each, in their order.
- improvement_A_vs_B.png: per-game improvement of A over B, 100 * (Z_A - Z_B) / |Z_B| percent
  (|Z_B| floored at 0.01), sorted, on a symlog axis; A, B from --compare, else the first two agents.
- Agents of a runs folder are `{exp_name}_{encoder}`, Hadamax with the ablation switches that differ from
  its defaults appended (`pqn_hadamax_hadamax-no-maxpool`, `-no-hadamard`, `-relu`, `-depth5`).
- learning_curves.png (runs folders only): one panel per game, every agent on it, return (Z when the
  game has random/human scores, raw otherwise) against agent steps, the mean over seeds; band = the 95%
  bootstrap interval of that mean over seeds at each step bin (seeds resampled with replacement,
  --resamples from --bootstrap-seed, percentile method; no band with one seed); the legend gives each
  agent's number of seeds. With --raw the returns stay game scores, and the game's random and human
  scores are drawn as dashed lines. A dotted line marks each step where a run was resumed from a
  checkpoint (the first step of each of its event files after the first): Atari games in flight at a
  kill are lost, so the returns dip there for about one game length, as at the start of a run.
- summary.json: "summary" (the table's point estimates), "intervals" ({agent: {metric: [lo, hi] or
  null}} for median_hns, iqm_hns, mean_hns, atari10_pct, atari3_pct), "bootstrap" (confidence, method,
  resamples, seed, resampling), "probability_of_improvement" ({a, b, probability, ci, num_games} or
  null), per-game Z ("normalized"), per-game raw means ("raw_mean") and "per_game" ({agent: {game: {mean,
  ci, runs}}}: the per-game table below the aggregate one, the mean raw score over a game's runs with
  the 95% percentile bootstrap interval of that mean, its runs resampled with replacement; null with
  one run); "runs" (one entry per run: agent, game, seed, score, "games" (how many games the score
  averages), "fallback" (true where the window moved back, see below), "resumed_at", path; empty for
  a scores CSV).

A run's final score is the mean of its returns over the last 10% of training steps (steps >=
0.9 * total_timesteps from args.json, or of the largest logged step without it). Which returns,
`--returns`:
- reference (default): the ones the script's reference program reports. PQN: the eval envs'
  (`eval/episodic_return`, purejaxql's test envs, greedy by default); DQN, C51, Rainbow: the training
  games' (`charts/episodic_return`, as CleanRL's published curves). A PQN run without eval envs falls
  back to its training games, with a warning.
- training: `charts/episodic_return`, whole-game unclipped scores of the training envs (exploring).
- eval: `eval/episodic_return`, the eval envs played at --eval-epsilon beside training.
- final: the run's final evaluation instead of the last 10%: the mean of the --eval-episodes games that
  --save-model plays after training, from the run folder's `eval.json` ("episodic_returns"), else from
  its logged `eval/final_episodic_return`. A run without either is skipped with a warning, and so is the
  folder of an --eval-model evaluation (args.json has eval_model: it evaluates another run's model). The
  learning curves still show the reference returns.
The report's first line names the returns scored for each agent. If no episode ended inside that
window, the window moves back to end at the last logged episode (the same width, 10% of the training
steps) and a warning says so: a resumed Atari run loses its games in flight, so a game longer than the
steps left after the resume ends nowhere in the last 10%, and the window before the resume scores the
policy a little earlier on several games rather than on its last one alone. The agent label of a run is
`{exp_name}_{encoder}` from its args.json, so one script run with two encoders gives two agents.
Runs of different lengths at one budget: `--max-step N` cuts every run's returns (its curve and its score's
window) after agent step N, and `--last-games K` scores each run by the mean of its last K games up to there
instead of the 10% window (`--max-step 200000 --last-games 100 --returns training`: the scripts' return(100)
at step 200k). A final evaluation cannot be cut: with --returns final it stays the one at the run's end.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RANDOM_HUMAN_CSV = HERE / "atari57_random_human.csv"

# Aitchison et al. (2023) subset weights, as listed in the paper's appendix.
ATARI10 = {
    "Amidar": 0.0825,
    "Bowling": 0.0559,
    "Frostbite": 0.0691,
    "KungFuMaster": 0.0986,
    "Riverraid": 0.0486,
    "BattleZone": 0.1888,
    "DoubleDunk": 0.0852,
    "NameThisGame": 0.1287,
    "Phoenix": 0.1643,
    "Qbert": 0.0592,
}
ATARI3 = {"BattleZone": 0.3706, "NameThisGame": 0.5133, "Phoenix": 0.1015}

EVAL_TAG, TRAIN_TAG = "eval/episodic_return", "charts/episodic_return"
FINAL_TAG = "eval/final_episodic_return"  # --save-model's final evaluation, also in runs/{run_name}/eval.json
TAG_NAMES = {EVAL_TAG: "eval envs", TRAIN_TAG: "training games", FINAL_TAG: "final evaluation, eval.json"}
# The returns each script's reference program reports (purejaxql's test envs; CleanRL's training games).
REFERENCE_TAG = {
    "pqn_hadamax.py": EVAL_TAG,
    "dqn_hadamax.py": TRAIN_TAG,
    "c51_hadamax.py": TRAIN_TAG,
    "rainbow_hadamax.py": TRAIN_TAG,
}
FINAL_FRACTION = 0.1  # the final score averages the last 10% of training steps


def load_random_human(path: Path = RANDOM_HUMAN_CSV) -> dict[str, tuple[float, float]]:
    with open(path, newline="") as f:
        return {r["game"]: (float(r["random"]), float(r["human"])) for r in csv.DictReader(f)}


RANDOM_HUMAN = load_random_human()
_CANONICAL = {g.lower(): g for g in RANDOM_HUMAN}


def game_name(name: str) -> str:
    """'ALE/Pong-v5', 'Pong-v5', 'PongNoFrameskip-v4', 'pong' -> 'Pong' (the table's spelling).

    Names the table does not know ('CartPole-v1' -> 'CartPole') are kept, minus the version."""
    name = name.split("/")[-1]
    if name.startswith("ALE_"):  # the run folder's env_id with the slash replaced
        name = name[4:]
    name = name.rsplit("-v", 1)[0].removesuffix("NoFrameskip").removesuffix("Deterministic")
    return _CANONICAL.get(name.lower(), name)


def normalize(game: str, score: float) -> float:
    random, human = RANDOM_HUMAN[game]
    return (score - random) / (human - random)


def iqm(values) -> float:
    """Interquartile mean: drop the floor(n/4) lowest and highest values, average the rest."""
    x = np.sort(np.asarray(values, dtype=float))
    k = len(x) // 4
    return float(x[k : len(x) - k].mean())


def subset_estimate(z: dict[str, float], coefs: dict[str, float]) -> float:
    """Atari-10/Atari-3 estimate of the 57-game median, in percent; z holds fractions (1 = human)."""
    if not all(g in z for g in coefs):
        return math.nan
    f = sum(c * math.log10(1 + max(0.0, 100 * z[g])) for g, c in coefs.items())
    return 10**f - 1


def score_profile(z_values, taus) -> np.ndarray:
    """Fraction of games whose normalized score is strictly above each tau."""
    z = np.asarray(list(z_values), dtype=float)
    return (z[None, :] > np.asarray(taus, dtype=float)[:, None]).mean(axis=1)


def improvement(z_a: dict[str, float], z_b: dict[str, float]) -> dict[str, float]:
    """Per-game improvement of agent A over agent B in percent: 100 * (Z_A - Z_B) / |Z_B|.

    Relative to B's normalized score (not to its raw score, which can be negative or arbitrarily
    offset), as in the paper's per-game figure: this definition reproduces its counts on the 200M
    table (17 games above +100%, one below -50%). |Z_B| is floored at 0.01 (1% of the human-random
    gap) so that a baseline at random level gives a large finite value rather than infinity."""
    return {g: 100 * (z_a[g] - z_b[g]) / max(abs(z_b[g]), 0.01) for g in z_a if g in z_b}


def per_game_means(scores: dict[str, dict[str, list[float]]]) -> dict[str, dict[str, float]]:
    return {a: {g: float(np.mean(v)) for g, v in games.items() if v} for a, games in scores.items()}


def normalized(scores: dict[str, dict[str, list[float]]]) -> dict[str, dict[str, float]]:
    """Per agent, per known game: Z of the mean score over seeds."""
    return {
        a: {g: normalize(g, x) for g, x in games.items() if g in RANDOM_HUMAN}
        for a, games in per_game_means(scores).items()
    }


def aggregate(scores: dict[str, dict[str, list[float]]]) -> dict[str, dict]:
    """scores[agent][game] = raw final scores, one per seed -> summary metrics per agent."""
    summary = {}
    for agent, z in normalized(scores).items():
        runs = [normalize(g, x) for g, xs in scores[agent].items() if g in RANDOM_HUMAN for x in xs]
        v = np.array(list(z.values()))
        summary[agent] = {
            "num_games": len(v),
            "num_runs": len(runs),
            "median_hns": float(np.median(v)) if len(v) else math.nan,
            "mean_hns": float(v.mean()) if len(v) else math.nan,
            "iqm_hns": iqm(runs) if runs else math.nan,
            "atari10_pct": subset_estimate(z, ATARI10),
            "atari3_pct": subset_estimate(z, ATARI3),
            "games_above_human": int((v > 1).sum()),
        }
    return summary


# ---------------------------------------------------------------- intervals (rliable's, Agarwal et al. 2021)

INTERVAL_METRICS = ("median_hns", "iqm_hns", "mean_hns", "atari10_pct", "atari3_pct")
METRIC_NAMES = {
    "median_hns": "median HNS",
    "iqm_hns": "IQM HNS",
    "mean_hns": "mean HNS",
    "atari10_pct": "Atari-10 (%)",
    "atari3_pct": "Atari-3 (%)",
}
CONFIDENCE = 0.95
RESAMPLES, BOOTSTRAP_SEED = 2000, 0  # the CLI's defaults (--resamples, --bootstrap-seed)


def run_z(scores_of_agent: dict[str, list[float]]) -> dict[str, np.ndarray]:
    """One agent's per-run Z, per known game (games without random/human scores left out, as in aggregate)."""
    return {
        g: normalize(g, np.asarray(xs, dtype=float))
        for g, xs in sorted(scores_of_agent.items())
        if g in RANDOM_HUMAN and len(xs)
    }


def stratified_resample(runs: dict[str, np.ndarray], resamples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Stratified bootstrap: per game, `resamples` draws of its n runs with replacement -> (resamples, n)."""
    out = {}
    for g, x in runs.items():
        x = np.asarray(x, dtype=float)
        out[g] = x[rng.integers(0, len(x), size=(resamples, len(x)))]
    return out


def resample_metrics(resampled: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """aggregate()'s statistics applied to each resample: resampled[game] = (R, n_game) per-run Z ->
    {metric: (R,)}. median/mean and Atari-10/3 of the per-game means over the resampled seeds, IQM over
    all resampled runs (seeds x games)."""
    games = list(resampled)
    means = np.stack([resampled[g].mean(axis=1) for g in games], axis=1)  # (R, games)
    pooled = np.sort(np.concatenate([resampled[g] for g in games], axis=1), axis=1)  # (R, runs)
    k = pooled.shape[1] // 4
    out = {
        "median_hns": np.median(means, axis=1),
        "mean_hns": means.mean(axis=1),
        "iqm_hns": pooled[:, k : pooled.shape[1] - k].mean(axis=1),
    }
    for key, coefs in (("atari10_pct", ATARI10), ("atari3_pct", ATARI3)):
        if all(g in resampled for g in coefs):
            f = sum(c * np.log10(1 + np.maximum(0.0, 100 * means[:, games.index(g)])) for g, c in coefs.items())
            out[key] = 10**f - 1
        else:
            out[key] = np.full(len(means), math.nan)
    return out


def bootstrap_replicates(
    runs: dict[str, np.ndarray], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> dict[str, np.ndarray]:
    """The bootstrap distribution of each metric of INTERVAL_METRICS for one agent: runs[game] = its per-run
    Z; `resamples` stratified resamples (the runs of each game drawn with replacement, games kept) from
    numpy's default_rng(seed), each scored as aggregate() scores the data -> {metric: (resamples,)}."""
    return resample_metrics(stratified_resample(runs, resamples, np.random.default_rng(seed)))


def percentile_interval(replicates: np.ndarray, confidence: float = CONFIDENCE) -> list[float]:
    """The percentile bootstrap interval (rliable's default method): the (1-c)/2 and (1+c)/2 quantiles."""
    tail = 100 * (1 - confidence) / 2
    return [float(v) for v in np.percentile(replicates, [tail, 100 - tail])]


def interval_estimates(
    scores: dict[str, dict[str, list[float]]], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> dict[str, dict[str, list[float] | None]]:
    """Per agent, per metric of INTERVAL_METRICS: the 95% stratified-bootstrap percentile interval [lo, hi],
    or None where it is undefined: the metric itself is (Atari-10 without its games), or the agent has one
    run per game (a scores CSV of means), whose resamples are all the data itself (a degenerate interval
    that shows no seed variation, reported as n/a)."""
    out = {}
    for agent, games in scores.items():
        runs = run_z(games)
        if not runs or max(len(x) for x in runs.values()) < 2:
            out[agent] = {m: None for m in INTERVAL_METRICS}
            continue
        reps = bootstrap_replicates(runs, resamples, seed)
        out[agent] = {m: None if np.isnan(reps[m]).any() else percentile_interval(reps[m]) for m in INTERVAL_METRICS}
    return out


def per_game_intervals(
    scores: dict[str, dict[str, list[float]]], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> dict[str, dict[str, list[float] | None]]:
    """Per agent and game: the 95% percentile bootstrap interval of the mean raw score over its runs (the runs
    resampled with replacement), or None with one run. Each (agent, game) draws from its own default_rng(seed),
    so that its interval depends on its runs alone, not on which other agents or games share the report."""
    out: dict[str, dict[str, list[float] | None]] = {}
    for agent, games in scores.items():
        out[agent] = {}
        for game, values in games.items():
            runs = np.asarray(values, dtype=np.float64)
            if len(runs) < 2:
                out[agent][game] = None
                continue
            picks = np.random.default_rng(seed).integers(0, len(runs), size=(resamples, len(runs)))
            out[agent][game] = percentile_interval(runs[picks].mean(axis=1))
    return out


def _improvement_probabilities(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> np.ndarray:
    """x[game], y[game] = (R, n), (R, k) runs -> (R,) mean over games of the per-game Mann-Whitney P(X_m > Y_m)."""
    per_game = []
    for g in x:
        a, b = x[g][:, :, None], y[g][:, None, :]
        per_game.append(((a > b) + 0.5 * (a == b)).mean(axis=(1, 2)))
    return np.mean(per_game, axis=0)


def probability_of_improvement(x: dict[str, list[float]], y: dict[str, list[float]]) -> float:
    """P(X > Y) as rliable defines it: for each game both agents have, P(X_m > Y_m) = the mean over all
    N x K pairs (i, j) of runs of [x_i > y_j] + 0.5 [x_i == y_j] (the Mann-Whitney U statistic / NK); then
    the mean over those games. x[game], y[game] = each agent's per-run scores (raw or Z: P is the same)."""
    common = sorted(set(x) & set(y))
    if not common:
        return math.nan
    return float(
        _improvement_probabilities(
            {g: np.asarray(x[g], float)[None] for g in common}, {g: np.asarray(y[g], float)[None] for g in common}
        )[0]
    )


def improvement_replicates(
    x: dict[str, list[float]], y: dict[str, list[float]], resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> np.ndarray:
    """The bootstrap distribution of P(X > Y): within each common game, X's runs and Y's runs are resampled
    with replacement, independently of each other (rliable's StratifiedIndependentBootstrap), from
    default_rng(seed) -> (resamples,)."""
    common = sorted(set(x) & set(y))
    rng = np.random.default_rng(seed)
    xr = stratified_resample({g: x[g] for g in common}, resamples, rng)
    yr = stratified_resample({g: y[g] for g in common}, resamples, rng)
    return _improvement_probabilities(xr, yr)


def improvement_estimate(
    scores: dict[str, dict[str, list[float]]], a: str, b: str, resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> dict:
    """P(A > B) over the known Atari games both have, with its 95% percentile interval (None when every
    common game has one run of each: nothing to resample)."""
    x, y = run_z(scores[a]), run_z(scores[b])
    common = sorted(set(x) & set(y))
    p = probability_of_improvement(x, y)
    degenerate = all(len(x[g]) == 1 and len(y[g]) == 1 for g in common)
    ci = None if degenerate else percentile_interval(improvement_replicates(x, y, resamples, seed))
    return {"a": a, "b": b, "probability": None if math.isnan(p) else p, "ci": ci, "num_games": len(common)}


def _fmt(x, digits, ci=None) -> str:
    """`2.31`, or `2.31 [1.90, 2.75]` with an interval; `-` for an undefined value."""
    if x is None or math.isnan(x):
        return "-"
    return f"{x:.{digits}f}" + (f" [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]" if ci else "")


def markdown_table(summary: dict[str, dict], intervals: dict[str, dict] | None = None) -> str:
    """The aggregate table; with `intervals` (interval_estimates), each metric that has one is followed by
    its 95% interval in brackets."""
    lines = [
        "| agent | games | median HNS | mean HNS | IQM HNS | Atari-10 (%) | Atari-3 (%) | > human |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for agent, s in summary.items():
        ci = (intervals or {}).get(agent, {})
        cell = lambda m, digits: _fmt(s[m], digits, ci.get(m))  # noqa: E731
        lines.append(
            f"| {agent} | {s['num_games']} | {cell('median_hns', 2)} | {cell('mean_hns', 2)}"
            f" | {cell('iqm_hns', 2)} | {cell('atari10_pct', 0)} | {cell('atari3_pct', 0)}"
            f" | {s['games_above_human']} |"
        )
    return "\n".join(lines)


def intervals_note(summary: dict[str, dict], intervals: dict[str, dict], resamples: int, seed: int) -> str:
    """What the brackets are, and which agents have none (one run per game)."""
    single = [a for a, s in summary.items() if s["num_games"] and all(v is None for v in intervals[a].values())]
    if len(single) == sum(1 for s in summary.values() if s["num_games"]):
        return (
            "no intervals: one run per game (a table of means; a CSV with a seed column or a runs folder"
            " gives 95% bootstrap intervals)"
        )
    note = (
        f"[lo, hi]: 95% stratified bootstrap interval (percentile method, {resamples} resamples of the runs"
        f" within each game, seed {seed})"
    )
    if single:
        note += f"; none for {', '.join(single)}: one run per game"
    return note


def improvement_line(est: dict) -> str:
    """`P(A > B) = 0.71 [0.60, 0.80] over 57 games` (no brackets with one run per game of each)."""
    if est["probability"] is None:
        return f"P({est['a']} > {est['b']}): no common game with random/human scores"
    ci = est["ci"]
    text = f"P({est['a']} > {est['b']}) = {_fmt(est['probability'], 2, ci)} over {est['num_games']} games"
    return text + ("" if ci else " (one run per game: no interval)")


def per_game_table(scores: dict[str, dict[str, list[float]]], game_intervals: dict[str, dict]) -> str:
    """Per game: random and human scores, then per agent the mean raw score over its runs, its 95% interval
    (per_game_intervals) and its number of runs."""
    games = sorted({g for runs in scores.values() for g in runs})
    lines = [
        "| game | random | human | " + " | ".join(f"{a} (runs)" for a in scores) + " |",
        "|---|---:|---:|" + "---:|" * len(scores),
    ]
    for g in games:
        ref = [f"{v:,.1f}" for v in RANDOM_HUMAN[g]] if g in RANDOM_HUMAN else ["-", "-"]
        cells = []
        for a, runs in scores.items():
            if g not in runs:
                cells.append("-")
                continue
            ci = game_intervals[a][g]
            cells.append(
                f"{np.mean(runs[g]):,.1f}" + (f" [{ci[0]:,.1f}, {ci[1]:,.1f}]" if ci else "") + f" ({len(runs[g])})"
            )
        lines.append(f"| {g} | {ref[0]} | {ref[1]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_text(
    scores: dict[str, dict[str, list[float]]],
    summary: dict[str, dict],
    intervals: dict[str, dict] | None = None,
    game_intervals: dict[str, dict] | None = None,
) -> str:
    """The aggregate table; with `game_intervals`, the per-game table of raw scores (per_game_table); else raw
    mean scores of the games that cannot be normalized (CartPole)."""
    text = markdown_table(summary, intervals)
    if game_intervals is not None:
        return (
            text
            + "\n\nper game: mean raw score over the runs [its 95% bootstrap interval] (runs)\n\n"
            + per_game_table(scores, game_intervals)
        )
    unknown = sorted({g for games in scores.values() for g in games} - set(RANDOM_HUMAN))
    if unknown:
        means = per_game_means(scores)
        rows = [
            f"| {g} | " + " | ".join(f"{m[g]:.1f}" if g in m else "-" for m in means.values()) + " |" for g in unknown
        ]
        text += (
            "\n\nraw mean scores (no random/human reference)\n\n| game | "
            + " | ".join(means)
            + " |\n|---|"
            + "---:|" * len(means)
            + "\n"
            + "\n".join(rows)
        )
    return text


# ---------------------------------------------------------------- inputs


def read_scores_csv(path: Path) -> dict[str, dict[str, list[float]]]:
    """scores[agent][game] = raw scores from a CSV: one row per game (one value per game), or, with a
    second column named `seed`, one row per game and seed (each row one run of every agent with a value)."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        key, *agents = reader.fieldnames
        per_seed = bool(agents) and agents[0].strip().lower() == "seed"
        if per_seed:
            agents = agents[1:]
        scores = {a: {} for a in agents}
        for row in reader:
            for a in agents:
                if row[a] is not None and row[a].strip():
                    game = game_name(row[key])
                    if per_seed:
                        scores[a].setdefault(game, []).append(float(row[a]))
                    else:
                        scores[a][game] = [float(row[a])]
    return scores


def write_scores_csv(
    scores: dict[str, dict[str, list[float]]],
    path: Path,
    per_seed: bool = False,
    seeds: dict[str, dict[str, list]] | None = None,
) -> None:
    """One row per game, one column per agent, the mean over seeds (what read_scores_csv reads); with
    `per_seed`, one row per game and run index (`game,seed,...`: the i-th run of each agent, in order). The
    seed cell is the runs' seed where `seeds` (parallel to scores) gives all of a row's runs the same one,
    else the index i."""
    if not per_seed:
        means = per_game_means(scores)
        games = sorted({g for m in means.values() for g in m})
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["game", *means])
            for g in games:
                w.writerow([g, *(repr(m[g]) if g in m else "" for m in means.values())])
        return
    games = sorted({g for runs in scores.values() for g in runs})
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["game", "seed", *scores])
        for g in games:
            for i in range(max(len(runs.get(g, [])) for runs in scores.values())):
                cells = [runs.get(g, []) for runs in scores.values()]
                row_seeds = {str(seeds[a][g][i]) for a in scores if i < len(scores[a].get(g, []))} if seeds else ()
                w.writerow(
                    [
                        g,
                        row_seeds.pop() if len(row_seeds) == 1 else i,
                        *(repr(float(c[i])) if i < len(c) else "" for c in cells),
                    ]
                )


def _not_a_purge_warning(record: logging.LogRecord) -> bool:
    return "out of order event.step" not in record.getMessage()


def read_run(
    run_dir: Path, returns: str = "reference", max_step: int | None = None, last_games: int | None = None
) -> dict:
    """One TensorBoard run -> label, game, seed, final score and its return curve (of `returns`, see above), the
    curve cut after agent step max_step and the score taken up to it; with last_games, the score is the mean of
    the last that many games instead of the last 10% of steps."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # A resumed run's new event file starts at its purge_step, which TensorBoard logs as an out-of-order
    # step "likely caused by a TensorFlow restart"; the resumes are reported as resumed_at instead. Only
    # that warning is dropped: TensorBoard's others (a corrupt file, ...) still show.
    logging.getLogger("tensorboard").addFilter(_not_a_purge_warning)  # added once however often called
    run_dir = Path(run_dir)
    args_file = run_dir / "args.json"
    args = json.loads(args_file.read_text()) if args_file.exists() else {}
    parts = run_dir.name.split("__")  # {env}__{exp_name}__{seed}__{time}, the fallback without args.json
    env_id = args.get("env_id", parts[0])
    exp_name = args.get("exp_name", parts[1] if len(parts) > 1 else run_dir.name)
    encoder = encoder_label(args)
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})  # 0 = keep every point
    acc.Reload()
    tags = acc.Tags()["scalars"]
    if returns in ("reference", "final"):
        tag = REFERENCE_TAG.get(args.get("script", ""), TRAIN_TAG)
        if tag == EVAL_TAG and tag not in tags and TRAIN_TAG in tags:
            if returns == "reference":
                print(
                    f"warning: {run_dir}: no eval returns (--num-eval-envs 0?); scoring its training games",
                    file=sys.stderr,
                )
            tag = TRAIN_TAG
    else:
        tag = EVAL_TAG if returns == "eval" else TRAIN_TAG
    resumed_at, fallback = resume_steps(run_dir), False
    if returns == "final":
        final, games = final_evaluation_score(run_dir, args, acc, tags)
        if tag not in tags:  # the learning curve only: a run scored on its final evaluation needs none
            tag = next((t for t in (TRAIN_TAG, EVAL_TAG) if t in tags), tag)
    elif tag not in tags:
        raise ValueError(f"{run_dir}: {tag} ({TAG_NAMES[tag]}) was not logged")
    events = acc.Scalars(tag) if tag in tags else []
    steps = np.array([e.step for e in events], dtype=float)
    values = np.array([e.value for e in events], dtype=float)
    last = args.get("total_timesteps") or max((acc.Scalars(t)[-1].step for t in tags), default=0)
    if max_step is not None:
        steps, values = steps[steps <= max_step], values[steps <= max_step]
        if returns == "final" and max_step < last:
            print(
                f"warning: {run_dir}: its final evaluation is at step {last:,}, after --max-step {max_step:,}",
                file=sys.stderr,
            )
        last = min(last, max_step)
        resumed_at = [step for step in resumed_at if step <= max_step]
    if returns != "final" and not len(values):
        raise ValueError(f"{run_dir}: no game of {tag} ended by step {last:,}")
    if returns != "final" and last_games is not None:
        final, games = float(values[-last_games:].mean()), int(min(len(values), last_games))
    elif returns != "final":
        window = steps >= (1 - FINAL_FRACTION) * last
        if not window.any():
            # A resume loses the games in flight: a game longer than the steps left after it ends nowhere in
            # the window. The window of the same width that ends at the last game ended (in the attempt
            # before the resume) scores the policy a little earlier on several games, not on one.
            window, fallback = steps >= steps.max() - FINAL_FRACTION * last, True
            why = (
                f" (resumed at {', '.join(f'{r:,}' for r in resumed_at)}: the games in flight were lost)"
                if resumed_at
                else ""
            )
            print(
                f"warning: {run_dir}: no episode ended in the last 10% of steps{why}; scoring the "
                f"{int(window.sum())} that ended in the 10% of steps up to its last one, at step {int(steps.max()):,}",
                file=sys.stderr,
            )
        final, games = float(values[window].mean()), int(window.sum())
    return {
        "commits": run_commits(run_dir, args),
        "resumed_at": resumed_at,
        "games": games,  # how many games the score averages
        "fallback": fallback,  # scored on its last game, before the window
        "path": str(run_dir),
        "label": f"{exp_name}_{encoder}" if encoder else exp_name,
        "game": game_name(env_id),
        "seed": args.get("seed", parts[2] if len(parts) > 2 else None),
        "tag": FINAL_TAG if returns == "final" else tag,
        "curve_tag": tag,
        "final": final,
        "steps": steps,
        "values": values,
    }


def encoder_label(args: dict) -> str | None:
    """A run's encoder as its label names it: Hadamax with each ablation switch that differs from the default
    appended (`hadamax-no-maxpool`, `hadamax-no-hadamard`, `hadamax-relu`, `hadamax-depth5`), so that the
    ablations of one script are agents of their own; other encoders by their name."""
    encoder = args.get("encoder")
    if encoder != "hadamax":
        return encoder
    switches = [
        "no-maxpool" if args.get("maxpool") is False else "",
        "no-hadamard" if args.get("hadamard") is False else "",
        "relu" if args.get("activation") == "relu" else "",
        f"depth{args['depth']}" if args.get("depth", 3) != 3 else "",
    ]
    return "-".join([encoder, *filter(None, switches)])


def run_commits(run_dir: Path, args: dict) -> list[str]:
    """The commits a run's starts ran, in order and once each (its provenance.jsonl: a line a start, new or resumed;
    else args.json's provenance), 12 digits each, `+dirty` where tracked files had changes; [] for a run written
    before the scripts recorded them."""
    record = Path(run_dir) / "provenance.jsonl"
    starts = [json.loads(line) for line in record.read_text().splitlines() if line.strip()] if record.exists() else []
    starts = starts or ([args["provenance"]] if "provenance" in args else [])
    commits = []
    for start in starts:
        commit = start.get("git_commit", "unknown")
        commit = (commit if commit == "not a git checkout" else commit[:12]) + (
            "+dirty" if start.get("git_dirty") else ""
        )
        if commit not in commits:
            commits.append(commit)
    return commits


def commits_line(runs: list[dict]) -> str | None:
    """A warning that names which runs ran which commit, when they ran more than one (a run resumed on other code
    counts under each) or a tree with changes; None when all ran one clean commit or none recorded its own."""
    by_commit = defaultdict(list)
    for r in runs:
        for commit in r.get("commits") or ["not recorded"]:
            by_commit[commit].append(Path(r["path"]).name)
    if len(by_commit) == 1 and not next(iter(by_commit)).endswith("+dirty"):
        return None
    return f"warning: the runs come from {len(by_commit)} versions of the code: " + "; ".join(
        f"{commit}: {', '.join(sorted(names))}" for commit, names in sorted(by_commit.items())
    )


def final_evaluation_score(run_dir: Path, args: dict, acc, tags) -> tuple[float, int]:
    """--returns final: the mean of the run's final evaluation games and their number (--save-model's), from its
    eval.json, else from its logged eval/final_episodic_return. ValueError (the run is skipped) without either, and for
    the folder of an --eval-model evaluation (another run's model; its training run holds the scores)."""
    if args.get("eval_model"):
        raise ValueError(f"{run_dir}: an --eval-model evaluation, not a training run")
    eval_file = run_dir / "eval.json"
    if eval_file.exists():
        try:
            episodes = [float(x) for x in json.loads(eval_file.read_text())["episodic_returns"]]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{run_dir}: unreadable eval.json ({e})") from None
    elif FINAL_TAG in tags:
        episodes = [e.value for e in acc.Scalars(FINAL_TAG)]
    else:
        episodes = []
    if not episodes:
        raise ValueError(f"{run_dir}: no final evaluation (eval.json or {FINAL_TAG}; was it run with --save-model?)")
    return float(np.mean(episodes)), len(episodes)


def resume_steps(run_dir: Path) -> list[int]:
    """The steps at which a run was resumed, one per event file after the first: its checkpoint's step, which
    the scripts' purge_step (checkpoint step + 1) writes at the file's start as a SessionLog START, else
    (a file opened without purge_step) the file's first logged step. The final evaluation's scores are
    logged by game (steps 0-29), not by agent step: a file holding only those (a run resumed into its final
    evaluation) lost no training game and marks no resume."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    steps = []
    files = sorted(Path(run_dir).glob("events.out.tfevents.*"), key=lambda f: int(f.name.split(".")[3]))
    for f in files[1:]:
        purge_step = first = None
        for e in EventFileLoader(str(f)).Load():
            if e.HasField("session_log") and e.session_log.status == e.session_log.START and purge_step is None:
                purge_step = e.step
            elif e.HasField("summary") and any(v.tag != FINAL_TAG for v in e.summary.value):
                first = e.step
                break
        if first is not None:
            steps.append(int(purge_step - 1 if purge_step is not None else first))
    return steps


def read_runs(
    root: Path, returns: str = "reference", max_step: int | None = None, last_games: int | None = None
) -> list[dict]:
    run_dirs = sorted({p.parent for p in Path(root).rglob("events.out.tfevents.*")})
    if not run_dirs:
        raise SystemExit(f"no TensorBoard event files under {root}")
    runs = []
    for d in run_dirs:
        try:
            runs.append(read_run(d, returns, max_step, last_games))
        except ValueError as e:  # e.g. a run still in its first episodes
            print(f"warning: skipped {e}", file=sys.stderr)
    return runs


def returns_line(runs: list[dict]) -> str:
    """Which returns were scored, per agent: `scored: dqn_hadamax_nature: charts/episodic_return (training games)`"""
    by_agent = defaultdict(set)
    for r in runs:
        by_agent[r["label"]].add(r["tag"])
    return "scored: " + "; ".join(
        f"{agent}: " + ", ".join(f"{t} ({TAG_NAMES[t]})" for t in sorted(tags))
        for agent, tags in sorted(by_agent.items())
    )


def seed_order(run: dict) -> tuple:
    """Seeds in numeric order where they are numbers (2 before 10), the rest after them by name."""
    seed = str(run["seed"])
    return (0, int(seed), "") if seed.lstrip("-").isdigit() else (1, 0, seed)


def runs_to_scores(runs: list[dict], key: str = "final") -> dict[str, dict[str, list]]:
    """{agent: {game: [run[key] for each of its runs, in the order of their seeds]}}."""
    scores: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in sorted(runs, key=lambda r: (r["label"], seed_order(r))):
        scores[r["label"]][r["game"]].append(r[key])
    return {a: dict(g) for a, g in scores.items()}


# ---------------------------------------------------------------- plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display needed
    import matplotlib.pyplot as plt

    return plt


def plot_profile(z: dict[str, dict[str, float]], path: Path) -> None:
    """Score profile: fraction of games with Z > tau, tau from 0 to the best score (1 to 8)."""
    plt = _pyplot()
    top = max((v for games in z.values() for v in games.values()), default=1.0)
    taus = np.linspace(0, float(np.clip(top, 1, 8)), 201)
    fig, ax = plt.subplots(figsize=(6, 4))
    for agent, games in z.items():
        if games:
            ax.plot(taus, score_profile(games.values(), taus), label=f"{agent} ({len(games)} games)")
    ax.set(
        xlabel="human-normalized score tau",
        ylabel="fraction of games with score > tau",
        title="Score profile",
        ylim=(0, 1.02),
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_improvement(z: dict[str, dict[str, float]], a: str, b: str, path: Path) -> None:
    """Sorted bars of improvement(A over B) per game on a symlog axis (linear within +-10%)."""
    plt = _pyplot()
    imp = sorted(improvement(z[a], z[b]).items(), key=lambda t: t[1])
    fig, ax = plt.subplots(figsize=(max(6, 0.22 * len(imp) + 2), 4.5))
    ax.bar(range(len(imp)), [v for _, v in imp], color=["tab:green" if v >= 0 else "tab:red" for _, v in imp])
    ax.set_yscale("symlog", linthresh=10)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(range(len(imp)), [g for g, _ in imp], rotation=90, fontsize=7)
    ax.set(ylabel="improvement (%): 100 (Z_A - Z_B) / |Z_B|", title=f"Per-game improvement of {a} over {b}")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_intervals(summary: dict[str, dict], intervals: dict[str, dict], path: Path) -> None:
    """One panel per metric (those some agent has), one row per agent: the point estimate and its 95%
    interval as a bar (a point alone where the interval is n/a)."""
    plt = _pyplot()
    metrics = [m for m in INTERVAL_METRICS if any(not math.isnan(s[m]) for s in summary.values())]
    agents = list(summary)
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(2.8 * len(metrics) + 1.5, 0.45 * len(agents) + 1.4), squeeze=False, sharey=True
    )
    for ax, m in zip(axes[0], metrics):
        for row, agent in enumerate(agents):
            point, ci = summary[agent][m], intervals[agent][m]
            color = f"C{row % 10}"
            if ci:
                ax.hlines(row, ci[0], ci[1], color=color, lw=6, alpha=0.5)
            if not math.isnan(point):
                ax.plot([point], [row], "|", color="black", ms=14, mew=2)
        ax.set(title=METRIC_NAMES[m], yticks=range(len(agents)), ylim=(-0.6, len(agents) - 0.4))
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticklabels(agents)
    axes[0][0].invert_yaxis()
    fig.suptitle("point estimate (|) and 95% stratified bootstrap interval", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_improvement_probabilities(ests: list[dict], path: Path) -> None:
    """P(A > B) of each pair, top to bottom in order, with its 95% interval on [0, 1], 0.5 (no difference)
    dashed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 1.0 + 0.6 * len(ests)))
    for row, est in enumerate(ests):
        if est["ci"]:
            ax.hlines(row, *est["ci"], color="C0", lw=8, alpha=0.5)
        ax.plot([est["probability"]], [row], "|", color="black", ms=18, mew=2)
    ax.axvline(0.5, ls="--", lw=0.8, color="gray")
    games = sorted({est["num_games"] for est in ests})
    ax.set(
        xlim=(0, 1),
        ylim=(len(ests) - 0.5, -0.5),
        yticks=range(len(ests)),
        yticklabels=[f"P({est['a']} > {est['b']})" for est in ests],
        xlabel=f"probability of improvement ({', '.join(map(str, games))} games; bars: 95% intervals)",
    )
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def seed_interval(
    curves: np.ndarray,
    resamples: int = RESAMPLES,
    rng: np.random.Generator | None = None,
    confidence: float = CONFIDENCE,
) -> tuple[np.ndarray, np.ndarray]:
    """curves = (seeds, bins) -> the 95% percentile bootstrap interval of the mean over seeds at each bin
    (the seeds resampled with replacement, the same draw for every bin)."""
    rng = np.random.default_rng(BOOTSTRAP_SEED) if rng is None else rng
    idx = rng.integers(0, len(curves), size=(resamples, len(curves)))
    means = curves[idx].mean(axis=1)  # (resamples, bins)
    tail = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail], axis=0)
    return lo, hi


def _binned(steps, values, edges) -> np.ndarray:
    """Mean return per step bin; empty bins interpolated so that all seeds share one grid."""
    idx = np.clip(np.digitize(steps, edges) - 1, 0, len(edges) - 2)
    sums, counts = np.bincount(idx, values, len(edges) - 1), np.bincount(idx, None, len(edges) - 1)
    centers = (edges[1:] + edges[:-1]) / 2
    ok = counts > 0
    return np.interp(centers, centers[ok], sums[ok] / counts[ok])


def plot_curves(
    runs: list[dict],
    path: Path,
    bins: int = 40,
    raw: bool = False,
    resamples: int = RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> None:
    """One panel per game, one line per agent: mean over seeds, band = its 95% bootstrap interval over
    seeds at each bin (seed_interval, from default_rng(seed); none with one seed).

    Returns are human-normalized for known Atari games (game scores with `raw`, beside the random and
    human scores), raw otherwise; each run is averaged in `bins` step bins up to the shortest of its
    agent's runs, so seeds align. Runs without a logged curve are left out."""
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    by_game: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if len(r["steps"]):
            by_game[r["game"]][r["label"]].append(r)
    if not by_game:
        return
    games = sorted(by_game)
    ncols = min(5, len(games))
    nrows = math.ceil(len(games) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(6, 4 * ncols), 3 * nrows + 0.5), squeeze=False)
    for ax in axes.flat[len(games) :]:
        ax.axis("off")
    for ax, game in zip(axes.flat, games):
        known = game in RANDOM_HUMAN
        runs_of_game = [r for agent_runs in by_game[game].values() for r in agent_runs]
        for label, agent_runs in sorted(by_game[game].items()):
            edges = np.linspace(0, min(r["steps"].max() for r in agent_runs), bins + 1)
            curves = np.array([_binned(r["steps"], r["values"], edges) for r in agent_runs])
            if known and not raw:
                curves = normalize(game, curves)
            x = (edges[1:] + edges[:-1]) / 2
            (line,) = ax.plot(
                x, curves.mean(0), label=f"{label} ({len(agent_runs)} seed{'' if len(agent_runs) == 1 else 's'})"
            )
            if len(curves) > 1:
                ax.fill_between(x, *seed_interval(curves, resamples, rng), color=line.get_color(), alpha=0.2)
        for i, step in enumerate(sorted({s for r in runs_of_game for s in r["resumed_at"]})):
            ax.axvline(step, ls=":", lw=0.8, color="tab:red", label=None if i else "resumed")
        if known and raw:
            for score, name, color in zip(RANDOM_HUMAN[game], ("random", "human"), ("gray", "black")):
                ax.axhline(score, ls="--", lw=0.8, color=color, label=f"{name} {score:g}")
        ax.set(
            title=game,
            xlabel="agent steps",
            ylabel="human-normalized return" if known and not raw else "episodic return",
        )
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    # The first panel's legend serves every panel that has as many seeds of each agent as it has.
    seeds = [{label: len(agent_runs) for label, agent_runs in by_game[game].items()} for game in games]
    for ax, game_seeds in zip(axes.flat, seeds):
        if raw or ax is axes.flat[0] or game_seeds != seeds[0]:
            ax.legend(fontsize=7)
    tags = sorted({r.get("curve_tag", r["tag"]) for r in runs if len(r["steps"])})
    sep = "\n" if ncols == 1 else " "  # one panel is too narrow for the title on one line
    fig.suptitle(f"{', '.join(tags)}{sep}(mean over seeds, band: its 95% bootstrap interval over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ---------------------------------------------------------------- CLI


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "source", type=Path, nargs="+", help="a scores CSV (game x agent), or folders of TensorBoard runs (their union)"
    )
    p.add_argument("--out", type=Path, help="write summary.json and PNG plots into this folder")
    p.add_argument(
        "--compare",
        nargs=2,
        action="append",
        metavar=("A", "B"),
        help="agents for P(A > B) and the per-game improvement plot (default: the first two); repeat it for "
        "more pairs, each with its line, its plots and one plot of all",
    )
    p.add_argument("--csv-out", type=Path, help="write the per-game table (mean over seeds) as CSV")
    p.add_argument(
        "--returns",
        choices=["reference", "training", "eval", "final"],
        default="reference",
        help="which returns of a run are scored (default: those its script's reference reports)",
    )
    p.add_argument(
        "--raw",
        action="store_true",
        help="learning curves in game scores, with each game's random and human scores drawn",
    )
    p.add_argument(
        "--resamples",
        type=int,
        default=RESAMPLES,
        help=f"stratified bootstrap resamples for the 95%% intervals (default {RESAMPLES})",
    )
    p.add_argument(
        "--bootstrap-seed",
        type=int,
        default=BOOTSTRAP_SEED,
        help=f"seed of the bootstrap's random draws (default {BOOTSTRAP_SEED}: the same report each time)",
    )
    p.add_argument(
        "--max-step",
        type=int,
        help="runs folders: cut every run's returns after this agent step, and score it up to there (a budget shared "
        "by runs of different lengths; a final evaluation stays the one at the run's end, with a warning)",
    )
    p.add_argument(
        "--last-games",
        type=int,
        help="runs folders: score a run by the mean of its last N games (up to --max-step) instead of the last 10%% "
        "of its steps (the scripts' return(100) progress figure with 100)",
    )
    p.add_argument(
        "--csv-runs-out",
        type=Path,
        help="write the per-run table (one row per game and seed: game,seed,agents...) as CSV",
    )
    args = p.parse_args(argv)
    if args.resamples < 1:
        p.error("--resamples must be 1 or more")
    if args.max_step is not None and args.max_step < 1 or args.last_games is not None and args.last_games < 1:
        p.error("--max-step and --last-games must be 1 or more")
    folders = all(source.is_dir() for source in args.source)
    if not folders and len(args.source) > 1:
        p.error("give one scores CSV, or one or more folders of TensorBoard runs")
    if (args.max_step or args.last_games) and not folders:
        p.error("--max-step and --last-games read TensorBoard runs: give a runs folder, not a scores CSV")

    if folders:
        runs = [r for source in args.source for r in read_runs(source, args.returns, args.max_step, args.last_games)]
        if not runs:
            where = ", ".join(map(str, args.source))
            raise SystemExit(f"no run under {where} could be scored (--returns {args.returns})")
        scores = runs_to_scores(runs)
        print(returns_line(runs) + "\n")
        if warning := commits_line(runs):
            print(warning + "\n")
    else:
        runs, scores = [], read_scores_csv(args.source[0])
    summary = aggregate(scores)
    intervals = interval_estimates(scores, args.resamples, args.bootstrap_seed)
    z = normalized(scores)
    pairs = args.compare or [[a for a in z if z[a]][:2]]
    for pair in args.compare or []:
        if not all(z.get(a) for a in pair):
            raise SystemExit(f"--compare {' '.join(pair)}: agents with normalized scores are {[a for a in z if z[a]]}")
    pairs = [pair for pair in pairs if len(pair) == 2]
    pois = [improvement_estimate(scores, *pair, args.resamples, args.bootstrap_seed) for pair in pairs]
    game_intervals = per_game_intervals(scores, args.resamples, args.bootstrap_seed)
    print(report_text(scores, summary, intervals, game_intervals))
    print("\n" + intervals_note(summary, intervals, args.resamples, args.bootstrap_seed))
    for poi in pois:
        print(improvement_line(poi))
    if args.csv_out:
        write_scores_csv(scores, args.csv_out)
    if args.csv_runs_out:
        write_scores_csv(scores, args.csv_runs_out, per_seed=True, seeds=runs_to_scores(runs, "seed") if runs else None)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        # strict JSON has no NaN: undefined metrics (e.g. Atari-10 without its games) become null
        strict = {a: {k: None if v != v else v for k, v in s.items()} for a, s in summary.items()}
        payload = {
            "summary": strict,
            "intervals": intervals,
            "bootstrap": {
                "confidence": CONFIDENCE,
                "method": "percentile",
                "resamples": args.resamples,
                "seed": args.bootstrap_seed,
                "resampling": "stratified: the runs of each game, with replacement",
            },
            "probability_of_improvement": pois[0] if pois else None,  # the first pair's
            "probabilities_of_improvement": pois,  # every pair's, in the order of --compare
            "normalized": z,
            "raw_mean": per_game_means(scores),
            "per_game": {
                a: {
                    g: {"mean": float(np.mean(runs)), "ci": game_intervals[a][g], "runs": len(runs)}
                    for g, runs in games.items()
                }
                for a, games in scores.items()
            },
            "runs": [
                {
                    "agent": r["label"],
                    "game": r["game"],
                    "seed": r["seed"],
                    "score": r["final"],
                    "games": r["games"],
                    "fallback": r["fallback"],
                    "resumed_at": r["resumed_at"],
                    "path": r["path"],
                }
                for r in sorted(runs, key=lambda r: (r["label"], r["game"], seed_order(r)))
            ],
        }
        (args.out / "summary.json").write_text(json.dumps(payload, indent=2) + "\n")
        if any(z.values()):
            plot_profile(z, args.out / "score_profile.png")
            plot_intervals({a: s for a, s in summary.items() if s["num_games"]}, intervals, args.out / "intervals.png")
        for (a, b), poi in zip(pairs, pois):
            plot_improvement(z, a, b, args.out / f"improvement_{a}_vs_{b}.png")
            if poi["probability"] is not None:
                plot_improvement_probabilities([poi], args.out / f"probability_of_improvement_{a}_vs_{b}.png")
        if len([poi for poi in pois if poi["probability"] is not None]) > 1:
            plot_improvement_probabilities(
                [poi for poi in pois if poi["probability"] is not None], args.out / "probabilities_of_improvement.png"
            )
        if runs:
            plot_curves(
                runs, args.out / "learning_curves.png", raw=args.raw, resamples=args.resamples, seed=args.bootstrap_seed
            )
        print(f"\nwrote {args.out}/")


if __name__ == "__main__":
    main()
