"""Tests of tools/atari_report.py: --returns final (a run scored on its final evaluation, eval.json) and the
scores CSV with a seed column."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
sys.path.insert(0, str(TOOLS))
import atari_report as ar  # noqa: E402
from test_tools import write_fake_tb_run  # noqa: E402


def test_csv_with_a_seed_column(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("game,seed,a,b\nPong,1,1.0,2.0\nPong,2,3.0,\nBreakout,1,5.0,6.0\n")
    assert ar.read_scores_csv(path) == {"a": {"Pong": [1.0, 3.0], "Breakout": [5.0]},
                                        "b": {"Pong": [2.0], "Breakout": [6.0]}}
    ar.write_scores_csv(ar.read_scores_csv(path), tmp_path / "t.csv", per_seed=True)
    assert ar.read_scores_csv(tmp_path / "t.csv") == ar.read_scores_csv(path)
    # the existing format still reads as before: one value per game
    assert ar.read_scores_csv(TOOLS / "paper_200M_scores.csv")["pqn"]["Pong"] == [21.0]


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
    assert ar.returns_line(runs) == "scored: dqn_hadamax_nature: eval/final_episodic_return (final evaluation, eval.json)"
    out = subprocess.run([sys.executable, TOOLS / "atari_report.py", tmp_path, "--returns", "final"], capture_output=True, text=True, check=True).stdout
    assert out.startswith("scored: dqn_hadamax_nature: eval/final_episodic_return (final evaluation, eval.json)")
