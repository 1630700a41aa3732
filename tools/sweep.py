"""Run a grid of (script, game, seed, encoder) training runs, resumably, then collect the scores.

    python tools/sweep.py --name NAME [--scripts pqn_hadamax.py ...] [--games atari10]
        [--seeds 1 2 3] [--encoders hadamax nature] [--workers 2 | --launcher submitit ...]
        [-- FLAGS PASSED TO EVERY RUN]
    python tools/sweep.py collect sweeps/NAME [--csv-out scores.csv] [--returns final]
    python tools/sweep.py carry sweeps/NAME CARRY_DIR

Every run gets its own folder `sweeps/NAME/{run_id}/` and the script runs with that folder as its
working directory, so its `runs/{run_name}/` lands there and no two runs can be confused. The
run_id is deterministic, `{script}__{env}__{encoder}__{seed}__{hash of the extra flags}`, so
the same command finds the same folders again. A run that exited 0 leaves `done.json` (its
settings, its TensorBoard run folder and its final score, see atari_report.py); rerunning the
sweep skips those runs. Every other run continues from its checkpoint where it left one (pass the
scripts' --checkpoint-every among the flags) and starts afresh otherwise (its partial `runs/` is
deleted). The script's output is appended to `{run_id}/log.txt`. With --results DIR, each run's
TensorBoard files (no checkpoints, no models), done.json (with its wall time, the sum over its
attempts, each attempt's span, the load average at the start and end of its last attempt, the share
of the CPU time the hypervisor stole during it and the machine it ran on) and log.txt (each attempt's
first line names its machine) are copied to DIR/{run_id}/ as soon as it ends, to be committed.

--games takes a preset (atari10, atari3, atari57) or a comma list: game names become
`--env-id-format` ids (`Pong` -> `Pong-v5`); entries that already look like env ids
(`CartPole-v1`, `ALE/Pong-v5`) are passed unchanged.

Launchers: `local` runs --workers runs at a time as subprocesses; `submitit` submits one Slurm
array job through submitit (one task per unfinished run, --slurm-* options) and waits for it;
`submitit-local` uses submitit's LocalExecutor, which starts every run at once on this machine
(for testing the cluster path). Interrupting the wait leaves Slurm jobs running; rerun the same
command once they have ended to retry failures, or `collect` at any time.

Carrying runs between machines: `carry SWEEP_DIR CARRY_DIR` packs each unfinished run that has a
checkpoint into CARRY_DIR/{run_id}.tar.xz (its log, its checkpoint and its TensorBoard files, not its
final model), to be committed where the sweep folder dies with its machine (a session's machine that
the next session may not get back). A sweep given `--carry CARRY_DIR` unpacks each archive whose
checkpoint is later than the run folder's own before it starts the runs, so the run resumes from it on
any machine, and deletes a run's archive once the run is done. Pack while the sweep is stopped: a
checkpoint written during the packing can be newer than the event files packed with it.

On Slurm, a run whose job is requeued (preemption, `scontrol requeue`, a node failure) or whose
training process is killed (SIGKILL, the OOM killer: the job then requeues itself, at most
MAX_REQUEUES times, 3 unless SWEEP_MAX_REQUEUES says otherwise, and is reported failed at once after
that) continues from its last checkpoint when Slurm runs the job again, into the same
TensorBoard run, so its curves are those of an uninterrupted run; the steps since that checkpoint
are trained again. A run that reaches --timeout-min is requeued the same way by submitit (on the
USR2 signal it asks Slurm for, 90 s before the limit), up to 3 times. The sweep folder must be on a
file system that the nodes share.

Rerunning a sweep while jobs of an earlier submission are pending or running submits nothing for their
runs: each run's folder keeps the id of the job last submitted for it (`slurm_job.json`), and a run whose
job `squeue` still lists is waited for instead of submitted again. Whatever the launcher, a run trains in
one process at a time: its folder's `train.lock` is held while it trains, and a second process refuses
the run in one line.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
sys.path.insert(0, str(TOOLS))
import atari_report  # noqa: E402

REPO = TOOLS.parent
# a run killed again and again (say by the OOM killer) is reported failed after this many restarts
MAX_REQUEUES = int(os.environ.get("SWEEP_MAX_REQUEUES", 3))
REQUEUE_WAIT_S = 300  # longer than any KillWait or preemption GraceTime we know of
PRESETS = {
    "atari10": list(atari_report.ATARI10),
    "atari3": list(atari_report.ATARI3),
    "atari57": list(atari_report.RANDOM_HUMAN),
}


def env_ids(games: str, env_id_format: str) -> list[str]:
    names = PRESETS.get(games) or [g.strip() for g in games.split(",") if g.strip()]
    return [g if "/" in g or "-v" in g else env_id_format.format(game=g) for g in names]


def run_specs(args, extra: list[str]) -> list[dict]:
    """The grid as a list of plain dicts (picklable for submitit, and written into done.json)."""
    digest = hashlib.sha1(json.dumps(extra).encode()).hexdigest()[:8]
    sweep_dir = (args.root / args.name).resolve()
    specs = []
    for script in args.scripts:
        path = Path(script) if Path(script).exists() else REPO / script
        if not path.exists():
            raise SystemExit(f"no such script: {script}")
        for env_id in env_ids(args.games, args.env_id_format):
            for encoder in args.encoders:
                for seed in args.seeds:
                    run_id = f"{path.stem}__{env_id.replace('/', '_')}__{encoder}__{seed}__{digest}"
                    specs.append(
                        {
                            "run_id": run_id,
                            "script": str(path.resolve()),
                            "env_id": env_id,
                            "encoder": encoder,
                            "seed": seed,
                            "extra": extra,
                            "run_dir": str(sweep_dir / run_id),
                        }
                    )
    return specs


CHECKPOINT_LINE = re.compile(r"^checkpoint saved to .* at step ([\d,]+)$", re.MULTILINE)


def checkpoint_step(log_text: str) -> int:
    """The step of the last checkpoint that a run's log reports (0: none)."""
    steps = CHECKPOINT_LINE.findall(log_text)
    return int(steps[-1].replace(",", "")) if steps else 0


def local_checkpoint_step(run_dir: Path) -> int:
    log = run_dir / "log.txt"
    has_checkpoint = any(run_dir.glob("runs/*/checkpoint.pt"))
    return checkpoint_step(log.read_text(errors="replace")) if has_checkpoint and log.exists() else 0


def archived_step(archive: Path) -> int:
    with tarfile.open(archive, "r:xz") as tar:  # log.txt is packed first: only it is decompressed
        return checkpoint_step(tar.extractfile("log.txt").read().decode(errors="replace"))


def pack_run(run_dir: Path, archive: Path) -> None:
    """run_dir's log, checkpoint and TensorBoard files (no final model) into archive, written atomically."""
    (checkpoint,) = run_dir.glob("runs/*/checkpoint.pt")
    rest = sorted(
        p
        for p in run_dir.rglob("*")
        if p.is_file() and p.suffix not in (".pt", ".tmp", ".lock") and p.name not in ("log.txt", "slurm_job.json")
    )
    archive.parent.mkdir(parents=True, exist_ok=True)
    tmp = archive.with_name(archive.name + ".tmp")
    # preset 0: 53 MB of PQN-Hadamax checkpoint -> 42.6 MiB in 8 s on a 2-core EPYC; preset 1 gains nothing
    with tarfile.open(tmp, "w:xz", preset=0) as tar:
        for path in [run_dir / "log.txt", checkpoint, *rest]:  # the checkpoint before the events it must not outrun
            tar.add(path, arcname=str(path.relative_to(run_dir)))
    tmp.replace(archive)


def restore_run(archive: Path, run_dir: Path) -> None:
    """Replaces run_dir (an attempt with an older checkpoint or none) with the packed run."""
    tmp = run_dir.with_name(run_dir.name + ".restoring")
    shutil.rmtree(tmp, ignore_errors=True)
    with tarfile.open(archive, "r:xz") as tar:
        tar.extractall(tmp, filter="data")
    shutil.rmtree(run_dir, ignore_errors=True)
    tmp.rename(run_dir)
    with open(run_dir / "log.txt", "a") as log:
        log.write(
            f"sweep.py: restored from {archive} "
            f"(checkpoint at step {checkpoint_step((run_dir / 'log.txt').read_text())})\n"
        )


def command(spec: dict) -> list[str]:
    return [
        sys.executable,
        spec["script"],
        "--env-id",
        spec["env_id"],
        "--seed",
        str(spec["seed"]),
        "--encoder",
        spec["encoder"],
        *spec["extra"],
    ]


def last_line(path: Path) -> str:
    """The last line of a log that says something (tyro's error boxes end in a line of box drawing)."""
    lines = [ln.strip(" \t│╭╮╰╯─") for ln in path.read_text(errors="replace").splitlines()] if path.exists() else []
    return next((ln for ln in reversed(lines) if any(c.isalnum() for c in ln)), "(empty log)")


# The instruction sets that set a Hadamax run's speed on a CPU: fp32 vector width, and whether bf16 is native
# (oneDNN emulates bf16 without them, several times slower than fp32).
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def machine(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """What a run ran on, for its wall time: the CPU's name, its family and model numbers (a cloud CPU may be
    named only "AMD EPYC", for a Zen 2, 3 or 4 alike), the cores this process may use and CPU_FLAGS."""
    name, flags, numbers = "unknown", set(), {}
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and name == "unknown":
                    name = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
                elif key in ("cpu family", "model"):
                    numbers.setdefault(key, value.strip())
    except OSError:  # not Linux: the name alone
        import platform

        name = platform.processor() or platform.machine()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    model = f"family {numbers['cpu family']} model {numbers['model']}" if len(numbers) == 2 else None
    return {"cpu": name, "model": model, "cores": cores, "flags": [flag for flag in CPU_FLAGS if flag in flags]}


def describe(host: dict) -> str:
    """machine()'s record as one line: "AMD EPYC (family 25 model 17; avx2, avx512f, avx512_bf16), 2 cores"
    (records written before the model numbers were kept have none)."""
    flags = ", ".join(host["flags"]) or "none of " + ", ".join(CPU_FLAGS)
    return f"{host['cpu']} ({host['model'] + '; ' if host.get('model') else ''}{flags}), {host['cores']} cores"


def cpu_jiffies(stat: str = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) CPU time of the whole machine since boot, in jiffies; None off Linux. Steal is time the
    hypervisor gave this VM's CPUs to others: on a shared host it slows a run with nothing else running here."""
    try:
        with open(stat) as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal [guest guest_nice]: guest time is already in user and nice
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def steal_share(start: tuple[int, int] | None, end: tuple[int, int] | None) -> float | None:
    if start is None or end is None or end[1] <= start[1]:
        return None
    return round((end[0] - start[0]) / (end[1] - start[1]), 3)


def run_one(spec: dict) -> dict:
    """Train one run in its own folder and leave done.json; raises if the script failed.

    A run folder with a checkpoint (a run stopped mid-way, by Slurm or by hand) continues from it with
    --resume, into the same TensorBoard run; without one the run starts afresh."""
    run_dir = Path(spec["run_dir"])
    marker = run_dir / "done.json"
    if marker.exists():  # a resubmitted job whose run finished meanwhile
        return json.loads(marker.read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = open(run_dir / "train.lock", "w")  # held until this process ends: Slurm's kill releases it
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RuntimeError(
            f"{spec['run_id']}: another process trains this run now ({run_dir / 'train.lock'})"
        ) from None
    if marker.exists():  # finished while this process waited for its turn
        return json.loads(marker.read_text())
    checkpoints = sorted((run_dir / "runs").glob("*/checkpoint.pt"))
    if len(checkpoints) > 1:
        raise RuntimeError(f"{spec['run_id']}: {len(checkpoints)} checkpoints in {run_dir / 'runs'}, expected one")
    if checkpoints:
        cmd = [sys.executable, spec["script"], "--resume", str(checkpoints[0].relative_to(run_dir))]
    else:
        shutil.rmtree(
            run_dir / "runs", ignore_errors=True
        )  # leftovers of an attempt killed before its first checkpoint
        cmd = command(spec)
    start, load_start, host, jiffies_start = time.time(), os.getloadavg(), machine(), cpu_jiffies()
    with open(run_dir / "log.txt", "a") as log:  # appended: the log of a resumed run keeps its earlier attempts
        log.write(
            f"sweep.py: {'resuming from ' + str(checkpoints[0]) if checkpoints else 'starting'} on {describe(host)}\n"
        )
        log.flush()
        rc = subprocess.run(cmd, cwd=run_dir, stdout=log, stderr=subprocess.STDOUT).returncode
    if os.environ.get("SUBMITIT_EXECUTOR") == "slurm" and -rc in (signal.SIGKILL, signal.SIGTERM, signal.SIGUSR2):
        requeue_and_wait(spec, -rc)
    if rc != 0:
        raise RuntimeError(
            f"{spec['run_id']} exited with {rc}: {last_line(run_dir / 'log.txt')} (log: {run_dir / 'log.txt'})"
        )
    tb_runs = sorted({p.parent for p in (run_dir / "runs").glob("*/events.out.tfevents.*")})
    if len(tb_runs) != 1:
        raise RuntimeError(f"{spec['run_id']}: {len(tb_runs)} TensorBoard runs in {run_dir / 'runs'}, expected one")
    run = atari_report.read_run(tb_runs[0])
    attempts = attempt_spans(tb_runs[0])
    result = {
        **spec,
        "tb_run": str(tb_runs[0]),
        "label": run["label"],
        "game": run["game"],
        "score_tag": run["tag"],
        "final_score": run["final"],
        "wall_s": round(sum(a["wall_s"] for a in attempts), 1),
        "attempts": attempts,
        "last_attempt_wall_s": round(time.time() - start, 1),
        "machine": host,  # the last attempt's; log.txt has each
        # the load at the last attempt's start and end: what the run ran beside
        "load_avg_start": [round(x, 2) for x in load_start],
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
        "steal_share": steal_share(jiffies_start, cpu_jiffies()),  # of the machine's CPU time, last attempt
        # the code and packages of each start (new or resumed), as the script recorded them
        "provenance": provenance_of(tb_runs[0]),
    }
    tmp = marker.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(marker)  # atomic: a marker is either complete or absent
    if spec.get("results_dir"):
        save_results(result)
    if spec.get("carry_dir"):
        (Path(spec["carry_dir"]) / f"{spec['run_id']}.tar.xz").unlink(missing_ok=True)  # nothing left to carry
    return result


def provenance_of(tb_run: Path) -> list[dict]:
    """The lines of a run's provenance.jsonl (git commit, dirty flag, package versions of each start), [] where
    the script wrote none (a script from before 2026-12-24, or another program)."""
    record = Path(tb_run) / "provenance.jsonl"
    return [json.loads(line) for line in record.read_text().splitlines() if line.strip()] if record.exists() else []


def attempt_spans(tb_run: Path) -> list[dict]:
    """Each attempt of a run (the first, then each resume) as the span of its own TensorBoard event file,
    from the writer's start to its last event, oldest first. Read from the event files because an
    attempt killed with its sweep (SIGKILL, the end of a session) leaves no other record of its end;
    the time between attempts is left out, the minutes before each writer starts (building the envs)
    too, and the steps trained again after a resume are counted."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    spans = []
    for f in Path(tb_run).glob("events.out.tfevents.*"):
        times = [e.wall_time for e in EventFileLoader(str(f)).Load()]
        if times:
            spans.append((min(times), max(times)))

    def utc(t: float) -> str:
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))

    return [{"start": utc(a), "end": utc(b), "wall_s": round(b - a, 1)} for a, b in sorted(spans)]


def save_results(done: dict) -> None:
    """Copies a finished run's TensorBoard folder (without checkpoints and models), done.json and log.txt
    to {results_dir}/{run_id}/, small enough to commit; a copy that exists is kept."""
    dest = Path(done["results_dir"]) / done["run_id"]
    if dest.exists():
        return
    tmp = dest.with_name(dest.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tb_run = Path(done["tb_run"])
    shutil.copytree(tb_run, tmp / tb_run.name, ignore=shutil.ignore_patterns("*.pt", "*.tmp"))
    for name in ("done.json", "log.txt"):
        shutil.copy2(Path(done["run_dir"]) / name, tmp / name)
    tmp.rename(dest)  # whole or absent


def requeue_and_wait(spec: dict, signum: int) -> None:
    """The run was killed inside a Slurm job: let Slurm run the job again, which resumes the run.

    Slurm stops a job it requeues, preempts or cancels with SIGTERM to all its processes, which ends the
    training script, and 90 s before the time limit it sends submitit's USR2 (submitit then requeues the
    job, see run_one.checkpoint). Reporting a failure then would count a run that Slurm is about to run
    again as failed, so this waits to be stopped. A run killed alone with SIGKILL (the OOM killer, a
    person) asks Slurm to requeue its job first; `Incomplete` requeues only a job still running, never
    one that Slurm is stopping already or that was cancelled. A SIGKILL after MAX_REQUEUES restarts, or
    one whose requeue Slurm refuses, is nobody's to retry: it returns at once, and the run is failed."""
    restarts = int(os.environ.get("SLURM_RESTART_COUNT", 0))
    log = Path(spec["run_dir"]) / "log.txt"
    with open(log, "a") as f:
        f.write(
            f"sweep.py: the run was killed by signal {signum} (Slurm job {os.environ.get('SLURM_JOB_ID')}, "
            f"{restarts} restarts so far)\n"
        )
        f.flush()
        if signum == signal.SIGKILL:
            if restarts >= MAX_REQUEUES:
                f.write(
                    f"sweep.py: not requeued: killed by SIGKILL after {restarts} restarts, the most sweep.py asks "
                    f"for (SWEEP_MAX_REQUEUES={MAX_REQUEUES})\n"
                )
                return
            requeue = subprocess.run(
                ["scontrol", "requeue", "Incomplete", os.environ["SLURM_JOB_ID"]],
                stdout=f,
                stderr=subprocess.STDOUT,
                timeout=60,
            )
            if requeue.returncode != 0:
                f.write(f"sweep.py: not requeued: scontrol requeue exited with {requeue.returncode}\n")
                return
    time.sleep(REQUEUE_WAIT_S)  # Slurm kills this job well before (KillWait after its SIGTERM)
    with open(log, "a") as f:
        f.write(
            f"sweep.py: Slurm did not stop the job within {REQUEUE_WAIT_S} s "
            f"({restarts} restarts, at most {MAX_REQUEUES} asked for after a SIGKILL)\n"
        )


def resubmission(spec: dict):
    """What submitit requeues when Slurm signals a time-out or a preemption: the same run, which resumes."""
    import submitit

    return submitit.helpers.DelayedSubmission(run_one, spec)


run_one.checkpoint = resubmission  # the attribute submitit looks for (Checkpointable's protocol)


def launch(args, todo: list[dict]) -> list[str]:
    """Run the unfinished specs; returns one error message per failed run."""
    if args.launcher == "local":
        errors = []
        with ThreadPoolExecutor(args.workers) as pool:  # threads suffice: the work is in subprocesses
            futures = {pool.submit(run_one, s): s for s in todo}
            for f in as_completed(futures):
                if f.exception():
                    errors.append(str(f.exception()))
                    print(f"failed {futures[f]['run_id']}", flush=True)
                else:
                    print(f"done {futures[f]['run_id']}: {f.result()['final_score']:.2f}", flush=True)
        return errors

    import submitit

    # Jobs unpickle run_one in a fresh interpreter, which must be able to import atari_report;
    # the environment is inherited by LocalExecutor's processes and by sbatch (--export=ALL).
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TOOLS), os.environ.get("PYTHONPATH")]))
    executor = submitit.AutoExecutor(
        folder=args.root / args.name / "submitit", cluster="local" if args.launcher == "submitit-local" else "slurm"
    )
    executor.update_parameters(
        name=f"sweep_{args.name}",
        timeout_min=args.timeout_min,
        cpus_per_task=args.cpus_per_task,
        gpus_per_node=args.gpus_per_node,
        mem_gb=args.mem_gb,
        slurm_array_parallelism=args.slurm_array_parallelism,
        # requeueable even where the cluster's default is not (JobRequeue=0)
        slurm_additional_parameters={"requeue": True},
        **({"slurm_partition": args.slurm_partition} if args.slurm_partition else {}),
    )
    queued = queued_jobs(todo) if args.launcher == "submitit" else {}
    if queued:
        print(
            f"{len(queued)} runs have jobs pending or running from an earlier submission; not submitted again, "
            f"waited for: {', '.join(queued.values())}",
            flush=True,
        )
    fresh = [s for s in todo if s["run_id"] not in queued]
    jobs = executor.map_array(run_one, fresh) if fresh else []
    if fresh:
        print(f"submitted {len(jobs)} jobs: {jobs[0].job_id} ...", flush=True)
    for s, job in zip(fresh, jobs):
        record = Path(s["run_dir"]) / "slurm_job.json"
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"job_id": job.job_id}) + "\n")
    waiting = dict(zip((s["run_id"] for s in fresh), jobs))
    for s in todo:
        if s["run_id"] in queued:
            waiting[s["run_id"]] = submitit.SlurmJob(folder=executor.folder, job_id=queued[s["run_id"]])
    errors = []
    for s in todo:
        job = waiting[s["run_id"]]
        try:
            print(f"done {s['run_id']}: {job.result()['final_score']:.2f}", flush=True)
        except Exception as e:  # submitit re-raises the job's error as its whole traceback: report one line
            errors.append(job_error(s, job.job_id, str(e)))
            print(f"failed {s['run_id']}", flush=True)
    return errors


def queued_jobs(todo: list[dict]) -> dict[str, str]:
    """{run_id: job_id} of the runs whose last submitted job (slurm_job.json) Slurm still lists: pending,
    running, requeued or ending. Submitting them again would train two jobs into one run folder."""
    recorded = {}
    for s in todo:
        record = Path(s["run_dir"]) / "slurm_job.json"
        if record.exists():
            recorded[s["run_id"]] = json.loads(record.read_text())["job_id"]
    if not recorded:
        return {}
    # -r: one line per array task ("123_4"), pending ones too; squeue lists the jobs that have not ended
    squeue = subprocess.run(["squeue", "-h", "-r", "-o", "%i"], capture_output=True, text=True, timeout=60)
    if squeue.returncode != 0:
        raise SystemExit(
            f"error: squeue failed, so the jobs of an earlier submission are unknown: {squeue.stderr.strip()}"
        )
    listed = set(squeue.stdout.split())
    return {run_id: job_id for run_id, job_id in recorded.items() if job_id in listed}


def job_error(spec: dict, job_id: str, error: str) -> str:
    """One line for a failed job: the exception its traceback ends in (run_one's names the log's last line)."""
    raised = [ln for ln in error.splitlines() if re.match(r"[\w.]+(Error|Exception): ", ln)]
    if raised and raised[-1].startswith(f"RuntimeError: {spec['run_id']}"):
        return f"{spec['run_id']} (job {job_id}){raised[-1].removeprefix('RuntimeError: ' + spec['run_id'])}"
    return f"{spec['run_id']} (job {job_id}): {raised[-1] if raised else error.strip().splitlines()[0]}"


def unfit_request(args, sinfo: str) -> str | None:
    """Why no node of the partition can hold one run, or None; sinfo: `sinfo -h -N -o %P|%c|%m|%G`.

    Slurm accepts a job that asks for more than any node has and leaves it pending for ever (reason
    PartitionConfig), so the sweep would wait for ever: refuse it before submitting."""
    nodes = []
    for line in sinfo.splitlines():
        partition, cpus, mem_mb, gres = line.strip().split("|")
        default = partition.endswith("*")
        if (args.slurm_partition or "") == partition.rstrip("*") or (not args.slurm_partition and default):
            # gres like "gpu:4", "gpu:a100:4(S:0-1)" or "gpu:a100:2,gpu:v100:1,shard:8"; "(null)" for none
            gpus = sum(int(g.split("(")[0].split(":")[-1]) for g in gres.split(",") if g.startswith("gpu:"))
            nodes.append((int(cpus.rstrip("+")), int(mem_mb.rstrip("+")), gpus))
    where = f"partition {args.slurm_partition}" if args.slurm_partition else "the default partition"
    if not nodes:
        return (
            f"{where} has no nodes (sinfo lists: {', '.join(sorted({ln.split('|')[0] for ln in sinfo.splitlines()}))})"
        )
    if any(c >= args.cpus_per_task and m >= args.mem_gb * 1024 and g >= args.gpus_per_node for c, m, g in nodes):
        return None
    c, m, g = max(nodes)
    return (
        f"no node of {where} has --cpus-per-task {args.cpus_per_task}, --mem-gb {args.mem_gb} and "
        f"--gpus-per-node {args.gpus_per_node} for one run (its largest: {c} CPUs, {m // 1024} GB, {g} GPUs); "
        f"ask for what a node has"
    )


def check_cluster(args) -> None:
    """Exits with one line where sbatch would fail or leave the jobs pending for ever."""
    if not shutil.which("sbatch") or not shutil.which("sinfo"):
        raise SystemExit(
            "error: --launcher submitit needs Slurm's sbatch and sinfo on the PATH "
            "(tools/slurm_local.sh starts a one-node cluster on this machine)."
        )
    sinfo = subprocess.run(["sinfo", "-h", "-N", "-o", "%P|%c|%m|%G"], capture_output=True, text=True)
    if sinfo.returncode != 0:
        raise SystemExit(f"error: sinfo failed, is the cluster up? {(sinfo.stderr.strip().splitlines() or [''])[-1]}")
    why = unfit_request(args, sinfo.stdout)
    if why:
        raise SystemExit(f"error: {why}.")


def sweep(argv: list[str]) -> int:
    argv, extra = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True, help="the sweep's name: its folder is ROOT/NAME")
    p.add_argument("--root", type=Path, default=Path("sweeps"))
    p.add_argument("--scripts", nargs="+", default=["pqn_hadamax.py"], help="paths, or names at the repo root")
    p.add_argument("--games", default="atari10", help="atari10, atari3, atari57, or a comma list")
    p.add_argument("--env-id-format", default="{game}-v5", help="how a game name becomes an env id")
    p.add_argument("--seeds", nargs="+", type=int, default=[1])
    p.add_argument("--encoders", nargs="+", default=["hadamax"])
    p.add_argument("--launcher", choices=["local", "submitit", "submitit-local"], default="local")
    p.add_argument("--workers", type=int, default=1, help="parallel runs for --launcher local")
    p.add_argument("--dry-run", action="store_true", help="print the commands of unfinished runs and stop")
    p.add_argument(
        "--results",
        type=Path,
        help="copy each finished run's TensorBoard files (no checkpoints or "
        "models), done.json and log.txt to RESULTS/{run_id}/ as soon as it ends, e.g. to commit them",
    )
    p.add_argument(
        "--carry",
        type=Path,
        help="resume runs from the archives that `sweep.py carry` left in CARRY "
        "where they are further on than the sweep folder's, and delete a run's archive once it is done",
    )
    g = p.add_argument_group("submitit")
    g.add_argument("--timeout-min", type=int, default=24 * 60, help="time limit of one run's job")
    g.add_argument("--cpus-per-task", type=int, default=8, help="CPUs of one run")
    g.add_argument("--gpus-per-node", type=int, default=1, help="GPUs of one run (0 on a CPU cluster)")
    g.add_argument("--mem-gb", type=int, default=32, help="memory of one run, GB")
    g.add_argument("--slurm-partition", help="default: the cluster's default partition")
    g.add_argument("--slurm-array-parallelism", type=int, default=64, help="runs at once on the cluster")
    args = p.parse_args(argv)

    specs = run_specs(args, extra)
    if args.results:
        for s in specs:
            s["results_dir"] = str(args.results.resolve())
    # A run is done when its sweep folder or its --results copy holds done.json: the copy, committed,
    # outlives a sweep folder lost with its machine, and a run is never trained twice for that.
    todo = [
        s
        for s in specs
        if not (Path(s["run_dir"]) / "done.json").exists()
        and not (args.results and (args.results / s["run_id"] / "done.json").exists())
    ]
    for s in specs:
        if args.results and s not in todo and (Path(s["run_dir"]) / "done.json").exists():
            # runs finished before --results was given
            save_results(json.loads((Path(s["run_dir"]) / "done.json").read_text()) | {"results_dir": s["results_dir"]})
    print(
        f"sweep {args.name}: {len(specs)} runs, {len(specs) - len(todo)} already done, {len(todo)} to run", flush=True
    )
    for s in specs if args.carry else []:
        s["carry_dir"] = str(args.carry.resolve())
        archive = args.carry / f"{s['run_id']}.tar.xz"
        if s not in todo and not args.dry_run:
            archive.unlink(missing_ok=True)  # done, here or in its --results copy
        elif archive.exists() and not args.dry_run:
            step, here = archived_step(archive), local_checkpoint_step(Path(s["run_dir"]))
            if step > here:
                restore_run(archive, Path(s["run_dir"]))
                print(
                    f"{s['run_id']}: restored from {archive} at step {step:,} (the sweep folder's: {here:,})",
                    flush=True,
                )
    if args.dry_run:
        for s in todo:
            print(f"(cd {s['run_dir']} && {' '.join(command(s))})")
        return 0
    if args.launcher == "submitit" and todo:
        check_cluster(args)
    errors = launch(args, todo) if todo else []
    for e in errors:
        print(f"FAILED {e}", file=sys.stderr)
    return 1 if errors else 0


def collect(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sweep.py collect", description="Scores of a sweep's finished runs.")
    p.add_argument("sweep_dir", type=Path)
    p.add_argument("--csv-out", type=Path, help="per-game table for atari_report.py (mean over seeds)")
    p.add_argument(
        "--returns",
        choices=["reference", "training", "eval", "final"],
        default="reference",
        help="which returns score a run, as in atari_report.py (default: done.json's final_score, "
        "those its script's reference reports; final: the --save-model evaluation)",
    )
    args = p.parse_args(argv)
    scores: dict[str, dict[str, list[float]]] = {}
    markers = sorted(args.sweep_dir.glob("*/done.json"))
    for m in markers:
        done = json.loads(m.read_text())
        if args.returns == "reference":
            score = done["final_score"]
        else:  # the run's TensorBoard folder: where the sweep left it, else beside a --results copy of done.json
            tb_run = Path(done["tb_run"])
            try:
                score = atari_report.read_run(tb_run if tb_run.exists() else m.parent / tb_run.name, args.returns)[
                    "final"
                ]
            except (ValueError, FileNotFoundError) as e:
                raise SystemExit(f"error: {done['run_id']}: {e}") from None
        scores.setdefault(done["label"], {}).setdefault(done["game"], []).append(score)
    print(f"{len(markers)} finished runs in {args.sweep_dir}, scored on their {args.returns} returns\n")
    print(atari_report.report_text(scores, atari_report.aggregate(scores)))
    if args.csv_out:
        atari_report.write_scores_csv(scores, args.csv_out)
        print(f"\nwrote {args.csv_out}")
    return 0


def carry(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="sweep.py carry",
        description="Pack a sweep's unfinished runs, each from its "
        "last checkpoint, into CARRY_DIR/{run_id}.tar.xz for a sweep --carry CARRY_DIR "
        "on another machine; deletes the archives of runs that are done.",
    )
    p.add_argument("sweep_dir", type=Path)
    p.add_argument("carry_dir", type=Path)
    args = p.parse_args(argv)
    if not args.sweep_dir.is_dir():
        raise SystemExit(f"error: no sweep folder {args.sweep_dir}")
    for run_dir in sorted(d for d in args.sweep_dir.iterdir() if d.is_dir() and d.name != "submitit"):
        archive = args.carry_dir / f"{run_dir.name}.tar.xz"
        step = local_checkpoint_step(run_dir)
        if (run_dir / "done.json").exists():
            if archive.exists():
                archive.unlink()
                print(f"{run_dir.name}: done, its archive deleted")
        elif step == 0:
            print(f"{run_dir.name}: no checkpoint yet, nothing to carry")
        elif archive.exists() and archived_step(archive) >= step:
            print(f"{run_dir.name}: {archive} holds its checkpoint at step {step:,} already")
        else:
            pack_run(run_dir, archive)
            print(f"{run_dir.name}: packed at step {step:,} into {archive} ({archive.stat().st_size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    argv = sys.argv[1:]
    commands = {"collect": collect, "carry": carry}
    sys.exit(commands[argv[0]](argv[1:]) if argv[:1] and argv[0] in commands else sweep(argv))
