"""Runs on a cluster node as they run here (issue 43): threads follow the CPUs a process may use, a tracked run that
resumes continues its W&B run, every run records the code and packages it ran, only tested ale-py releases run, and
the sticky-action and action-set flags of Machado et al. (2018)."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import c51_hadamax as c51
import dqn_hadamax as dqn
import pqn_hadamax as pqn
import rainbow_hadamax as rainbow
from conftest import ROOT, SCRIPTS, kill_after_first_checkpoint, run_script

MODULES = {"pqn_hadamax.py": pqn, "dqn_hadamax.py": dqn, "c51_hadamax.py": c51, "rainbow_hadamax.py": rainbow}
TINY = {  # a few seconds on CartPole, with a checkpoint halfway
    "pqn_hadamax.py": "--num-envs 2 --num-eval-envs 0 --num-steps 8 --num-minibatches 2 --total-timesteps 64"
    " --checkpoint-every 32",
    "dqn_hadamax.py": "--num-envs 2 --total-timesteps 200 --learning-starts 50 --buffer-size 200 --batch-size 8"
    " --checkpoint-every 100",
    "c51_hadamax.py": "--num-envs 2 --total-timesteps 200 --learning-starts 50 --buffer-size 200 --batch-size 8"
    " --n-atoms 11 --checkpoint-every 100",
    "rainbow_hadamax.py": "--num-envs 2 --total-timesteps 200 --learning-starts 50 --buffer-size 200 --batch-size 8"
    " --n-atoms 11 --checkpoint-every 100",
}


def without_thread_settings() -> dict:
    """The environment of a user's shell: the tests' OMP_NUM_THREADS (conftest) would decide torch's threads."""
    return {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}


# ----------------------------------------------------------------------------------------------------------------
# Threads


def test_under_taskset_torch_and_the_envs_take_the_one_cpu_they_may_use():
    """Under `taskset -c 0` on a machine of several cores: libgomp sizes torch's intra-op pool by the mask (1) but its
    inter-op pool and ale-py's num_threads=0 take one thread per core of the machine; set_threads caps torch's
    pools and VecEnv the env threads at the mask's one CPU."""
    code = textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        import torch
        default = (torch.get_num_threads(), torch.get_num_interop_threads())
        import pqn_hadamax as pqn
        from ale_py.vector_env import AtariVectorEnv

        def started(make):  # threads a vector env adds to this process, once it has stepped
            before = len(os.listdir("/proc/self/task"))
            envs = make()
            envs.reset()
            time.sleep(0.2)
            return len(os.listdir("/proc/self/task")) - before, envs

        line = pqn.set_threads(pqn.Args(env_id="Breakout-v5", num_envs=4, num_eval_envs=0))
        ours, a = started(lambda: pqn.VecEnv("Breakout-v5", 4, 1))
        theirs, b = started(lambda: AtariVectorEnv("breakout", 4, num_threads=0))
        print(json.dumps(dict(default=default, now=(torch.get_num_threads(), torch.get_num_interop_threads()),
                              line=line, ours=ours, theirs=theirs, cores=os.cpu_count())))
    """).replace("import os, sys, time", "import json, os, sys, time")
    proc = subprocess.run(
        ["taskset", "-c", "0", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env=without_thread_settings(),
    )
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout.splitlines()[-1])
    assert seen["default"][0] == 1  # libgomp reads the mask
    assert seen["default"][1] == seen["cores"]  # the inter-op pool does not
    assert seen["now"] == [1, 1]
    assert seen["line"] == "1 CPU for this process: 1 torch thread, 1 env thread"
    assert seen["ours"] == 1
    assert seen["theirs"] == min(4, seen["cores"])  # ale-py's default: the machine's cores


def test_a_run_says_its_threads_first_and_env_threads_sets_them(tmp_path):
    flags = ["--env-id", "Breakout-v5", "--no-cuda", *TINY["pqn_hadamax.py"].split()]
    proc = subprocess.run(
        ["taskset", "-c", "0", sys.executable, str(ROOT / "pqn_hadamax.py"), *flags, "--env-threads", "2"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env=without_thread_settings(),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0] == "1 CPU for this process: 1 torch thread, 2 env threads"
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert json.loads((run_dir / "args.json").read_text())["env_threads"] == 2


# ----------------------------------------------------------------------------------------------------------------
# Weights & Biases


def stand_in_wandb(tmp_path) -> dict:
    """A `wandb` module that writes each init's arguments to a file: wandb is optional and needs a network."""
    package = tmp_path / "stand_in" / "wandb"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(
        "import json, os\n"
        "def init(**kwargs):\n"
        "    kwargs.pop('config')\n"
        "    with open(os.environ['STAND_IN_WANDB_LOG'], 'a') as f:\n"
        "        f.write(json.dumps(kwargs) + '\\n')\n"
    )
    log = tmp_path / "wandb_inits.jsonl"
    return os.environ | {"PYTHONPATH": str(package.parent), "STAND_IN_WANDB_LOG": str(log)}


@pytest.mark.parametrize("script", SCRIPTS)
def test_track_with_resume_continues_the_same_wandb_run(tmp_path, monkeypatch, script):
    env = stand_in_wandb(tmp_path)
    for name in ("PYTHONPATH", "STAND_IN_WANDB_LOG"):
        monkeypatch.setenv(name, env[name])  # kill_after_first_checkpoint's process inherits them
    flags = ["--env-id", "CartPole-v1", "--no-cuda", "--track", *TINY[script].split()]
    checkpoint = kill_after_first_checkpoint(script, flags, tmp_path)
    run_script(script, "--resume", str(checkpoint.relative_to(tmp_path)), cwd=tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    run_script(script, *flags, cwd=other)
    first, resumed, new = [json.loads(line) for line in open(env["STAND_IN_WANDB_LOG"])]
    assert first["id"] and resumed["id"] == first["id"] and new["id"] != first["id"]
    assert first["resume"] == resumed["resume"] == "allow" and resumed["name"] == first["name"]
    assert torch.load(checkpoint, weights_only=False)["wandb_id"] == first["id"]


# ----------------------------------------------------------------------------------------------------------------
# Provenance


@pytest.mark.parametrize("script", SCRIPTS)
def test_args_json_and_each_start_record_the_code_and_packages(tmp_path, script):
    flags = ["--env-id", "CartPole-v1", "--no-cuda", *TINY[script].split()]
    checkpoint = kill_after_first_checkpoint(script, flags, tmp_path)
    resumed_at = torch.load(checkpoint, weights_only=False)["global_step"]
    run_script(script, "--resume", str(checkpoint.relative_to(tmp_path)), cwd=tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    recorded = json.loads((run_dir / "args.json").read_text())["provenance"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    status = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    )
    if head.returncode == 0:
        assert recorded["git_commit"] == head.stdout.strip()
        assert recorded["git_dirty"] == (status.stdout.strip() != "")
    else:  # an archive of the tree, not a clone
        assert recorded["git_commit"] == "not a git checkout"
    assert recorded["script_sha256"] == hashlib.sha256((ROOT / script).read_bytes()).hexdigest()
    assert recorded["torch"] == torch.__version__ and recorded["numpy"] == np.__version__
    import ale_py
    import gymnasium

    assert recorded["ale-py"] == ale_py.__version__ and recorded["gymnasium"] == gymnasium.__version__
    starts = [json.loads(line) for line in (run_dir / "provenance.jsonl").read_text().splitlines()]
    assert [s["step"] for s in starts] == [0, resumed_at]
    assert all(s["git_commit"] == recorded["git_commit"] for s in starts)


def test_a_copied_script_outside_git_says_so(tmp_path):
    (tmp_path / "pqn_hadamax.py").write_bytes((ROOT / "pqn_hadamax.py").read_bytes())
    env = os.environ | {"GIT_CEILING_DIRECTORIES": str(tmp_path.parent)}  # no repository above tmp_path either
    flags = ["--env-id", "CartPole-v1", "--no-cuda", *TINY["pqn_hadamax.py"].split()]
    proc = subprocess.run(
        [sys.executable, "pqn_hadamax.py", *flags], cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    recorded = json.loads((run_dir / "args.json").read_text())["provenance"]
    assert recorded["git_commit"] == "not a git checkout" and recorded["git_dirty"] is None


# ----------------------------------------------------------------------------------------------------------------
# ale-py versions


def test_requirements_admit_only_the_tested_ale_py_and_the_scripts_agree():
    from packaging.requirements import Requirement

    (line,) = [ln for ln in (ROOT / "requirements.txt").read_text().splitlines() if ln.startswith("ale-py")]
    spec = Requirement(line.split("#")[0].strip()).specifier
    for version, works in [("0.10.2", False), ("0.11.0", False), ("0.11.2", False), ("0.12.0", False)]:
        assert (version in spec) == works, version
    assert "0.12.1" in spec and "0.12.9" in spec and "0.13.0" not in spec
    for module in MODULES.values():
        assert module.ALE_PY_TESTED == pqn.ALE_PY_TESTED
    import ale_py

    assert ale_py.__version__ in spec  # what this machine runs


def test_the_scripts_refuse_an_untested_ale_py_in_one_line(capsys):
    for version in ("0.11.0", "0.11.2", "0.12.0"):
        with pytest.raises(SystemExit, match=rf"error: ale-py {version} is older than 0.12.1.*0.11.0 lacks"):
            pqn.check_ale_py(version)
    pqn.check_ale_py("0.12.1")
    assert capsys.readouterr().err == ""
    pqn.check_ale_py("0.13.0")
    assert "newer than the 0.12 releases" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------------
# Sticky actions and the full action set


def test_full_action_space_gives_all_18_actions_and_the_video_replays_them(capsys):
    """The recording's emulator plays the full set's actions too: a whole game of random ones stays in step."""
    envs = pqn.VecEnv("Breakout-v5", 1, seed=3, life_loss=False, full_action_space=True)
    assert envs.num_actions == 18
    envs.reset()
    recorder = pqn.GameRecorder(envs, "breakout")
    rng = np.random.default_rng(0)
    steps = 0
    while recorder.recording and steps < 20_000:
        _, reward, _, _, _, (ended, _, _), executed = envs.step(rng.integers(0, 18, 1))
        recorder.step(int(executed[0]), float(reward[0]), int(envs.lives[0]), 0 in ended)
        steps += 1
    envs.close()
    assert "fell out of step" not in capsys.readouterr().err
    assert 0 in ended and len(recorder.frames) == steps + 1 > 100


def test_sticky_actions_change_the_games_played():
    """With --repeat-action-probability 0.25 the same actions and seed play another game than without: ale-py
    repeats an env's last action on a quarter of the frames."""

    def frames(probability):
        envs = pqn.VecEnv("Breakout-v5", 2, seed=7, repeat_action_probability=probability)
        obs = [envs.reset()]
        rng = np.random.default_rng(1)
        for _ in range(200):
            obs.append(envs.step(rng.integers(0, envs.num_actions, 2))[0])
        envs.close()
        return np.stack(obs)

    plain, again, sticky = frames(0.0), frames(0.0), frames(0.25)
    assert np.array_equal(plain, again) and not np.array_equal(plain, sticky)


@pytest.mark.parametrize("script", SCRIPTS)
def test_sticky_actions_and_the_action_set_reach_args_json_and_the_final_evaluation(tmp_path, monkeypatch, script):
    module = MODULES[script]
    made = []
    real = module.VecEnv

    def recording_vec_env(*a, **k):
        made.append(k)
        return real(*a, **k)

    monkeypatch.setattr(module, "VecEnv", recording_vec_env)
    args = module.Args(env_id="Breakout-v5", repeat_action_probability=0.25, full_action_space=True, eval_episodes=1)
    assert module.env_options(args) == dict(repeat_action_probability=0.25, full_action_space=True, num_threads=0)
    flags = ["--env-id", "Breakout-v5", "--no-cuda", "--repeat-action-probability", "0.25", "--full-action-space"]
    proc = run_script(script, *flags, *TINY[script].split(), "--save-model", "--eval-episodes", "1", cwd=tmp_path)
    (run_dir,) = (tmp_path / "runs").iterdir()
    saved = json.loads((run_dir / "args.json").read_text())
    assert saved["repeat_action_probability"] == 0.25 and saved["full_action_space"] is True
    assert "18 actions" in proc.stdout
    # the final evaluation's envs get the same settings
    q = lambda obs: torch.zeros(obs.shape[0], 18)
    module.evaluate(q, "Breakout-v5", 1, 0, torch.device("cpu"), 0.0, module.RELAUNCH, options=module.env_options(args))
    assert made[-1]["repeat_action_probability"] == 0.25 and made[-1]["full_action_space"] is True


# ----------------------------------------------------------------------------------------------------------------
# CUDA graphs, simulated on the CPU

# Each script's main() with --compile on "a GPU": compile_networks takes its CUDA branch (the device it is given
# says "cuda"), and torch.compile returns a stand-in for a CUDA-graph module that, at every call of any compiled
# pass, overwrites (with NaN) what every earlier call returned, as a new CUDA-graph generation may reuse their
# memory. A script that read a compiled output after a later call would then train on NaN and differ from
# its eager run.
CUDA_GRAPH_STAND_IN = """
import sys, types, torch
sys.path.insert(0, {root!r})
import {module} as m

returned = []


class OverwrittenLikeCudaGraphs:
    def __init__(self, fn):
        self.fn = fn

    def __getattr__(self, name):  # .parameters() and the like, as an OptimizedModule gives them
        return getattr(self.fn, name)

    def __call__(self, *args, **kwargs):
        with torch.no_grad():
            for output in returned:
                output.fill_(float("nan"))
        returned.clear()
        output = self.fn(*args, **kwargs)
        returned.append(output)
        return output


torch.compile = lambda fn, **options: OverwrittenLikeCudaGraphs(fn)
cuda_branch = m.compile_networks
on_a_gpu = types.SimpleNamespace(type="cuda")
m.compile_networks = lambda *networks_and_device: cuda_branch(*networks_and_device[:-1], on_a_gpu)
sys.argv = [{script!r}, *{flags!r}]
m.main()
"""


@pytest.mark.parametrize("script", SCRIPTS)
def test_no_compiled_output_is_read_after_a_later_compiled_call(tmp_path, script):
    from conftest import read_run

    flags = ["--env-id", "CartPole-v1", "--no-cuda", "--seed", "3", *TINY[script].split()]
    eager, graphs = tmp_path / "eager", tmp_path / "graphs"
    eager.mkdir(), graphs.mkdir()
    run_script(script, *flags, cwd=eager)
    code = CUDA_GRAPH_STAND_IN.format(root=str(ROOT), module=script[:-3], script=script, flags=flags + ["--compile"])
    proc = subprocess.run([sys.executable, "-c", code], cwd=graphs, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "--compile: compiled with CUDA graphs" in proc.stdout
    (_, expected), (_, seen) = read_run(eager), read_run(graphs)
    expected.pop("charts/SPS"), seen.pop("charts/SPS")
    assert any(tag.startswith("losses/") for tag in seen) and seen == expected


@pytest.mark.slow
def test_the_gpu_check_s_compile_rows_run_and_judge_here(tmp_path):
    """benchmarks/compile_check.py (gpu_check.sh's step 3a) on the CPU, where --compile compiles DQN's no-grad
    passes on CartPole: both runs end, the first losses agree, and the table and JSON say so."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "compile_check.py"), "--device", "cpu", "--precision", "fp32"]
        + ["--env-id", "CartPole-v1", "--scripts", "dqn", "--row-timeout", "400", "--out", str(tmp_path / "runs")]
        + ["--markdown", str(tmp_path / "compile.md"), "--json", str(tmp_path / "compile.json")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (row,) = json.loads((tmp_path / "compile.json").read_text())
    assert row["verdict"] == "ok" and row["eager_exit"] == row["compile_exit"] == 0
    assert len(row["eager_losses"]) == len(row["compile_losses"]) >= 5 and row["relative_differences"][0] <= 1e-3
    table = (tmp_path / "compile.md").read_text()
    assert "| dqn_hadamax.py | fp32 |" in table and table.rstrip().endswith("| ok |")


# ----------------------------------------------------------------------------------------------------------------
# tools/slurm_local.sh: the daemons it stops are the ones it started


def slurm_local(run_dir, *args):
    env = os.environ | {"SLURM_LOCAL_RUN": str(run_dir)}
    cmd = ["bash", str(ROOT / "tools" / "slurm_local.sh"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)


def test_slurm_local_leaves_alone_a_process_that_reuses_a_daemon_s_pid(tmp_path):
    """A pid file outliving its daemons (a reboot, a restarted container) names pids that other processes, even
    of the same name, now hold: status must not call them ours and stop must not kill them. Only a process
    whose pid, name, start time and boot all match the file is stopped."""
    impostor = tmp_path / "slurmd"  # a process named like the daemon: a copy of sleep
    impostor.write_bytes(open("/bin/sleep", "rb").read())
    impostor.chmod(0o755)
    proc = subprocess.Popen([str(impostor), "300"])
    try:
        fields = open(f"/proc/{proc.pid}/stat").read().rsplit(")", 1)[1].split()
        start, boot = fields[19], open("/proc/sys/kernel/random/boot_id").read().strip()
        assert open(f"/proc/{proc.pid}/comm").read().strip() == "slurmd"
        pids = tmp_path / "pids"
        for stale in (
            f"slurmd {proc.pid}",  # the old format: pid and name alone
            f"slurmd {proc.pid} {int(start) - 1} {boot}",  # the pid of an earlier process
            f"slurmd {proc.pid} {start} 00000000-0000-0000-0000-000000000000",  # of an earlier boot
        ):
            pids.write_text(stale + "\n")
            status = slurm_local(tmp_path, "status")
            assert status.returncode == 1 and status.stdout.strip() == "slurm_local: not running", stale
            stop = slurm_local(tmp_path, "stop")
            assert stop.returncode == 0 and proc.poll() is None, stale + stop.stdout + stop.stderr
            assert f"slurmd ({proc.pid}) is no longer the daemon this script started; left alone" in stop.stdout
            assert not pids.exists()
        pids.write_text(f"slurmd {proc.pid} {start} {boot}\n")  # the process itself: it is stopped
        assert slurm_local(tmp_path, "status").stdout.startswith(f"slurm_local: running (slurmd {proc.pid})")
        stop = slurm_local(tmp_path, "stop")
        assert stop.returncode == 0 and f"stopped slurmd ({proc.pid})" in stop.stdout, stop.stdout + stop.stderr
        assert proc.wait(timeout=10) == -15
    finally:
        proc.kill()
