"""Shared test helpers: run a script as a user would (a subprocess in its own folder) and read its logs."""

import json
import pathlib
import signal
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPTS = ["pqn_hadamax.py", "dqn_hadamax.py", "c51_hadamax.py", "rainbow_hadamax.py"]


def run_script(script: str, *flags: str, cwd: pathlib.Path, timeout: float = 600, check: bool = True):
    """Runs ROOT/script (or cwd/script when it was copied there) with flags; returns the CompletedProcess."""
    path = cwd / script if (cwd / script).exists() else ROOT / script
    proc = subprocess.run([sys.executable, str(path), *flags], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} {' '.join(flags)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def read_run(cwd: pathlib.Path) -> tuple[pathlib.Path, dict[str, list[tuple[int, float]]]]:
    """The single run folder under cwd/runs and its scalars as {tag: [(step, value), ...]}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run_dir,) = (cwd / "runs").iterdir()
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    scalars = {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return run_dir, scalars


def load_args(run_dir: pathlib.Path) -> dict:
    return json.loads((run_dir / "args.json").read_text())


# `python -m pytest -m quick` proves an install in under 5 minutes: every unit test against its reference,
# one Atari smoke run per script and one short learning run (PQN on CartPole). It leaves out the slow
# tests, the reliability runs (kill and resume, reproducibility, divergence, refusals: subprocess runs of
# every script), the speed-switch and sweep runs, the --eval-model replays and the copy-alone runs, which
# the full suite has.
QUICK_LEARNING_RUN = "tests/test_pqn.py::test_pqn_learns_cartpole"
NOT_QUICK_FILES = {"test_reliability.py", "test_speed_switches.py"}
NOT_QUICK_TESTS = {"test_script_runs_alone_in_an_empty_folder", "test_sweep_with_pqn_hadamax_on_cartpole",
                   "test_atari_games_end_and_are_logged_as_whole_games", "test_several_envs_give_the_same_number_of_updates",
                   "test_a_killed_run_resumes_to_the_same_weights_and_replay_memory",
                   "test_a_reloaded_model_and_checkpoint_replay_the_runs_final_evaluation"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.originalname if hasattr(item, "originalname") else item.name
        slow = item.get_closest_marker("slow") or item.get_closest_marker("long")
        if item.nodeid == QUICK_LEARNING_RUN or not (slow or item.path.name in NOT_QUICK_FILES or name in NOT_QUICK_TESTS):
            item.add_marker(pytest.mark.quick)


@pytest.fixture
def root() -> pathlib.Path:
    return ROOT


def refusal(proc: subprocess.CompletedProcess, skip_warnings: bool = False) -> str:
    """The one line a refused run prints: asserts a non-zero exit, no traceback and a single `error:` line."""
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip() and not (skip_warnings and line.startswith("warning"))]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    return lines[0]


def write_bad_checkpoint(path: pathlib.Path, kind: str, writer: str = "pqn_hadamax.py"):
    """A checkpoint of another script (kind "foreign"), or one cut short mid-file ("corrupt")."""
    import torch

    torch.save({"script": writer, "weights": torch.zeros(1000)}, path)
    if kind == "corrupt":
        path.write_bytes(path.read_bytes()[:100])


def cartpole_returns(script: str, flags: list[str], cwd: pathlib.Path, timeout: float = 900):
    """Trains script with flags; the whole-game returns of the training envs and of the greedy eval envs."""
    run_script(script, *flags, cwd=cwd, timeout=timeout)
    _, scalars = read_run(cwd)
    return [v for _, v in scalars["charts/episodic_return"]], [v for _, v in scalars["eval/episodic_return"]]


def kill_after_first_checkpoint(script: str, flags: list[str], cwd: pathlib.Path) -> pathlib.Path:
    """Starts a run and SIGKILLs it as soon as it reports its first checkpoint; returns that checkpoint."""
    proc = subprocess.Popen([sys.executable, str(ROOT / script), *flags], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    path = None
    for line in proc.stdout:
        if line.startswith("checkpoint saved to"):
            path = line.split()[3]
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert path is not None and proc.returncode == -signal.SIGKILL
    return cwd / path
