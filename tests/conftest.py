"""Shared test helpers: run a script as a user would (a subprocess in its own folder) and read its logs."""

import json
import os
import pathlib
import signal
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent

# pytest.ini runs the suite in pytest-xdist workers, one per core. Each worker, and every script it starts
# (the variable is inherited), takes its share of the cores: two 2-thread OpenMP pools on 2 cores spin
# against each other and run several times slower than one. Set before any test module imports torch.
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

SCRIPTS = ["pqn_hadamax.py", "dqn_hadamax.py", "c51_hadamax.py", "rainbow_hadamax.py"]


def run_script(script: str, *flags: str, cwd: pathlib.Path, timeout: float = 600, check: bool = True):
    """Runs ROOT/script (or cwd/script when it was copied there) with flags; returns the CompletedProcess."""
    path = cwd / script if (cwd / script).exists() else ROOT / script
    proc = subprocess.run([sys.executable, str(path), *flags], cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} {' '.join(flags)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


# Runs a script once per flag set, each in a forked child of one process that imported the heavy
# modules once: a child is a fresh run of the script as `python SCRIPT FLAGS` in its own folder (its exit
# status, its stderr), at a fraction of a second instead of the two seconds of a new interpreter.
_FORKED_RUNS = r"""
import json, os, runpy, signal, sys, time, traceback
import numpy, torch, gymnasium, tyro, torch.utils.tensorboard  # what every script imports first
script, cases, timeout = json.load(sys.stdin)
for folder, flags in cases:
    pid = os.fork()
    if pid == 0:
        os.chdir(folder)
        for fd, name in ((1, "stdout.txt"), (2, "stderr.txt")):
            os.dup2(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
        sys.argv, code = [script, *flags], 0
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 0 if e.code is None else 1
            if not isinstance(e.code, int) and e.code is not None:
                print(e.code, file=sys.stderr)
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush(), sys.stderr.flush()
        os._exit(code)
    deadline = time.monotonic() + timeout
    while (ended := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    if ended[0] == 0:  # a run that was not refused trains on: stop it, as subprocess.run's timeout would
        os.kill(pid, signal.SIGKILL)
        ended = os.waitpid(pid, 0)
    with open(os.path.join(folder, "code.txt"), "w") as f:
        f.write(str(os.waitstatus_to_exitcode(ended[1])))
"""


def run_script_many(script: str, flag_sets: list[list[str]], cwd: pathlib.Path, timeout: float = 120):
    """run_script(script, *flags, cwd=cwd / str(i), timeout=timeout, check=False) for each flag set i, in
    one process; a run past its timeout is killed (exit -9)."""
    folders = []
    for i, flags in enumerate(flag_sets):
        (cwd / str(i)).mkdir(parents=True)
        folders.append([str(cwd / str(i)), list(flags)])
    subprocess.run(
        [sys.executable, "-c", _FORKED_RUNS],
        input=json.dumps([str(ROOT / script), folders, timeout]),
        text=True,
        check=True,
        timeout=30 + timeout * len(folders),
    )
    return [
        subprocess.CompletedProcess(
            [script, *flags],
            int((pathlib.Path(f) / "code.txt").read_text()),
            (pathlib.Path(f) / "stdout.txt").read_text(),
            (pathlib.Path(f) / "stderr.txt").read_text(),
        )
        for f, flags in folders
    ]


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
NOT_QUICK_TESTS = {
    "test_script_runs_alone_in_an_empty_folder",
    "test_sweep_with_pqn_hadamax_on_cartpole",
    "test_atari_games_end_and_are_logged_as_whole_games",
    "test_several_envs_give_the_same_number_of_updates",
    "test_a_killed_run_resumes_to_the_same_weights_and_replay_memory",
    "test_a_reloaded_model_and_checkpoint_replay_the_runs_final_evaluation",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.originalname if hasattr(item, "originalname") else item.name
        slow = item.get_closest_marker("slow") or item.get_closest_marker("long")
        if item.nodeid == QUICK_LEARNING_RUN or not (
            slow or item.path.name in NOT_QUICK_FILES or name in NOT_QUICK_TESTS
        ):
            item.add_marker(pytest.mark.quick)


@pytest.fixture
def root() -> pathlib.Path:
    return ROOT


def refusal(proc: subprocess.CompletedProcess, skip_warnings: bool = False) -> str:
    """The one line a refused run prints: asserts a non-zero exit, no traceback and a single `error:` line."""
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    lines = [
        line for line in proc.stderr.splitlines() if line.strip() and not (skip_warnings and line.startswith("warning"))
    ]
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
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / script), *flags],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    path = None
    for line in proc.stdout:
        if line.startswith("checkpoint saved to"):
            path = line.split()[3]
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert path is not None and proc.returncode == -signal.SIGKILL
    return cwd / path
