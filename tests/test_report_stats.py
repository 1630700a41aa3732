"""Tests of tools/atari_report.py's --returns final (a run scored on its final evaluation, eval.json)."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
sys.path.insert(0, str(TOOLS))
import atari_report as ar  # noqa: E402
from test_tools import write_fake_tb_run  # noqa: E402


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
