"""--eval-model: a saved model or a checkpoint played again, with the scores of the run's own final evaluation;
the refusals of files that cannot be evaluated; the eval epsilon of the DQN family following --end-e."""

import json
import sys
import types
from dataclasses import asdict

import pytest
import torch

import c51_hadamax as c51
import dqn_hadamax as dqn
import pqn_hadamax as pqn
import rainbow_hadamax as rainbow
from conftest import read_run, refusal, run_script

MODULES = {"pqn_hadamax.py": pqn, "dqn_hadamax.py": dqn, "c51_hadamax.py": c51, "rainbow_hadamax.py": rainbow}


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


# Tiny CartPole runs, each with its last checkpoint at its last step (the weights --save-model writes).
# DQN trains with --end-e 0.05 and no --eval-epsilon, so its evaluations play at 0.05.
TINY = {
    "pqn_hadamax.py": (
        "--num-envs 4 --num-steps 16 --num-minibatches 4 --total-timesteps 640 --checkpoint-every 640"
    ).split(),
    "dqn_hadamax.py": (
        "--num-envs 2 --total-timesteps 600 --learning-starts 200 --buffer-size 600"
        " --batch-size 16 --target-network-frequency 100 --checkpoint-every 600 --end-e"
        " 0.05"
    ).split(),
    "c51_hadamax.py": (
        "--num-envs 2 --total-timesteps 600 --learning-starts 200 --buffer-size 600"
        " --batch-size 16 --n-atoms 11 --target-network-frequency 100 --checkpoint-every"
        " 600"
    ).split(),
    "rainbow_hadamax.py": (
        "--num-envs 2 --total-timesteps 600 --learning-starts 200 --buffer-size 600"
        " --batch-size 16 --n-atoms 11 --v-min 0 --v-max 100 --target-network-frequency"
        " 100 --checkpoint-every 600"
    ).split(),
}
EVAL_EPSILON = {"pqn_hadamax.py": 0.0, "dqn_hadamax.py": 0.05, "c51_hadamax.py": 0.01, "rainbow_hadamax.py": 0.01}


def eval_runs(cwd):
    """{run folder: (eval.json scores, eval/final_episodic_return values, scalar tags)} of the runs under cwd/runs."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    found = {}
    for run_dir in sorted((cwd / "runs").iterdir()):
        acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
        acc.Reload()
        logged = [e.value for e in acc.Scalars("eval/final_episodic_return")]
        found[run_dir.name] = (
            json.loads((run_dir / "eval.json").read_text())["episodic_returns"],
            logged,
            acc.Tags()["scalars"],
        )
    return found


@pytest.mark.parametrize("script", sorted(TINY))
def test_a_reloaded_model_and_checkpoint_replay_the_runs_final_evaluation(tmp_path, script):
    """The model file and the last checkpoint, evaluated with the run's seed (the default), score exactly the
    games of the run's own final evaluation; each evaluation is a run folder of its own, named as one."""
    run_script(
        script,
        "--env-id",
        "CartPole-v1",
        *TINY[script],
        "--no-cuda",
        "--seed",
        "3",
        "--save-model",
        "--eval-episodes",
        "3",
        cwd=tmp_path,
    )
    (run_dir,) = (tmp_path / "runs").iterdir()
    model = run_dir / f"{script[:-3]}.pt"
    outputs = [
        run_script(script, "--no-cuda", "--eval-model", str(path.relative_to(tmp_path)), cwd=tmp_path).stdout
        for path in (model, run_dir / "checkpoint.pt")
    ]
    assert "evaluating the final model" in outputs[0] and "evaluating the checkpoint at step" in outputs[1]
    assert all(f"evaluation over 3 games at epsilon {EVAL_EPSILON[script]}" in out for out in outputs)
    runs = eval_runs(tmp_path)
    trained = runs.pop(run_dir.name)
    assert len(trained[0]) == 3 and trained[0] == trained[1] and "charts/episodic_return" in trained[2]
    assert len(runs) == 2 and all(f"__{script[:-3]}-eval__3__" in name for name in runs)
    for name, (scores, logged, tags) in runs.items():
        assert scores == logged == trained[0]
        # An evaluation trains nothing: no checkpoint, no model file, no training curves in its folder (its
        # provenance.jsonl names the code that played, as a training run's does).
        assert tags == ["eval/final_episodic_return"]
        assert sorted(p.name for p in (tmp_path / "runs" / name).iterdir() if not p.name.startswith("events")) == [
            "args.json",
            "eval.json",
            "provenance.jsonl",
        ]


def saved_file(path, script, **args):
    """A model file as --save-model writes it, of `script` on CartPole (weights of a fresh network)."""
    module = MODULES[script]
    run = module.Args(env_id="CartPole-v1", **args)
    module.check_args(run)
    torch.save({"model": {}, "args": asdict(run), "num_actions": 2, "script": script}, path)
    return str(path)


def test_eval_model_takes_the_run_and_the_evaluation_flags(tmp_path):
    """The args are the run's, with the evaluation flags of the command line over them; a file from before
    --eval-model existed (its args without eval_model, or with a flag since removed) still loads."""
    path = saved_file(tmp_path / "m.pt", "c51_hadamax.py", n_atoms=11, seed=4, depth=5)
    argv = ["--eval-model", path, "--eval-episodes", "2", "--eval-epsilon", "0.2"]
    args, saved = c51.load_saved_model(c51.Args(eval_model=path), argv, "c51_hadamax.py")
    assert (args.env_id, args.n_atoms, args.depth, args.seed) == ("CartPole-v1", 11, 5, 4)
    assert (args.eval_episodes, args.eval_epsilon, args.eval_model) == (2, 0.2, path) and saved["num_actions"] == 2
    old = torch.load(path, weights_only=False)
    del old["args"]["eval_model"]
    old["args"]["a_flag_since_removed"] = 1
    torch.save(old, path)
    args, _ = c51.load_saved_model(c51.Args(eval_model=path), ["--eval-model", path, "--seed", "9"], "c51_hadamax.py")
    assert (args.seed, args.eval_epsilon, args.n_atoms) == (9, 0.01, 11)


def test_eval_model_refuses_what_it_cannot_evaluate(tmp_path):
    path = saved_file(tmp_path / "m.pt", "dqn_hadamax.py")

    def load(*flags, module=dqn, script="dqn_hadamax.py", file=path):
        argv = ["--eval-model", file, *flags]
        return module.load_saved_model(module.tyro.cli(module.Args, args=argv), argv, script)

    with pytest.raises(
        SystemExit, match=r"^error: --eval-model \S+m.pt was written by dqn_hadamax.py, not pqn_hadamax.py.$"
    ):
        load(module=pqn, script="pqn_hadamax.py")
    with pytest.raises(SystemExit, match="holds a model of CartPole-v1, not of Pong-v5"):
        load("--env-id", "Pong-v5")
    with pytest.raises(
        SystemExit, match="was trained with --encoder hadamax; an evaluation takes the game and the network"
    ):
        load("--encoder", "nature")
    with pytest.raises(SystemExit, match="no such file"):
        load(file=str(tmp_path / "nothing.pt"))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(open(path, "rb").read()[:60])
    with pytest.raises(SystemExit, match="is not a readable checkpoint"):
        load(file=str(corrupt))
    torch.save({"script": "dqn_hadamax.py", "weights": torch.zeros(3)}, tmp_path / "no_model.pt")
    with pytest.raises(SystemExit, match="holds no weights and args of a run"):
        load(file=str(tmp_path / "no_model.pt"))
    with pytest.raises(SystemExit, match="--resume trains on; give one of them"):
        load("--resume", path)
    assert load("--env-id", "CartPole-v1", "--seed", "2")[0].seed == 2  # the file's own game may be named


def test_a_refused_file_stops_the_script_in_one_line_before_anything_is_built(tmp_path):
    saved_file(tmp_path / "m.pt", "dqn_hadamax.py")
    line = refusal(run_script("pqn_hadamax.py", "--eval-model", "m.pt", cwd=tmp_path, timeout=120, check=False))
    assert line == "error: --eval-model m.pt was written by dqn_hadamax.py, not pqn_hadamax.py."
    assert not (tmp_path / "runs").exists()


def test_weights_that_do_not_fit_the_network_are_refused_in_one_line(tmp_path):
    run = dqn.Args(env_id="CartPole-v1")
    dqn.check_args(run)
    network = dqn.QNetwork(dqn.make_encoder((4,), "hadamax", depth=3, nature_layer_norm=False), 3)  # 3 actions, not 2
    torch.save({"model": network.state_dict(), "args": asdict(run), "script": "dqn_hadamax.py"}, tmp_path / "m.pt")
    line = refusal(
        run_script("dqn_hadamax.py", "--no-cuda", "--eval-model", "m.pt", cwd=tmp_path, timeout=120, check=False)
    )
    assert line.startswith("error: --eval-model m.pt: its weights do not fit the network of its args")


def test_an_evaluation_allocates_no_replay_memory(tmp_path):
    """A run's 10^10-transition replay memory would be refused for want of memory; evaluating its model builds none."""
    run = dqn.Args(env_id="CartPole-v1", buffer_size=10**10, eval_episodes=2)
    dqn.check_args(run)
    network = dqn.QNetwork(dqn.make_encoder((4,), "hadamax", depth=3, nature_layer_norm=False), 2)
    torch.save({"model": network.state_dict(), "args": asdict(run), "script": "dqn_hadamax.py"}, tmp_path / "m.pt")
    proc = run_script("dqn_hadamax.py", "--no-cuda", "--eval-model", "m.pt", cwd=tmp_path, timeout=120)
    assert "evaluation over 2 games at epsilon 0.01" in proc.stdout and "replay memory" not in proc.stdout


@pytest.mark.parametrize("script", ["dqn_hadamax.py", "c51_hadamax.py"])
def test_the_eval_epsilon_follows_end_e_unless_given(script):
    """CleanRL evaluates at its end-e: --eval-epsilon defaults to --end-e, and an explicit one wins."""
    module = MODULES[script]
    for given, expected in (
        ({}, 0.01),
        ({"end_e": 0.05}, 0.05),
        ({"end_e": 0.05, "eval_epsilon": 0.0}, 0.0),
        ({"end_e": 0.05, "eval_epsilon": 0.3}, 0.3),
    ):
        args = module.Args(**given)
        assert args.eval_epsilon == given.get("eval_epsilon")  # unset until check_args resolves it
        module.check_args(args)
        assert args.eval_epsilon == expected, given
    args = module.tyro.cli(module.Args, args=["--end-e", "0.2"])
    module.check_args(args)
    assert args.eval_epsilon == 0.2


def test_pqn_and_rainbow_keep_their_eval_epsilons():
    """PQN plays its test envs greedily, as purejaxql (EPS_TEST 0); Rainbow has no --end-e (its noise explores)."""
    assert pqn.Args().eval_epsilon == 0.0 and rainbow.Args().eval_epsilon == 0.01
    assert not hasattr(rainbow.Args(), "end_e")


def test_capture_video_is_allowed_with_eval_model(monkeypatch):
    monkeypatch.setitem(sys.modules, "moviepy", types.ModuleType("moviepy"))  # the check only imports it
    dqn.check_shared_args(dqn.Args(capture_video=True, eval_model="m.pt", eval_epsilon=0.01))
    with pytest.raises(SystemExit, match="add --save-model"):
        dqn.check_shared_args(dqn.Args(capture_video=True, eval_epsilon=0.01))


def test_the_final_evaluation_logs_the_games_and_saves_the_video(tmp_path, monkeypatch):
    """What --save-model and --eval-model both run: the scores to TensorBoard and eval.json, the first game's
    RGB frames to videos/{run_name} (moviepy's writer replaced by a recorder of its call)."""
    from torch.utils.tensorboard import SummaryWriter

    saved = {}
    writer_module = types.ModuleType("gymnasium.utils.save_video")  # gymnasium's own needs moviepy to import
    writer_module.save_video = lambda frames, folder, **kwargs: saved.update(frames=frames, folder=folder, **kwargs)
    monkeypatch.setitem(sys.modules, "gymnasium.utils.save_video", writer_module)
    monkeypatch.chdir(tmp_path)
    args = pqn.Args(env_id="Breakout-v5", eval_episodes=1, capture_video=True, seed=0)
    writer = SummaryWriter("runs/Breakout-v5__pqn_hadamax-eval__0__1")
    noop = lambda obs: torch.zeros(obs.shape[0], 4)  # noqa: E731
    scores = pqn.final_evaluation(
        noop, args, "Breakout-v5__pqn_hadamax-eval__0__1", writer, torch.device("cpu"), "cleanrl"
    )
    writer.close()
    assert json.loads((tmp_path / "runs/Breakout-v5__pqn_hadamax-eval__0__1/eval.json").read_text()) == {
        "episodic_returns": scores,
        "mean": scores[0],
    }
    _, scalars = read_run(tmp_path)
    assert [v for _, v in scalars["eval/final_episodic_return"]] == scores
    assert saved["folder"] == "videos/Breakout-v5__pqn_hadamax-eval__0__1" and saved["name_prefix"] == "eval"
    assert 100 < len(saved["frames"]) < 1000 and saved["frames"][0].shape == (210, 160, 3)
