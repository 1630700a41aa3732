"""Speed of every script against the bound its env and its learner set, measured in one run.

    python benchmarks/speed.py              # the full table (tens of minutes on 2 cores)
    python benchmarks/speed.py --quick      # under 3 minutes: fewer rows, shorter rollouts and runs
    python benchmarks/speed.py --rows pqn:hadamax:bf16+compile pqn:nature:fp32

A row is script:encoder:switches (switches: fp32 or bf16, `+compile` for --compile). For each row:

- env-only: the script's VecEnv (its training and eval envs) stepped with random actions, counted in
  training agent steps/s (the eval envs ride along, as in the script).
- learner-only: the script's acting and training work on random uint8 frames, in agent steps/s.
  PQN: one update as the script does it (its own `act`, `max_q`, `lambda_returns` and
  `train_on_rollout`): num_steps acting passes over all envs, one bootstrap pass and
  update_epochs x num_minibatches train steps, per num_envs x num_steps agent steps.
  DQN, C51, Rainbow: one acting pass at batch num_envs + num_eval_envs per env step, plus one train
  step at batch 32 per train_frequency agent steps. That train step is the network work of theirs
  (target forwards without gradient: one, two for Rainbow's double-Q; the online forward, backward,
  Adam step); their loss heads (projection, priorities) and replay sampling are left to end-to-end.
- bound = 1 / (1/env-only + 1/learner-only): the rate of a loop that spends nothing beyond both.
- end-to-end: the script run as a subprocess on a short real run (Breakout-v5). The rate is taken from
  the wall times of its TensorBoard `charts/SPS` points: (last step - first step) / (last time -
  first time). The first point is logged after the first update (PQN) or after learning starts plus
  100 steps (DQN family), so start-up, compilation and warm-up fall before it and are excluded.
- efficiency = end-to-end / bound.
- GFLOP/step: FlopCounterMode on one acting pass and one train step at the batch sizes used,
  per agent step; GFLOP/s = that x end-to-end rate; % peak is against a matmul measured in this run
  in the row's precision (fp32 or bf16).
- peak RSS: ru_maxrss of the end-to-end subprocess (os.wait4 on that child).

Every measurement runs in its own fresh process (allocator settings and threads as in the script).
Timings on a shared machine are noisy: compare rows of one run, and see the load printed with the table.
"""

import argparse
import copy
import dataclasses
import importlib
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPTS = {"pqn": "pqn_hadamax", "dqn": "dqn_hadamax", "c51": "c51_hadamax", "rainbow": "rainbow_hadamax"}
FULL_ROWS = ["pqn:hadamax:fp32", "pqn:hadamax:bf16", "pqn:hadamax:fp32+compile", "pqn:hadamax:bf16+compile",
             "pqn:nature:fp32", "pqn:nature:bf16",
             "dqn:hadamax:fp32", "dqn:nature:fp32", "c51:hadamax:fp32", "c51:nature:fp32",
             "rainbow:hadamax:fp32", "rainbow:nature:fp32",
             "dqn:nature:fp32+compile", "c51:nature:fp32+compile", "rainbow:nature:fp32+compile"]
# One row per script under 3 minutes: ale-py builds its 132 PQN envs serially (about 20 s per process),
# and the Hadamax rows of the DQN family act at batch 1 + 4 eval envs (slow per step), so full runs only.
QUICK_ROWS = ["pqn:hadamax:fp32", "pqn:nature:fp32", "dqn:nature:fp32", "c51:nature:fp32", "rainbow:nature:fp32"]


@dataclasses.dataclass
class Sizes:
    """Run lengths. PQN keeps 128 envs and minibatches of 128 (the per-step work of the real config);
    --quick only shortens the rollout, so the bootstrap pass weighs a little more."""
    pqn_num_steps: int = 32
    pqn_updates_timed: int = 2  # learner-only, after one warm-up update
    pqn_updates_e2e: int = 3  # end-to-end; the rate spans the updates after the first
    dqn_learning_starts: int = 200
    dqn_steps_after_start: int = 500  # SPS points every 100 iterations (Rainbow: every 100 gradient steps)
    rainbow_steps_after_start: int = 900
    dqn_train_steps_timed: int = 8
    env_steps_timed: int = 40


QUICK = Sizes(pqn_num_steps=4, pqn_updates_timed=1, pqn_updates_e2e=2, dqn_learning_starts=100,
              dqn_steps_after_start=200, rainbow_steps_after_start=900, dqn_train_steps_timed=4, env_steps_timed=20)


def parse_row(row: str) -> dict:
    script, encoder, switches = row.split(":")
    parts = switches.split("+")
    return dict(row=row, script=script, module=SCRIPTS[script], encoder=encoder, precision=parts[0],
                compile="compile" in parts[1:])


# --------------------------------------------------------------------------------------------------
# Workers: each runs in a fresh process and prints one line "RESULT {json}".
# --------------------------------------------------------------------------------------------------
def import_script(module: str):
    sys.path.insert(0, str(ROOT))
    return importlib.import_module(module)


def script_args(mod, spec: dict, env_id: str, sizes: Sizes):
    """The script's Args with the row's switches and the benchmark's PQN sizes."""
    fields = {f.name for f in dataclasses.fields(mod.Args)}
    kwargs = dict(env_id=env_id, encoder=spec["encoder"], precision=spec["precision"], cuda=False)
    if spec["compile"]:
        if "compile" not in fields:
            raise SystemExit(f"{spec['module']} has no --compile")
        kwargs["compile"] = True
    if spec["script"] == "pqn":
        kwargs.update(num_steps=sizes.pqn_num_steps, num_minibatches=sizes.pqn_num_steps)  # minibatches of num_envs
    return mod.Args(**kwargs)


def worker_peak(_spec, _env_id, _sizes) -> dict:
    """Best-of matmul throughput in fp32 and bf16 (GFLOP/s), the ceiling the % peak columns use."""
    import torch

    out = {}
    n = 2048
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        for _ in range(3):
            a @ b
        best = float("inf")
        for _ in range(10):
            start = time.perf_counter()
            for _ in range(4):
                a @ b
            best = min(best, (time.perf_counter() - start) / 4)
        out[name] = 2 * n**3 / best / 1e9
    return out


def worker_env(spec, env_id, sizes) -> dict:
    import numpy as np

    mod = import_script(spec["module"])
    args = script_args(mod, spec, env_id, sizes)
    n, total = args.num_envs, args.num_envs + args.num_eval_envs
    envs = mod.VecEnv(env_id, total, 1)
    envs.reset()
    rng = np.random.default_rng(0)
    steps = max(sizes.env_steps_timed, 2000 // total)
    for _ in range(max(5, steps // 8)):
        envs.step(rng.integers(0, envs.num_actions, total))
    start = time.perf_counter()
    for _ in range(steps):
        envs.step(rng.integers(0, envs.num_actions, total))
    elapsed = time.perf_counter() - start
    envs.close()
    return dict(env_sps=n * steps / elapsed, num_envs=n, num_eval_envs=total - n)


def count_flops(fn) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def learner_setup(spec, env_id, sizes):
    """The script module, its Args for the row, the CPU, and the env's frame shape and action count,
    with the script's allocator setting applied as the script applies it."""
    import torch

    mod = import_script(spec["module"])
    args = script_args(mod, spec, env_id, sizes)
    mod.tune_malloc()
    torch.manual_seed(0)
    envs = mod.VecEnv(env_id, 1, 0)
    obs_shape, num_actions = envs.single_observation_space.shape, envs.num_actions
    envs.close()
    return mod, args, torch.device("cpu"), obs_shape, num_actions


def worker_learner_pqn(spec, env_id, sizes) -> dict:
    import torch

    mod, args, device, obs_shape, num_actions = learner_setup(spec, env_id, sizes)
    for name in ("act", "max_q", "train_step", "train_on_rollout", "make_optimizer", "compile_networks"):
        if not hasattr(mod, name):
            raise SystemExit(f"{spec['module']} lacks {name}(): the benchmark measures the script's own functions")
    n, T = args.num_envs, args.num_steps
    total = n + args.num_eval_envs
    bf16 = args.precision == "bf16"
    encoder = mod.make_encoder(obs_shape, args.encoder, args.hadamard, args.maxpool, args.activation, args.depth)
    q_network = mod.QNetwork(encoder, num_actions).to(device, memory_format=torch.channels_last)
    optimizer = mod.make_optimizer(q_network, args.learning_rate)
    acting, training = mod.compile_networks(q_network, device) if args.compile else (q_network, q_network)

    obs = torch.randint(0, 256, (total,) + obs_shape, dtype=torch.uint8, device=device)
    rollout_obs = torch.zeros((T, n) + obs_shape, dtype=torch.uint8, device=device)
    rollout_actions = torch.zeros((T, n), dtype=torch.long, device=device)
    rollout_q_max = torch.zeros((T, n), device=device)
    rewards = torch.randint(-1, 2, (T, n), device=device).float()
    dones = (torch.rand((T, n), device=device) < 0.01).float()
    times = {"act": 0.0, "train": 0.0}

    def one_update():
        start = time.perf_counter()
        for step in range(T):
            actions, q_max = mod.act(acting, obs, 0.1, n, num_actions, bf16)
            rollout_obs[step] = obs[:n]
            rollout_actions[step] = actions[:n]
            rollout_q_max[step] = q_max
            actions.cpu().numpy()  # the host copy the env step needs
        last_q_max = mod.max_q(acting, obs, bf16)[:n]
        returns = mod.lambda_returns(rewards, dones, rollout_q_max, last_q_max, args.gamma, args.q_lambda)
        middle = time.perf_counter()
        loss, q = mod.train_on_rollout(training, optimizer, rollout_obs.reshape((-1,) + obs_shape),
                                       rollout_actions.reshape(-1), returns.reshape(-1), args.update_epochs,
                                       args.num_minibatches, args.max_grad_norm, bf16)
        loss.item()
        end = time.perf_counter()
        times["act"] += middle - start
        times["train"] += end - middle

    warm_start = time.perf_counter()
    one_update()
    warm_up = time.perf_counter() - warm_start
    times.update(act=0.0, train=0.0)
    start = time.perf_counter()
    for _ in range(sizes.pqn_updates_timed):
        one_update()
    elapsed = time.perf_counter() - start

    minibatch = n * T // args.num_minibatches
    act_flops = count_flops(lambda: mod.max_q(q_network, obs, bf16))
    scratch = copy.deepcopy(q_network)
    scratch_optimizer = mod.make_optimizer(scratch, args.learning_rate)
    train_flops = count_flops(lambda: mod.train_step(scratch, scratch_optimizer, rollout_obs[0][:minibatch],
                                                     rollout_actions[0][:minibatch], rewards[0][:minibatch],
                                                     args.max_grad_norm, bf16))
    flops_per_update = (T + 1) * act_flops + args.update_epochs * args.num_minibatches * train_flops
    steps = sizes.pqn_updates_timed * n * T
    return dict(learner_sps=steps / elapsed, act_share=times["act"] / elapsed, warm_up_s=warm_up,
                act_samples_per_s=sizes.pqn_updates_timed * (T + 1) * total / times["act"],
                train_samples_per_s=sizes.pqn_updates_timed * args.update_epochs * n * T / times["train"],
                flops_per_step=flops_per_update / (n * T), act_flops=act_flops, train_flops=train_flops)


def build_dqn_family_network(mod, args, obs_shape, num_actions):
    if hasattr(mod, "make_network"):
        return mod.make_network(obs_shape, num_actions, args)
    encoder = mod.make_encoder(obs_shape, args.encoder, args.hadamard, args.maxpool, args.activation, args.depth)
    return mod.QNetwork(encoder, num_actions)


def worker_learner_dqn(spec, env_id, sizes) -> dict:
    import torch
    import torch.nn as nn

    mod, args, device, obs_shape, num_actions = learner_setup(spec, env_id, sizes)
    bf16 = args.precision == "bf16"
    net = build_dqn_family_network(mod, args, obs_shape, num_actions).to(device, memory_format=torch.channels_last)
    target = copy.deepcopy(net)
    optimizer = mod.make_optimizer(net, args.learning_rate, getattr(args, "adam_eps", 1e-8))
    total = args.num_envs + args.num_eval_envs
    acting_obs = torch.randint(0, 256, (total,) + obs_shape, dtype=torch.uint8)
    obs = torch.randint(0, 256, (args.batch_size,) + obs_shape, dtype=torch.uint8)
    next_obs = torch.randint(0, 256, (args.batch_size,) + obs_shape, dtype=torch.uint8)

    def network_passes(online, tgt):
        """(acting, training, no-grad passes on next obs) as the script calls them, compiled under --compile."""
        if spec["script"] == "rainbow":  # acting: noisy rows then greedy ones; next obs: target and online nets
            acting, training, target_pass, online_q = (mod.compile_networks(online, tgt, device) if args.compile
                                                       else (online.act, online, tgt, online.q_values))
            return (lambda x: acting(x, args.num_envs)), training, [target_pass, online_q]
        if spec["script"] == "c51":
            acting, training, target_pass = (mod.compile_networks(online, tgt, device) if args.compile
                                             else (online, online.logits, tgt.logits))
            return acting, training, [target_pass]
        acting, training, target_pass = mod.compile_networks(online, tgt, device) if args.compile else (online, online, tgt)
        return acting, training, [target_pass]

    acting, training, next_obs_passes = network_passes(net, target)

    def act(acting=acting):
        with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            out = acting(acting_obs).float()
        out.reshape(total, -1).argmax(1).cpu().numpy()

    def train(model=net, forward=training, passes=next_obs_passes, opt=optimizer):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            for next_pass in passes:
                next_pass(next_obs).float()
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            loss = forward(obs).float().square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if hasattr(args, "max_grad_norm"):
            nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
        opt.step()

    def timed(fn, reps):
        fn()
        fn()
        start = time.perf_counter()
        for _ in range(reps):
            fn()
        return (time.perf_counter() - start) / reps

    t_act = timed(act, 4 * sizes.dqn_train_steps_timed)
    t_train = timed(train, sizes.dqn_train_steps_timed)
    per_step = t_act / args.num_envs + t_train / args.train_frequency
    scratch, scratch_target = copy.deepcopy(net), copy.deepcopy(target)
    args.compile = False  # FLOPs of the eager passes (FlopCounterMode does not see into compiled graphs)
    scratch_acting, scratch_forward, scratch_passes = network_passes(scratch, scratch_target)
    act_flops = count_flops(lambda: act(scratch_acting))
    train_flops = count_flops(lambda: train(scratch, scratch_forward, scratch_passes, mod.make_optimizer(scratch, args.learning_rate)))
    return dict(learner_sps=1.0 / per_step, act_share=t_act / args.num_envs / per_step,
                act_samples_per_s=total / t_act, train_samples_per_s=args.batch_size / t_train,
                flops_per_step=act_flops / args.num_envs + train_flops / args.train_frequency,
                act_flops=act_flops, train_flops=train_flops)


WORKERS = {"peak": worker_peak, "env": worker_env, "learner_pqn": worker_learner_pqn, "learner_dqn": worker_learner_dqn}


def run_worker(kind: str, spec: dict, env_id: str, quick: bool, timeout: float) -> dict:
    cmd = [sys.executable, __file__, "--worker", kind, "--spec", json.dumps(spec), "--env-id", env_id]
    if quick:
        cmd.append("--quick")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise RuntimeError(f"{kind} worker for {spec.get('row', '')} failed: {tail}")


# --------------------------------------------------------------------------------------------------
# End-to-end: the script itself on a short real run.
# --------------------------------------------------------------------------------------------------
def e2e_flags(spec: dict, env_id: str, sizes: Sizes, mod_args) -> tuple[list[str], int]:
    """The script's flags for a short real run, and the agent step after which rates count."""
    flags = ["--env-id", env_id, "--no-cuda", "--encoder", spec["encoder"], "--precision", spec["precision"]]
    if spec["compile"]:
        flags.append("--compile")
    if spec["script"] == "pqn":
        n, T = mod_args.num_envs, sizes.pqn_num_steps
        flags += ["--num-steps", str(T), "--num-minibatches", str(T),
                  "--total-timesteps", str(n * T * sizes.pqn_updates_e2e)]
        return flags, n * T  # the first SPS point, at the end of the first update
    after = sizes.rainbow_steps_after_start if spec["script"] == "rainbow" else sizes.dqn_steps_after_start
    starts = max(sizes.dqn_learning_starts, mod_args.batch_size)
    flags += ["--learning-starts", str(starts), "--buffer-size", str(max(1000, 2 * (starts + after))),
              "--total-timesteps", str(starts + after)]
    return flags, starts + 1  # the first SPS point after learning starts


def sps_points(run_dir: pathlib.Path) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.wall_time) for e in acc.Scalars("charts/SPS")]


def run_e2e(spec: dict, env_id: str, sizes: Sizes, timeout: float) -> dict:
    sys.path.insert(0, str(ROOT))
    mod_args = importlib.import_module(spec["module"]).Args()
    flags, first_step = e2e_flags(spec, env_id, sizes, mod_args)
    with tempfile.TemporaryDirectory(prefix="speed_") as tmp:
        start = time.time()
        with open(f"{tmp}/stdout", "w") as out, open(f"{tmp}/stderr", "w") as err:
            proc = subprocess.Popen([sys.executable, str(ROOT / f"{spec['module']}.py"), *flags], cwd=tmp,
                                    stdout=out, stderr=err)
        # wait4 on this very child gives its own peak RSS (RUSAGE_CHILDREN would fold in earlier children).
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.time() - start > timeout:
                proc.kill()
                os.wait4(proc.pid, 0)
                proc.returncode = -9
                raise RuntimeError(f"end-to-end run timed out after {timeout:.0f} s")
            time.sleep(0.2)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.time() - start
        if proc.returncode != 0:
            lines = pathlib.Path(f"{tmp}/stderr").read_text().strip().splitlines() or [""]
            raise RuntimeError(f"exited {proc.returncode}: {lines[-1]}")
        (run_dir,) = (pathlib.Path(tmp) / "runs").iterdir()
        points = [(s, t) for s, t in sps_points(run_dir) if s >= first_step]
    if len(points) < 2:
        raise RuntimeError(f"fewer than 2 charts/SPS points after step {first_step}")
    (s0, t0), (s1, t1) = points[0], points[-1]
    return dict(e2e_sps=(s1 - s0) / (t1 - t0), e2e_steps=s1 - s0, e2e_wall_s=wall, flags=" ".join(flags),
                peak_rss_mb=usage.ru_maxrss / 1024)


# --------------------------------------------------------------------------------------------------
# The table.
# --------------------------------------------------------------------------------------------------
def machine() -> str:
    import torch

    cpu = platform.processor()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"


def load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def fmt(value, spec="{:,.0f}"):
    return spec.format(value) if isinstance(value, (int, float)) else "–"


def markdown(meta: dict, rows: list[dict]) -> str:
    lines = [f"Machine: {meta['machine']}. Matmul peak in this run: fp32 {meta['peak']['fp32']:,.0f}, "
             f"bf16 {meta['peak']['bf16']:,.0f} GFLOP/s. Load average (1/5/15 min) at start {meta['load_start']}, "
             f"at end {meta['load_end']}. Mode: {meta['mode']}, {meta['env_id']}, {meta['date']}.", "",
             "| script | encoder | switches | env-only | learner-only | bound | end-to-end | efficiency "
             "| GFLOP/step | GFLOP/s | % peak | peak RSS MB |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        head = f"| {r['module']}.py | {r['encoder']} | {r['switches']} "
        if r.get("status"):
            lines.append(head + f"| {r['status']} |" + " |" * 9)
            continue
        eff = fmt(r.get("efficiency"), "{:.0%}")
        lines.append(head + f"| {fmt(r.get('env_sps'))} | {fmt(r.get('learner_sps'))} | {fmt(r.get('bound_sps'))} "
                     f"| {fmt(r.get('e2e_sps'))} | {eff} | {fmt(r.get('flops_per_step', 0) / 1e9, '{:.3f}')} "
                     f"| {fmt(r.get('gflops'), '{:,.1f}')} | {fmt(r.get('peak_share'), '{:.0%}')} "
                     f"| {fmt(r.get('peak_rss_mb'))} |")
    lines += ["", "Agent steps/s (Atari frames/s = 4x). bound = 1 / (1/env-only + 1/learner-only); efficiency = "
              "end-to-end / bound; GFLOP/s and % peak from end-to-end. Errors, where any, follow the table."]
    lines += [f"- {r['row']}: {r['error']}" for r in rows if r.get("error")]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="under 3 minutes: fewer rows, shorter rollouts and runs")
    parser.add_argument("--rows", nargs="+", help=f"rows as script:encoder:switches (default: {' '.join(FULL_ROWS)})")
    parser.add_argument("--env-id", default="Breakout-v5")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "speed.json"), help="where the results go")
    parser.add_argument("--markdown", default=str(ROOT / "benchmarks" / "speed.md"), help="where the table goes")
    parser.add_argument("--timeout", type=float, default=1200, help="seconds for any one measurement")
    parser.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    parser.add_argument("--spec", default="{}", help=argparse.SUPPRESS)
    opts = parser.parse_args()
    sizes = QUICK if opts.quick else Sizes()

    if opts.worker:
        result = WORKERS[opts.worker](json.loads(opts.spec), opts.env_id, sizes)
        print("RESULT " + json.dumps(result), flush=True)
        return

    started = time.time()
    sys.path.insert(0, str(ROOT))
    specs = [parse_row(r) for r in (opts.rows or (QUICK_ROWS if opts.quick else FULL_ROWS))]
    meta = dict(machine=machine(), load_start=load(), mode="quick" if opts.quick else "full", env_id=opts.env_id,
                date=time.strftime("%Y-%m-%d %H:%M"), sizes=dataclasses.asdict(sizes))
    meta["peak"] = run_worker("peak", {}, opts.env_id, opts.quick, opts.timeout)
    print(f"matmul peak: fp32 {meta['peak']['fp32']:,.0f}, bf16 {meta['peak']['bf16']:,.0f} GFLOP/s", flush=True)
    env_cache, rows = {}, []
    for spec in specs:
        row = dict(spec, switches=spec["row"].split(":", 2)[2])
        rows.append(row)
        if not (ROOT / f"{spec['module']}.py").exists():
            row["status"] = "not present"
            print(f"{spec['row']}: not present", flush=True)
            continue
        try:
            # The VecEnv is one shared class: measure each (training envs, eval envs) layout once.
            args = importlib.import_module(spec["module"]).Args()
            layout = (args.num_envs, args.num_eval_envs)
            if layout not in env_cache:
                env_cache[layout] = run_worker("env", spec, opts.env_id, opts.quick, opts.timeout)
            row.update(env_cache[layout])
            kind = "learner_pqn" if spec["script"] == "pqn" else "learner_dqn"
            row.update(run_worker(kind, spec, opts.env_id, opts.quick, opts.timeout))
            row["bound_sps"] = 1.0 / (1.0 / row["env_sps"] + 1.0 / row["learner_sps"])
            row.update(run_e2e(spec, opts.env_id, sizes, opts.timeout))
            row["efficiency"] = row["e2e_sps"] / row["bound_sps"]
            row["gflops"] = row["flops_per_step"] * row["e2e_sps"] / 1e9
            row["peak_share"] = row["gflops"] / meta["peak"][spec["precision"]]
        except Exception as e:  # keep measuring the other rows
            row["error"] = f"{type(e).__name__}: {e}"
        print(f"{spec['row']}: " + ", ".join(f"{k} {row[k]:,.1f}" for k in
              ("env_sps", "learner_sps", "bound_sps", "e2e_sps") if k in row)
              + (f", efficiency {row['efficiency']:.0%}" if "efficiency" in row else "")
              + (f"  [{row['error']}]" if "error" in row else ""), flush=True)
    meta["load_end"] = load()
    meta["duration_s"] = time.time() - started
    table = markdown(meta, rows)
    print("\n" + table + f"\n\n({meta['duration_s']:.0f} s)")
    pathlib.Path(opts.json).write_text(json.dumps(dict(meta=meta, rows=rows), indent=2) + "\n")
    pathlib.Path(opts.markdown).write_text(table + "\n")


if __name__ == "__main__":
    main()
