"""tools/sweep.py --launcher submitit on a real Slurm cluster.

These run where `sbatch` is on the PATH and a cluster answers `sinfo`, and are skipped with the reason
otherwise. `.ci/run` installs Debian's slurm-wlm and munge and starts a one-node cluster with
tools/slurm_local.sh; on a laptop: `sudo tools/slurm_local.sh start`. They submit to the default
partition of whichever cluster answers, with run folders under pytest's tmp_path, which the nodes
must see (on a real cluster, pass a --basetemp on a shared file system).
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SWEEP = REPO / "tools" / "sweep.py"
SLURM_LOCAL = REPO / "tools" / "slurm_local.sh"
SLURM_LOCAL_PIDS = Path(os.environ.get("SLURM_LOCAL_RUN", "/run/slurm_local")) / "pids"


def _cluster_absent() -> str | None:
    if shutil.which("sbatch") is None:
        return "no Slurm here: sbatch is not on the PATH (apt-get install slurm-wlm munge; tools/slurm_local.sh start)"
    try:
        sinfo = subprocess.run(["sinfo", "-h", "-o", "%P %a"], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "sbatch is on the PATH but sinfo did not answer within 60 s"
    if sinfo.returncode != 0:
        return (
            f"sbatch is on the PATH but no Slurm cluster answers sinfo ({sinfo.stderr.strip()[-120:]}); "
            "sudo tools/slurm_local.sh start"
        )
    return None


ABSENT = _cluster_absent()
pytestmark = [pytest.mark.slurm, pytest.mark.skipif(ABSENT is not None, reason=str(ABSENT))]

# Small enough for CI's 2 cores (1 CPU and 1 GB a run), with 8 checkpoints to interrupt between.
RESOURCES = ["--launcher", "submitit", "--cpus-per-task", 1, "--mem-gb", 1, "--gpus-per-node", 0, "--timeout-min", 10]
FLAGS = [
    "--total-timesteps",
    4096,
    "--num-envs",
    4,
    "--checkpoint-every",
    512,
    "--eval-episodes",
    2,
    "--torch-deterministic",
    "--no-cuda",
]


def sweep(cwd, *args, timeout=240, **kwargs):
    cmd = [sys.executable, str(SWEEP), *map(str, args)]
    env = os.environ | {"OMP_NUM_THREADS": "1"}  # two runs at a time on 2 cores: no oversubscription
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env, **kwargs)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The 2 scripts x 2 seeds CartPole sweep, run once through Slurm for the tests below."""
    cwd = tmp_path_factory.mktemp("grid")
    args = [
        "--name",
        "grid",
        "--scripts",
        "pqn_hadamax.py",
        "dqn_hadamax.py",
        "--games",
        "CartPole-v1",
        "--seeds",
        1,
        2,
        *RESOURCES,
        "--",
        *FLAGS,
    ]
    start = time.time()
    result = sweep(cwd, *args)
    print(f"grid sweep on Slurm: {time.time() - start:.0f} s")
    return cwd, args, result


def read_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.slow
def test_a_sweep_runs_on_slurm_and_a_rerun_submits_nothing(grid):
    cwd, args, result = grid
    assert result.returncode == 0, result.stdout + result.stderr
    assert "4 runs, 0 already done, 4 to run" in result.stdout and "submitted 4 jobs" in result.stdout
    done = [json.loads(m.read_text()) for m in sorted((cwd / "sweeps" / "grid").glob("*/done.json"))]
    assert [(Path(d["script"]).name, d["seed"]) for d in done] == [
        ("dqn_hadamax.py", 1),
        ("dqn_hadamax.py", 2),
        ("pqn_hadamax.py", 1),
        ("pqn_hadamax.py", 2),
    ]
    assert all(d["game"] == "CartPole" and d["final_score"] >= 8 for d in done)  # a CartPole game lasts 8 steps or more

    out = sweep(cwd, "collect", cwd / "sweeps" / "grid", "--csv-out", cwd / "scores.csv").stdout
    assert "4 finished runs" in out
    for label in ("dqn_hadamax_hadamax", "pqn_hadamax_hadamax"):
        assert label in out
    rows = (cwd / "scores.csv").read_text().splitlines()
    assert rows[0] == "game,dqn_hadamax_hadamax,pqn_hadamax_hadamax" and rows[1].startswith("CartPole,")

    jobs_before = sorted(p.name for p in (cwd / "sweeps" / "grid" / "submitit").iterdir())
    again = sweep(cwd, *args)
    assert again.returncode == 0 and "4 runs, 4 already done, 0 to run" in again.stdout
    assert "submitted" not in again.stdout
    assert sorted(p.name for p in (cwd / "sweeps" / "grid" / "submitit").iterdir()) == jobs_before


def wait_for(predicate, what: str, timeout: float, proc: subprocess.Popen):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended (rc {proc.returncode}) before {what}:\n{proc.stdout.read()}")
        time.sleep(0.2)
    raise AssertionError(f"no {what} within {timeout} s")


def training_process(run_dir: Path) -> int | None:
    """The pid of the training script running in run_dir (the sweep's child inside the Slurm job)."""
    for proc in Path("/proc").iterdir():
        try:
            if (
                proc.name.isdigit()
                and Path(os.readlink(proc / "cwd")) == run_dir
                and b"pqn_hadamax.py" in (proc / "cmdline").read_bytes()
            ):
                return int(proc.name)
        except OSError:  # gone meanwhile, or not ours
            continue
    return None


def checkpoint_steps(log: str) -> list[int]:
    return [int(s.replace(",", "")) for s in re.findall(r"checkpoint saved to \S+ at step ([\d,]+)", log)]


@pytest.mark.slow
def test_a_preempted_or_killed_run_continues_from_its_checkpoint_with_the_same_curves(grid, tmp_path):
    """One run, interrupted three times: its training process SIGKILLed (as by the OOM killer; the job
    requeues itself), its job requeued by Slurm (`scontrol requeue`, as a preemption does), then sent
    the USR2 of a coming time limit (submitit requeues the job). Nobody resubmits: the sweep's one
    submission finishes, and the curves are those of the grid's uninterrupted run."""
    grid_cwd, _, grid_result = grid
    assert grid_result.returncode == 0, grid_result.stderr
    cmd = [
        sys.executable,
        str(SWEEP),
        "--name",
        "pre",
        "--scripts",
        "pqn_hadamax.py",
        "--games",
        "CartPole-v1",
        "--seeds",
        1,
        *RESOURCES,
        "--",
        *FLAGS,
    ]
    proc = subprocess.Popen(
        list(map(str, cmd)),
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ | {"OMP_NUM_THREADS": "1"},
    )
    try:
        run_dir = wait_for(
            lambda: next((tmp_path / "sweeps" / "pre").glob("pqn_hadamax__*"), None), "run folder", 60, proc
        ).resolve()
        log = run_dir / "log.txt"
        text = lambda: log.read_text() if log.exists() else ""  # noqa: E731
        wait_for(lambda: checkpoint_steps(text()), "first checkpoint", 90, proc)
        pid = training_process(run_dir)
        assert pid, f"no training process runs in {run_dir}"
        os.kill(pid, signal.SIGKILL)
        killed_at = checkpoint_steps(text())[-1]

        wait_for(lambda: "resuming from" in text(), "resumed run after the SIGKILL", 90, proc)
        wait_for(lambda: checkpoint_steps(text().split("resuming from")[-1]), "checkpoint of the resumed run", 60, proc)
        pid = training_process(run_dir)
        assert pid, f"no training process runs in {run_dir} after the resume"
        env = dict(
            kv.split("=", 1) for kv in (Path("/proc") / str(pid) / "environ").read_text().split("\0") if "=" in kv
        )
        requeued_at = checkpoint_steps(text())[-1]
        subprocess.run(["scontrol", "requeue", env["SLURM_JOB_ID"]], check=True, timeout=30)

        wait_for(lambda: text().count("resuming from") == 2, "resumed run after the requeue", 90, proc)
        wait_for(lambda: checkpoint_steps(text().split("resuming from")[-1]), "checkpoint after the requeue", 60, proc)
        # what Slurm sends submitit's jobs 90 s before their time limit (as submitit's own tests do)
        signalled_at = checkpoint_steps(text())[-1]
        subprocess.run(["scancel", "--signal=USR2", env["SLURM_JOB_ID"]], check=True, timeout=30)
        out, _ = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert out.count("submitted 1 jobs") == 1

    log_text = log.read_text()
    assert log_text.count("sweep.py: resuming from") == 3
    assert "killed by signal 9" in log_text and "killed by signal 15" in log_text
    assert checkpoint_steps(log_text)[-1] == 4096 and signalled_at < 4096
    done = json.loads((run_dir / "done.json").read_text())
    (grid_run,) = [
        json.loads(m.read_text()) for m in (grid_cwd / "sweeps" / "grid").glob("pqn_hadamax__*__1__*/done.json")
    ]
    assert Path(done["tb_run"]).name.split("__")[:3] == Path(grid_run["tb_run"]).name.split("__")[:3]
    scalars, whole = read_scalars(Path(done["tb_run"])), read_scalars(Path(grid_run["tb_run"]))

    # The curves continue without a gap or a repeat: one point an update (4 envs x 32 steps) from the first
    # to the last, and every point of the uninterrupted run with its value (SPS aside, a timing; the eval
    # envs finish games at the same step, so episode tags repeat steps in both runs alike).
    sps_steps = [s for s, _ in scalars["charts/SPS"]]
    assert sps_steps == list(range(128, 4096 + 1, 128)) == [s for s, _ in whole["charts/SPS"]]
    assert scalars.keys() == whole.keys()
    for tag in scalars:
        if tag != "charts/SPS":
            assert scalars[tag] == whole[tag], tag
    assert done["final_score"] == grid_run["final_score"]
    print(
        f"SIGKILL after the checkpoint at step {killed_at}, scontrol requeue after the one at {requeued_at}, "
        f"USR2 after the one at {signalled_at}; "
        f"{sum(map(len, scalars.values()))} scalars in {len(scalars)} tags equal to the uninterrupted run's; "
        f"charts/SPS at steps {sps_steps[0]}..{sps_steps[-1]}, {len(sps_steps)} points, steps "
        f"{sorted(set(b - a for a, b in zip(sps_steps, sps_steps[1:])))} apart; final score {done['final_score']:.2f} "
        f"in both"
    )


def start_sweep(cwd, name, env=()):
    """One PQN CartPole run of FLAGS through Slurm, in the background."""
    cmd = [SWEEP, "--name", name, "--scripts", "pqn_hadamax.py", "--games", "CartPole-v1", *RESOURCES, "--", *FLAGS]
    return subprocess.Popen(
        [sys.executable, *map(str, cmd)],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ | {"OMP_NUM_THREADS": "1", **dict(env)},
    )


@pytest.mark.slow
def test_a_rerun_while_its_jobs_are_queued_or_running_submits_no_duplicates(tmp_path):
    """The same sweep started again while its first submission's job runs: nothing is submitted, the rerun waits
    for that job and reports its run, and the run is trained once, by one job."""
    first = start_sweep(tmp_path, "dup")
    try:
        record = wait_for(
            lambda: next((tmp_path / "sweeps" / "dup").glob("pqn_hadamax__*/slurm_job.json"), None),
            "job record",
            60,
            first,
        )
        job_id = json.loads(record.read_text())["job_id"]
        state = subprocess.run(["squeue", "-h", "-r", "-j", job_id, "-o", "%T"], capture_output=True, text=True)
        assert state.stdout.strip() in ("PENDING", "RUNNING", "CONFIGURING"), state.stdout + state.stderr
        rerun = start_sweep(tmp_path, "dup")
        again, _ = rerun.communicate(timeout=240)
        out, _ = first.communicate(timeout=240)
    finally:
        for proc in (first, locals().get("rerun")):
            if proc is not None and proc.poll() is None:
                proc.kill()
    assert first.returncode == 0 and out.count("submitted 1 jobs") == 1, out
    assert rerun.returncode == 0, again
    assert "submitted 1 jobs" not in again
    assert (
        f"1 runs have jobs pending or running from an earlier submission; not submitted again, waited for: {job_id}"
        in again
    )
    assert re.search(r"^done pqn_hadamax__CartPole-v1__hadamax__1__\w+: [\d.]+$", again, re.M), again
    run_dir = record.parent
    assert (run_dir / "log.txt").read_text().count("sweep.py: starting") == 1
    assert json.loads(record.read_text())["job_id"] == job_id
    jobs = {p.name.split("_")[0] for p in (tmp_path / "sweeps" / "dup" / "submitit").glob("*_result.pkl")}
    assert jobs == {job_id.split("_")[0]}


@pytest.mark.slow
def test_a_run_killed_past_its_requeue_limit_is_reported_at_once(tmp_path):
    """Its training process SIGKILLed with no requeue left (SWEEP_MAX_REQUEUES=0): the job is not requeued and
    the sweep reports the run failed, with the reason, without the 300 s wait for a Slurm that will not come."""
    proc = start_sweep(tmp_path, "limit", env={"SWEEP_MAX_REQUEUES": "0"})
    try:
        run_dir = wait_for(
            lambda: next((tmp_path / "sweeps" / "limit").glob("pqn_hadamax__*"), None), "run folder", 60, proc
        ).resolve()
        log = run_dir / "log.txt"
        wait_for(lambda: log.exists() and checkpoint_steps(log.read_text()), "first checkpoint", 90, proc)
        pid = training_process(run_dir)
        assert pid, f"no training process runs in {run_dir}"
        os.kill(pid, signal.SIGKILL)
        killed = time.time()
        out, _ = proc.communicate(timeout=200)
        waited = time.time() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out
    assert waited < 60, f"the sweep reported the failure {waited:.0f} s after the kill"
    (failed,) = [line for line in out.splitlines() if line.startswith("FAILED")]
    assert re.fullmatch(
        r"FAILED pqn_hadamax__CartPole-v1__hadamax__1__\w+ \(job \d+(_0)?\) exited with -9: sweep\.py: not requeued: "
        r"killed by SIGKILL after 0 restarts, the most sweep\.py asks for \(SWEEP_MAX_REQUEUES=0\) \(log: \S+\)",
        failed,
    ), failed
    assert "resuming from" not in log.read_text() and not (run_dir / "done.json").exists()
    print(f"SIGKILL past the requeue limit reported {waited:.1f} s after the kill")


def test_a_failing_run_is_reported_by_its_log_and_the_others_finish(tmp_path):
    # CartPole has no images: the impala encoder is refused by the script in one line
    result = sweep(
        tmp_path,
        "--name",
        "bad",
        "--scripts",
        "pqn_hadamax.py",
        "--games",
        "CartPole-v1",
        "--encoders",
        "impala",
        "hadamax",
        *RESOURCES,
        "--",
        "--total-timesteps",
        512,
        "--num-envs",
        4,
        "--eval-episodes",
        1,
        "--no-cuda",
    )
    assert result.returncode == 1, result.stdout + result.stderr
    failed = [ln for ln in result.stderr.splitlines() if ln.startswith("FAILED")]
    assert len(failed) == 1, result.stderr
    assert re.fullmatch(
        r"FAILED pqn_hadamax__CartPole-v1__impala__1__\w+ \(job \d+_\d\) exited with 1: error: --encoder "
        r"impala needs image observations; use hadamax or nature\. \(log: /\S+/log\.txt\)",
        failed[0],
    ), failed[0]
    done = list((tmp_path / "sweeps" / "bad").glob("*/done.json"))
    assert [d.parent.name.split("__")[2] for d in done] == ["hadamax"]
    assert "done pqn_hadamax__CartPole-v1__hadamax__1__" in result.stdout


def test_a_request_no_node_can_hold_is_refused_before_submitting(tmp_path):
    # Slurm would accept it and leave it pending for ever (reason PartitionConfig)
    result = sweep(
        tmp_path,
        "--name",
        "big",
        "--scripts",
        "pqn_hadamax.py",
        "--games",
        "CartPole-v1",
        *RESOURCES,
        "--cpus-per-task",
        100_000,
        timeout=60,
    )
    assert result.returncode == 1
    assert result.stderr.strip().startswith("error: no node of the default partition has --cpus-per-task 100000")
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "sweeps" / "big" / "submitit").exists()


@pytest.mark.skipif(
    not (os.geteuid() == 0 and SLURM_LOCAL_PIDS.exists()),
    reason="the cluster was not started by tools/slurm_local.sh as root, so it is not ours to restart",
)
def test_slurm_local_stops_its_daemons_by_pid_and_starts_again():
    pids = [int(line.split()[1]) for line in SLURM_LOCAL_PIDS.read_text().splitlines()]
    boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    for line in SLURM_LOCAL_PIDS.read_text().splitlines():  # each daemon by its name, pid, start time and boot
        name, pid, start, its_boot = line.split()
        assert Path(f"/proc/{pid}/comm").read_text().strip() == name and its_boot == boot
        assert Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19] == start
    stop = subprocess.run([str(SLURM_LOCAL), "stop"], capture_output=True, text=True, timeout=60)
    assert stop.returncode == 0 and all(not Path(f"/proc/{pid}").exists() for pid in pids), stop.stdout + stop.stderr
    start = subprocess.run([str(SLURM_LOCAL), "start"], capture_output=True, text=True, timeout=120)
    assert start.returncode == 0 and "slurm_local: running" in start.stdout, start.stdout + start.stderr
    again = subprocess.run([str(SLURM_LOCAL), "start"], capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "already running" in again.stdout
    assert subprocess.run(["srun", "-n1", "hostname"], capture_output=True, text=True, timeout=60).stdout.strip()
