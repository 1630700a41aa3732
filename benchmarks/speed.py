"""Speed of every script against the bound its env and its learner set, measured in one run.

    python benchmarks/speed.py              # the full table (tens of minutes on 2 cores)
    python benchmarks/speed.py --quick      # under 3 minutes: fewer rows, shorter rollouts and runs
    python benchmarks/speed.py --rows pqn:hadamax:bf16+compile pqn:nature:fp32

A row is script:encoder:switches (switches: fp32, tf32 or bf16, `+compile` for --compile, `+autotune` for
--no-torch-deterministic: cuDNN's autotuned convolutions on a GPU). For each row:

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
- end-to-end: the script run as a subprocess on Breakout-v5.
  PQN: the script as a user runs it, with its defaults (total steps, schedules, the 8 eval envs) and
  only the row's encoder, precision, --compile and device set; the figure is the SPS of its own
  progress line once at least 10 updates (40,960 agent steps) are done, the number a user sees
  (start-up before the loop excluded, the first updates included), and the run is then stopped.
  --quick reads it after 2. That figure is cumulative: under --compile it includes the compilation, which
  happens in the first update. `steady` beside it is the rate from the first update's progress line to
  that last one (the script prints a line after the first update, then every 10 s), compilation left out.
  DQN family: a short run with learning starting early (the default 80,000 steps of acting would be
  all it measured); the rate is taken from the wall times of its TensorBoard `charts/SPS` points after
  learning starts plus 100 steps: (last step - first step) / (last time - first time); the acting and
  training graphs of --compile are compiled before that first point, so this rate is already steady and
  the `steady` column stays empty.
- efficiency = end-to-end / bound.
- GFLOP/step: FlopCounterMode on one acting pass and one train step at the batch sizes used,
  per agent step; GFLOP/s = that x end-to-end rate; % peak is against a matmul measured in this run
  in the row's precision (fp32 or bf16).
- peak RSS: ru_maxrss of the end-to-end subprocess (os.wait4 on that child).

Every measurement runs in its own fresh process (allocator settings and threads as in the script).
Timings on a shared machine are noisy: compare rows of one run.

Time limits: --timeout caps any one measurement; --row-timeout caps a row's measurements together (its
env-only one where its env layout is new, learner-only and end-to-end): a row over it is recorded as
timed out and the next row starts. With --budget (seconds for the whole run) the peaks get at most
PEAK_S each, and a row that could not end within the budget (its limit, then the closing peak) is not
started but listed as not run; --plan prints that arithmetic for the worst case, every measurement
running to its limit, and exits without measuring (benchmarks/gpu_check.sh's dry run uses it).

The run judges its own conditions (judge_conditions, judge_rows): it measures the matmul peak before
and after the rows, the load average at start and end, and the share of the machine's CPU time that
other processes took while the rows ran. The table's first line is a WARNING naming the numbers when
- the two peaks of a precision differ by more than 15% of the larger (the machine changed under us);
- the 1-minute load average at start is above 0.5 x cores (on 2 cores: one core's worth of other
  runnable work, which leaves a 2-thread worker about 2/3 of the CPU it assumes);
- other processes took more than 15% of all CPU time during the rows (/proc/stat minus this run's own
  and its children's CPU time). The raw 1-minute load at the end is recorded but not judged on Linux:
  it counts this benchmark's own workers (a 2-thread worker alone makes it about 2 on 2 cores);
- any efficiency is above 110%: end-to-end cannot beat the bound of its own parts, so such a figure is
  a measurement artefact (printed as e.g. "118%*" with a footnote), not a result;
- the run was stopped (SIGTERM, e.g. by `timeout`) before every row was measured.
The JSON records the warnings (meta.warnings, meta.trusted); with --strict the run exits 3 on any.

--device auto (the default) measures on the GPU when torch sees one: the learner-only workers and the
end-to-end runs (`--cuda`) use it, with torch.cuda.synchronize() closing every timed region, and the
peak is a GPU matmul (fp32 strict, tf32 and bf16). A row's precision is passed to the script as it is
(fp32, tf32 or bf16); on CUDA the learner-only workers set it with the script's own set_precision()
(TF32 matmuls and convolutions unless the precision is fp32, strict IEEE). On the CPU tf32 is fp32.
"""

import argparse
import concurrent.futures
import copy
import dataclasses
import importlib
import inspect
import json
import os
import pathlib
import re
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPTS = {"pqn": "pqn_hadamax", "dqn": "dqn_hadamax", "c51": "c51_hadamax", "rainbow": "rainbow_hadamax"}
FULL_ROWS = [
    "pqn:hadamax:fp32",
    "pqn:hadamax:bf16",
    "pqn:hadamax:fp32+compile",
    "pqn:hadamax:bf16+compile",
    "pqn:nature:fp32",
    "pqn:nature:bf16",
    "dqn:hadamax:fp32",
    "dqn:nature:fp32",
    "c51:hadamax:fp32",
    "c51:nature:fp32",
    "rainbow:hadamax:fp32",
    "rainbow:nature:fp32",
    "dqn:hadamax:fp32+compile",
    "c51:hadamax:fp32+compile",
    "rainbow:hadamax:fp32+compile",
    "dqn:nature:fp32+compile",
    "c51:nature:fp32+compile",
    "rainbow:nature:fp32+compile",
]
# One row per script under 3 minutes: ale-py builds its 132 PQN envs serially (about 20 s per process),
# and the Hadamax rows of the DQN family act at batch 1 + 4 eval envs (slow per step), so full runs only.
QUICK_ROWS = ["pqn:hadamax:fp32", "pqn:nature:fp32", "dqn:nature:fp32", "c51:nature:fp32", "rainbow:nature:fp32"]


@dataclasses.dataclass
class Sizes:
    """Run lengths. PQN keeps 128 envs and minibatches of 128 (the per-step work of the real config);
    --quick only shortens the rollout, so the bootstrap pass weighs a little more."""

    pqn_num_steps: int = 32
    pqn_updates_timed: int = 2  # learner-only, after one warm-up update
    pqn_updates_e2e: int = 10  # end-to-end: the script's progress line read once this many updates are done
    dqn_learning_starts: int = 200
    dqn_steps_after_start: int = 500  # SPS points every 100 iterations (Rainbow: every 100 gradient steps)
    rainbow_steps_after_start: int = 900
    dqn_train_steps_timed: int = 8
    env_steps_timed: int = 40


QUICK = Sizes(
    pqn_num_steps=4,
    pqn_updates_timed=1,
    pqn_updates_e2e=2,
    dqn_learning_starts=100,
    dqn_steps_after_start=200,
    rainbow_steps_after_start=900,
    dqn_train_steps_timed=4,
    env_steps_timed=20,
)


def parse_row(row: str) -> dict:
    script, encoder, switches = row.split(":")
    parts = switches.split("+")
    unknown = set(parts[1:]) - {"compile", "autotune"}
    if unknown:
        raise SystemExit(f"error: row {row}: unknown switch {', '.join(sorted(unknown))} (+compile, +autotune)")
    return dict(
        row=row,
        script=script,
        module=SCRIPTS[script],
        encoder=encoder,
        precision=parts[0],
        compile="compile" in parts[1:],
        autotune="autotune" in parts[1:],
    )


# --------------------------------------------------------------------------------------------------
# Workers: each runs in a fresh process and prints one line "RESULT {json}".
# --------------------------------------------------------------------------------------------------
def import_script(module: str):
    sys.path.insert(0, str(ROOT))
    return importlib.import_module(module)


def script_args(mod, spec: dict, env_id: str, sizes: Sizes):
    """The script's Args with the row's switches and the benchmark's PQN sizes."""
    fields = {f.name for f in dataclasses.fields(mod.Args)}
    kwargs = dict(
        env_id=env_id, encoder=spec["encoder"], precision=spec["precision"], cuda=spec.get("device", "cpu") == "cuda"
    )
    if spec["compile"]:
        if "compile" not in fields:
            raise SystemExit(f"{spec['module']} has no --compile")
        kwargs["compile"] = True
    if spec.get("autotune"):
        kwargs["torch_deterministic"] = False
    if spec["script"] == "pqn":
        kwargs.update(num_steps=sizes.pqn_num_steps, num_minibatches=sizes.pqn_num_steps)  # minibatches of num_envs
    return mod.Args(**kwargs)


def sync(device) -> None:
    """Waits for the device's queued work, so that a timer read after it covers that work (CUDA runs
    asynchronously; on the CPU there is nothing to wait for)."""
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def apply_precision(precision: str, device) -> None:
    """The float32 math of matmuls and convolutions as the scripts' set_precision() sets it on CUDA:
    TF32 unless the precision is fp32 (strict IEEE); bf16 runs the network under autocast on top. On
    the CPU, where there is no TF32, nothing changes. The peak worker uses it; the learner workers call
    the script's own set_precision()."""
    import torch

    if torch.device(device).type != "cuda":
        return
    mode = "ieee" if precision == "fp32" else "tf32"
    if hasattr(torch.backends.cuda.matmul, "fp32_precision"):  # torch 2.9 and later (mixing APIs raises)
        torch.backends.cuda.matmul.fp32_precision = mode
        torch.backends.cudnn.conv.fp32_precision = mode
    else:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = mode == "tf32"


MATMUL_PROBE_S = 1.0  # the peak's matmul size is the largest that a probe says takes under this
# Each precision's best-of stops once its timed products add up to this: at 10 s a precision the
# worker took 26 s on a Zen 1 EPYC (AVX2 only, bf16 emulated), over --budget's PEAK_S of 20 s.
PEAK_TIMED_S = 3.0


def peak_matmul_size(probe_s: float, largest: int) -> int:
    """The size of the peak's matmuls: the largest (halving from `largest`, down to 256) whose product a
    256 x 256 probe that took probe_s puts under MATMUL_PROBE_S. A CPU without bf16 instructions emulates
    bf16 at about 1 GFLOP/s, where one 2048^3 product takes half a minute."""
    n = largest
    while n > 256 and probe_s * (n / 256) ** 3 > MATMUL_PROBE_S:
        n //= 2
    return n


def worker_peak(spec, _env_id, _sizes) -> dict:
    """Best-of matmul throughput (GFLOP/s) per precision, the ceiling the % peak columns use: fp32 and
    bf16 on the CPU; on CUDA fp32 (strict), tf32 and bf16."""
    import torch

    device = torch.device(spec.get("device", "cpu"))
    precisions = [("fp32", torch.float32), ("bf16", torch.bfloat16)]
    if device.type == "cuda":
        precisions.insert(1, ("tf32", torch.float32))
    out = {}
    for name, dtype in precisions:
        apply_precision(name, device)
        probe = torch.randn(256, 256, dtype=dtype, device=device)
        probe @ probe
        sync(device)
        start = time.perf_counter()
        probe @ probe
        sync(device)
        probe_s = time.perf_counter() - start
        n = peak_matmul_size(probe_s, 8192 if device.type == "cuda" else 2048)
        a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
        for _ in range(3):
            a @ b
        best, timed_s = float("inf"), 0.0
        for _ in range(10):
            sync(device)
            start = time.perf_counter()
            for _ in range(4):
                a @ b
            sync(device)
            elapsed = time.perf_counter() - start
            best, timed_s = min(best, elapsed / 4), timed_s + elapsed
            if timed_s > PEAK_TIMED_S:
                break
        out[name] = 2 * n**3 / best / 1e9
    return out


def peak_for(peak: dict, precision: str) -> float:
    """The peak a row's precision is compared with: tf32 is fp32 where no tf32 peak was measured (CPU)."""
    return peak.get(precision) or peak["fp32"]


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
    """The script module, its Args for the row, the device, and the env's frame shape and action count,
    with the script's allocator and precision settings applied as the script applies them."""
    import torch

    mod = import_script(spec["module"])
    args = script_args(mod, spec, env_id, sizes)
    device = torch.device(spec.get("device", "cpu"))
    mod.tune_malloc()
    mod.set_precision(args.precision, device, args.torch_deterministic)  # TF32 and cuDNN's algorithms
    torch.manual_seed(0)
    envs = mod.VecEnv(env_id, 1, 0)
    obs_shape, num_actions = envs.single_observation_space.shape, envs.num_actions
    envs.close()
    return mod, args, device, obs_shape, num_actions


def pqn_act(mod, network, obs, epsilon: float, num_train: int, num_actions: int, bf16: bool):
    """The script's own act(); newer versions also take the eval envs' epsilon (greedy here)."""
    if "eval_epsilon" in inspect.signature(mod.act).parameters:
        return mod.act(network, obs, epsilon, 0.0, num_train, num_actions, bf16)
    return mod.act(network, obs, epsilon, num_train, num_actions, bf16)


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
    acting, training, _ = mod.compile_networks(q_network, device) if args.compile else (q_network, q_network, "")

    obs = torch.randint(0, 256, (total,) + obs_shape, dtype=torch.uint8, device=device)
    rollout_obs = torch.zeros((T, n) + obs_shape, dtype=torch.uint8, device=device)
    rollout_actions = torch.zeros((T, n), dtype=torch.long, device=device)
    rollout_q_max = torch.zeros((T, n), device=device)
    rewards = torch.randint(-1, 2, (T, n), device=device).float()
    dones = (torch.rand((T, n), device=device) < 0.01).float()
    times = {"act": 0.0, "train": 0.0}

    def one_update():
        sync(device)
        start = time.perf_counter()
        for step in range(T):
            actions, q_max = pqn_act(mod, acting, obs, 0.1, n, num_actions, bf16)
            rollout_obs[step] = obs[:n]
            rollout_actions[step] = actions[:n]
            rollout_q_max[step] = q_max
            actions.cpu().numpy()  # the host copy the env step needs
        last_q_max = mod.max_q(acting, obs, bf16)[:n]
        returns = mod.lambda_returns(rewards, dones, rollout_q_max, last_q_max, args.gamma, args.q_lambda)
        sync(device)
        middle = time.perf_counter()
        loss, q = mod.train_on_rollout(
            training,
            optimizer,
            rollout_obs.reshape((-1,) + obs_shape),
            rollout_actions.reshape(-1),
            returns.reshape(-1),
            args.update_epochs,
            args.num_minibatches,
            args.max_grad_norm,
            bf16,
        )
        loss.item()
        sync(device)
        end = time.perf_counter()
        times["act"] += middle - start
        times["train"] += end - middle

    warm_start = time.perf_counter()
    one_update()
    warm_up = time.perf_counter() - warm_start
    times.update(act=0.0, train=0.0)
    sync(device)
    start = time.perf_counter()
    for _ in range(sizes.pqn_updates_timed):
        one_update()
    sync(device)
    elapsed = time.perf_counter() - start

    minibatch = n * T // args.num_minibatches
    act_flops = count_flops(lambda: mod.max_q(q_network, obs, bf16))
    scratch = copy.deepcopy(q_network)
    scratch_optimizer = mod.make_optimizer(scratch, args.learning_rate)
    train_flops = count_flops(
        lambda: mod.train_step(
            scratch,
            scratch_optimizer,
            rollout_obs[0][:minibatch],
            rollout_actions[0][:minibatch],
            rewards[0][:minibatch],
            args.max_grad_norm,
            bf16,
        )
    )
    flops_per_update = (T + 1) * act_flops + args.update_epochs * args.num_minibatches * train_flops
    steps = sizes.pqn_updates_timed * n * T
    return dict(
        learner_sps=steps / elapsed,
        act_share=times["act"] / elapsed,
        warm_up_s=warm_up,
        act_samples_per_s=sizes.pqn_updates_timed * (T + 1) * total / times["act"],
        train_samples_per_s=sizes.pqn_updates_timed * args.update_epochs * n * T / times["train"],
        flops_per_step=flops_per_update / (n * T),
        act_flops=act_flops,
        train_flops=train_flops,
    )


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
    acting_obs = torch.randint(0, 256, (total,) + obs_shape, dtype=torch.uint8, device=device)
    obs = torch.randint(0, 256, (args.batch_size,) + obs_shape, dtype=torch.uint8, device=device)
    next_obs = torch.randint(0, 256, (args.batch_size,) + obs_shape, dtype=torch.uint8, device=device)

    def network_passes(online, tgt):
        """(acting, training, no-grad passes on next obs) as the script calls them, compiled under --compile."""
        if spec["script"] == "rainbow":  # acting: noisy rows then greedy ones; next obs: target and online nets
            acting, training, target_pass, online_q, _ = (
                mod.compile_networks(online, tgt, device)
                if args.compile
                else (online.act, online, tgt, online.q_values, "")
            )
            return (lambda x: acting(x, args.num_envs)), training, [target_pass, online_q]
        if spec["script"] == "c51":
            acting, training, target_pass, _ = (
                mod.compile_networks(online, tgt, device) if args.compile else (online, online.logits, tgt.logits, "")
            )
            return acting, training, [target_pass]
        acting, training, target_pass, _ = (
            mod.compile_networks(online, tgt, device) if args.compile else (online, online, tgt, "")
        )
        return acting, training, [target_pass]

    acting, training, next_obs_passes = network_passes(net, target)
    if spec["script"] == "rainbow":  # the loop's noise draw: the target network's on a second thread
        target_noise_rng = torch.Generator(device).manual_seed(args.seed + 1)
        noise_worker = concurrent.futures.ThreadPoolExecutor(1)

    def act(acting=acting):
        # no_grad as in the scripts: inference_mode, then training, fails with CUDA graphs (pytorch#135892)
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            out = acting(acting_obs).float()
        out.reshape(total, -1).argmax(1).cpu().numpy()

    def train(model=net, forward=training, passes=next_obs_passes, opt=optimizer, tgt=target):
        if spec["script"] == "rainbow":  # new noise for both networks before every gradient step, as the loop
            mod.reset_noise(model, tgt, target_noise_rng, noise_worker)
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            for next_pass in passes:
                next_pass(next_obs).float()
        with torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            loss = forward(obs).float().square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if hasattr(args, "max_grad_norm"):
            nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
        opt.step()

    def loop_times(reps):
        """(one acting pass, one gradient step) in seconds, timed in the loop's order: a gradient step, then
        train_frequency acting passes (Rainbow's acting pass rebuilds its noisy weights after each step)."""
        train()
        act()
        act_s = train_s = 0.0
        for _ in range(reps):
            sync(device)
            start = time.perf_counter()
            train()
            sync(device)
            trained = time.perf_counter()
            for _ in range(args.train_frequency):
                act()
            sync(device)
            act_s, train_s = act_s + time.perf_counter() - trained, train_s + trained - start
        return act_s / (reps * args.train_frequency), train_s / reps

    t_act, t_train = loop_times(sizes.dqn_train_steps_timed)
    per_step = t_act / args.num_envs + t_train / args.train_frequency
    scratch, scratch_target = copy.deepcopy(net), copy.deepcopy(target)
    args.compile = False  # FLOPs of the eager passes (FlopCounterMode does not see into compiled graphs)
    scratch_acting, scratch_forward, scratch_passes = network_passes(scratch, scratch_target)
    act_flops = count_flops(lambda: act(scratch_acting))
    train_flops = count_flops(
        lambda: train(
            scratch, scratch_forward, scratch_passes, mod.make_optimizer(scratch, args.learning_rate), scratch_target
        )
    )
    return dict(
        learner_sps=1.0 / per_step,
        act_share=t_act / args.num_envs / per_step,
        act_samples_per_s=total / t_act,
        train_samples_per_s=args.batch_size / t_train,
        flops_per_step=act_flops / args.num_envs + train_flops / args.train_frequency,
        act_flops=act_flops,
        train_flops=train_flops,
    )


WORKERS = {"peak": worker_peak, "env": worker_env, "learner_pqn": worker_learner_pqn, "learner_dqn": worker_learner_dqn}


def run_worker(kind: str, spec: dict, env_id: str, quick: bool, timeout: float, device: str = "cpu") -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        kind,
        "--spec",
        json.dumps(spec),
        "--env-id",
        env_id,
        "--device",
        device,
    ]
    if quick:
        cmd.append("--quick")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:  # run() has killed the worker
        raise RuntimeError(f"{kind} worker for {spec.get('row', 'the peak')} timed out after {timeout:.0f} s") from None
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    raise RuntimeError(f"{kind} worker for {spec.get('row', '')} failed: {tail}")


# --------------------------------------------------------------------------------------------------
# End-to-end: the script itself on a short real run.
# --------------------------------------------------------------------------------------------------
def row_flags(spec: dict, env_id: str, device: str = "cpu") -> list[str]:
    """The flags a row sets on its script: env, device, encoder, precision, --compile and
    --no-torch-deterministic; nothing else."""
    return (
        [
            "--env-id",
            env_id,
            "--cuda" if device == "cuda" else "--no-cuda",
            "--encoder",
            spec["encoder"],
            "--precision",
            spec["precision"],
        ]
        + (["--compile"] if spec["compile"] else [])
        + (["--no-torch-deterministic"] if spec.get("autotune") else [])
    )


def e2e_flags(spec: dict, env_id: str, sizes: Sizes, mod_args, device: str = "cpu") -> tuple[list[str], int]:
    """A DQN-family script's flags for a short real run in which learning starts early, and the agent step
    after which rates count."""
    after = sizes.rainbow_steps_after_start if spec["script"] == "rainbow" else sizes.dqn_steps_after_start
    starts = max(sizes.dqn_learning_starts, mod_args.batch_size)
    flags = row_flags(spec, env_id, device) + [
        "--learning-starts",
        str(starts),
        "--buffer-size",
        str(max(1000, 2 * (starts + after))),
        "--total-timesteps",
        str(starts + after),
    ]
    return flags, starts + 1  # the first SPS point after learning starts


PROGRESS = re.compile(r"^step\s+([\d,]+)/[\d,]+\s+SPS\s+([\d,]+)")


def run_pqn_as_run(spec: dict, env_id: str, sizes: Sizes, timeout: float, device: str = "cpu") -> dict:
    """The PQN script with its defaults: the SPS of its progress line once sizes.pqn_updates_e2e updates are
    done (what a user reads, cumulative since the loop began), and the steady rate from the first update's
    progress line to that one (the compilation of --compile, in the first update, left out)."""
    mod_args = importlib.import_module(spec["module"]).Args()
    flags = row_flags(spec, env_id, device)
    per_update = mod_args.num_envs * mod_args.num_steps
    target = sizes.pqn_updates_e2e * per_update
    with tempfile.TemporaryDirectory(prefix="speed_") as tmp:
        start = time.time()
        proc = subprocess.Popen(
            [sys.executable, "-u", str(ROOT / f"{spec['module']}.py"), *flags],
            cwd=tmp,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        lines, seen, usage = [], [], None
        # A run that stops printing is killed all the same. os.kill, not proc.kill(): that reaps a dead child
        # first, and os.wait4 below must be the one to reap it (its peak RSS).
        expired = threading.Event()
        watchdog = threading.Timer(timeout, lambda: (expired.set(), os.kill(proc.pid, signal.SIGKILL)))
        watchdog.start()
        try:
            for line in proc.stdout:
                lines.append(line)
                match = PROGRESS.match(line)
                if match:
                    step, sps = (int(g.replace(",", "")) for g in match.groups())
                    seen.append((step, sps, time.time()))
                    if step >= target:
                        break
        finally:
            watchdog.cancel()
            os.kill(proc.pid, signal.SIGKILL)
            _, _, usage = os.wait4(proc.pid, 0)
            proc.stdout.close()
    if expired.is_set():
        raise RuntimeError(f"end-to-end run timed out after {timeout:.0f} s")
    if not seen or seen[-1][0] < target:
        raise RuntimeError(f"the run ended before {target:,} steps: {''.join(lines[-3:]).strip()}")
    first, last = seen[0], seen[-1]  # the first line comes after update 1
    steady = (last[0] - first[0]) / (last[2] - first[2]) if len(seen) >= 2 and first[0] <= per_update else None
    return dict(
        e2e_sps=float(seen[-1][1]),
        e2e_steps=seen[-1][0],
        e2e_steady_sps=steady,
        e2e_wall_s=time.time() - start,
        flags=" ".join(flags),
        peak_rss_mb=usage.ru_maxrss / 1024,
    )


def sps_points(run_dir: pathlib.Path) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.wall_time) for e in acc.Scalars("charts/SPS")]


def run_e2e(spec: dict, env_id: str, sizes: Sizes, timeout: float, device: str = "cpu") -> dict:
    sys.path.insert(0, str(ROOT))
    if spec["script"] == "pqn":
        return run_pqn_as_run(spec, env_id, sizes, timeout, device)
    mod_args = importlib.import_module(spec["module"]).Args()
    flags, first_step = e2e_flags(spec, env_id, sizes, mod_args, device)
    with tempfile.TemporaryDirectory(prefix="speed_") as tmp:
        start = time.time()
        with open(f"{tmp}/stdout", "w") as out, open(f"{tmp}/stderr", "w") as err:
            proc = subprocess.Popen(
                [sys.executable, str(ROOT / f"{spec['module']}.py"), *flags], cwd=tmp, stdout=out, stderr=err
            )
        # wait4 on this very child gives its own peak RSS (RUSAGE_CHILDREN would fold in earlier children).
        try:
            while True:
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                if time.time() - start > timeout:
                    raise RuntimeError(f"end-to-end run timed out after {timeout:.0f} s")
                time.sleep(0.2)
        except BaseException:  # a timeout, or Stopped (SIGTERM): the run does not outlive its measurement
            proc.kill()
            os.wait4(proc.pid, 0)
            proc.returncode = -9
            raise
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
    return dict(
        e2e_sps=(s1 - s0) / (t1 - t0),
        e2e_steps=s1 - s0,
        e2e_wall_s=wall,
        flags=" ".join(flags),
        peak_rss_mb=usage.ru_maxrss / 1024,
    )


# --------------------------------------------------------------------------------------------------
# The run's own conditions: pure judging functions (tested in tests/test_benchmark_judging.py) and the
# few readings they judge.
# --------------------------------------------------------------------------------------------------
PEAK_TOLERANCE = 0.15  # the start and end peaks of a precision may differ by this share of the larger
BUSY_LOAD_PER_CORE = 0.5  # a 1-minute load average above this x cores at the start: a busy machine
BUSY_CPU_SHARE = 0.15  # other processes' share of all CPU time during the rows above this: a busy machine
ARTEFACT_EFFICIENCY = 1.10  # end-to-end above this x its bound: a measurement artefact
STRICT_EXIT = 3  # the exit status of --strict on any warning
PEAK_S = 20  # under --budget, each matmul peak's limit (a fresh process: about 10 s on a GPU, 5-10 on 2 cores)


class Stopped(BaseException):
    """SIGTERM (e.g. from `timeout`) while measuring: the rows measured so far are still written."""


def load_average() -> list[float] | None:
    try:
        return list(os.getloadavg())
    except (OSError, AttributeError):
        return None


def cpu_sample() -> dict:
    """Wall time; busy CPU seconds of the whole machine since boot (/proc/stat, steal included: time the
    VM did not get); and the CPU seconds of this process and its waited-for children (the workers and
    end-to-end runs). machine and cpus are None off Linux."""
    own = sum(
        u.ru_utime + u.ru_stime for u in map(resource.getrusage, (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    )
    sample = dict(wall=time.time(), machine=None, cpus=None, own=own)
    try:
        lines = pathlib.Path("/proc/stat").read_text().splitlines()
    except OSError:
        return sample
    values = [int(x) for x in lines[0].split()[1:]]  # user nice system idle iowait irq softirq steal ...
    busy = sum(values[:3]) + sum(values[5:8])  # guest time is already counted in user and nice
    sample.update(
        machine=busy / os.sysconf("SC_CLK_TCK"),
        cpus=sum(line.startswith("cpu") and line[3:4].isdigit() for line in lines),
    )
    return sample


def others_cpu_share(start: dict, end: dict) -> float | None:
    """The share of all CPU time (wall x the CPUs /proc/stat counts) that processes other than this run
    and its children used between two cpu_sample()s; None where /proc/stat is not there."""
    if start.get("machine") is None or end.get("machine") is None or not end.get("cpus"):
        return None
    wall = end["wall"] - start["wall"]
    if wall <= 0:
        return None
    others = (end["machine"] - start["machine"]) - (end["own"] - start["own"])
    return max(0.0, others / (wall * end["cpus"]))


def judge_conditions(
    peak_start: dict,
    peak_end: dict | None,
    load_start: list[float] | None,
    load_end: list[float] | None,
    cores: int,
    others_share: float | None,
) -> list[str]:
    """Why the run's conditions cannot be trusted, one plain sentence per reason (none: trusted).

    peak_start/peak_end: GFLOP/s per precision before and after the rows (peak_end None: not measured);
    load_start/load_end: os.getloadavg() at start and end; cores: os.cpu_count(); others_share: what
    others_cpu_share() found during the rows (None off Linux)."""
    warnings = []
    for name in [k for k in peak_start if k in (peak_end or {})]:
        before, after = peak_start[name], peak_end[name]
        drift = abs(after - before) / max(before, after)
        if drift > PEAK_TOLERANCE:
            warnings.append(
                f"the {name} matmul peak was {before:,.0f} GFLOP/s before the rows and {after:,.0f} "
                f"after (they differ by {drift:.1%} of the larger; tolerance {PEAK_TOLERANCE:.0%})"
            )
    limit = BUSY_LOAD_PER_CORE * cores
    if load_start and load_start[0] > limit:
        warnings.append(
            f"busy machine: the 1-minute load average was {load_start[0]:.2f} at the start on {cores} "
            f"cores (limit {limit:.2f})"
        )
    if others_share is not None and others_share > BUSY_CPU_SHARE:
        end = f"; 1-minute load at the end {load_end[0]:.2f}" if load_end else ""
        warnings.append(
            f"busy machine: other processes took {others_share:.0%} of the CPU time while the rows ran "
            f"(limit {BUSY_CPU_SHARE:.0%}){end}"
        )
    elif others_share is None and load_end and load_end[0] > limit + cores:
        # No /proc/stat: the end load holds this run's own workers (up to `cores` runnable threads) on top.
        warnings.append(
            f"busy machine: the 1-minute load average was {load_end[0]:.2f} at the end on {cores} cores "
            f"(limit {limit + cores:.2f} with this run's own workers)"
        )
    return warnings


def is_artefact(efficiency) -> bool:
    return isinstance(efficiency, (int, float)) and efficiency > ARTEFACT_EFFICIENCY


def efficiency_text(efficiency) -> str:
    """A row's efficiency cell: "93%", or "118%*" above 110% (a measurement artefact, see the footnote)."""
    text = fmt(efficiency, "{:.0%}")
    return text + "*" if is_artefact(efficiency) else text


def judge_rows(rows: list[dict]) -> list[str]:
    """The warning for rows whose efficiency is above 110%: end-to-end cannot beat the bound of its own
    parts, so the parts or the run were timed under different conditions."""
    flagged = [r for r in rows if is_artefact(r.get("efficiency"))]
    if not flagged:
        return []
    return [
        f"efficiency above {ARTEFACT_EFFICIENCY:.0%} (a measurement artefact, not a result) in "
        + ", ".join(f"{r['row']} ({r['efficiency']:.0%})" for r in flagged)
    ]


def exit_code(warnings: list[str], strict: bool) -> int:
    return STRICT_EXIT if strict and warnings else 0


def combined_peak(peak_start: dict, peak_end: dict | None) -> dict:
    """The ceiling % peak is taken against: the better of the two measurements of each precision."""
    return {k: max(v, (peak_end or {}).get(k, v)) for k, v in peak_start.items()}


# --------------------------------------------------------------------------------------------------
# The table.
# --------------------------------------------------------------------------------------------------
def cpu() -> str:
    """The CPU's name, the instruction sets that set a Hadamax step's speed and the cores, as sweep.py records a
    run's machine: two CPUs that both call themselves "AMD EPYC" differed 1.5x, and one emulated bf16."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    return sweep.describe(sweep.machine())


def machine(device: str = "cpu") -> str:
    import torch

    text = f"{cpu()}, torch {torch.__version__}, {torch.get_num_threads()} threads"
    if device == "cuda":
        text += f", GPU {torch.cuda.get_device_name(0)} (CUDA {torch.version.cuda})"
    return text


def fmt_load(value) -> str:
    if isinstance(value, str):
        return value
    return " ".join(f"{x:.2f}" for x in value) if value else "n/a"


def fmt(value, spec="{:,.0f}"):
    return spec.format(value) if isinstance(value, (int, float)) else "–"


def fmt_peak(peak: dict | None) -> str:
    return ", ".join(f"{k} {v:,.0f}" for k, v in peak.items()) if peak else "not measured"


def markdown(meta: dict, rows: list[dict]) -> str:
    warnings = meta.get("warnings") or []
    lines = [f"WARNING: this run cannot be trusted: {'; '.join(warnings)}.", ""] if warnings else []
    if "peak_start" in meta:
        peaks = (
            f"Matmul peak (GFLOP/s) before the rows: {fmt_peak(meta['peak_start'])}; "
            f"after: {fmt_peak(meta.get('peak_end'))}."
        )
    else:
        peaks = f"Matmul peak in this run: {fmt_peak(meta['peak'])} GFLOP/s."
    share = meta.get("others_cpu_share")
    others = f" Other processes' share of the CPU during the rows: {share:.0%}." if isinstance(share, float) else ""
    lines += [
        f"Machine: {meta['machine']}. {peaks} Load average (1/5/15 min) at start {fmt_load(meta['load_start'])}, "
        f"at end {fmt_load(meta['load_end'])}.{others} Mode: {meta['mode']}, {meta['env_id']}, {meta['date']}.",
        "",
        "| script | encoder | switches | env-only | learner-only | bound | end-to-end | steady | efficiency "
        "| GFLOP/step | GFLOP/s | % peak | peak RSS MB |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        head = f"| {r['module']}.py | {r['encoder']} | {r['switches']} "
        if r.get("status"):
            lines.append(head + f"| {r['status']} |" + " |" * 9)  # 13 columns
            continue
        lines.append(
            head + f"| {fmt(r.get('env_sps'))} | {fmt(r.get('learner_sps'))} | {fmt(r.get('bound_sps'))} "
            f"| {fmt(r.get('e2e_sps'))} | {fmt(r.get('e2e_steady_sps'))} | {efficiency_text(r.get('efficiency'))} "
            f"| {fmt(r.get('flops_per_step', 0) / 1e9, '{:.3f}')} "
            f"| {fmt(r.get('gflops'), '{:,.1f}')} | {fmt(r.get('peak_share'), '{:.0%}')} "
            f"| {fmt(r.get('peak_rss_mb'))} |"
        )
    lines += [
        "",
        "Agent steps/s (Atari frames/s = 4x). bound = 1 / (1/env-only + 1/learner-only); efficiency = "
        "end-to-end / bound; GFLOP/s and % peak from end-to-end. PQN's end-to-end is cumulative from the "
        "loop's start (with --compile, compilation included); steady leaves the first update out. Errors, "
        "where any, follow the table.",
    ]
    if any(is_artefact(r.get("efficiency")) for r in rows):
        lines.append(
            f"\n\\* Above {ARTEFACT_EFFICIENCY:.0%}: end-to-end beat the bound of its own parts, which a "
            "loop doing both cannot; a measurement artefact (the parts and the run were timed under "
            "different conditions), not a result."
        )
    lines += [f"- {r['row']}: {r['error']}" for r in rows if r.get("error")]
    return "\n".join(lines)


def progress(row: dict) -> str:
    return (
        f"{row['row']}: "
        + ", ".join(
            f"{k} {row[k]:,.1f}"
            for k in ("env_sps", "learner_sps", "bound_sps", "e2e_sps", "e2e_steady_sps")
            if row.get(k) is not None
        )
        + (f", efficiency {efficiency_text(row['efficiency'])}" if "efficiency" in row else "")
        + (f"  [{row['error']}]" if "error" in row else "")
    )


def row_limits(rows: list[str], row_timeout: list[float] | None) -> list[float | None]:
    """Each row's --row-timeout: one value for every row, or one per row (None: no limit of its own)."""
    if not row_timeout:
        return [None] * len(rows)
    if len(row_timeout) not in (1, len(rows)):
        raise SystemExit(f"error: --row-timeout takes one value or one per row ({len(rows)}), not {len(row_timeout)}")
    return list(row_timeout) * len(rows) if len(row_timeout) == 1 else list(row_timeout)


def plan(rows: list[str], limits: list[float | None], budget: float | None) -> list[dict]:
    """The run's measurements in order, each with its limit and its latest end (seconds from the start) in
    the worst case, every measurement running to its limit: the peak before the rows, the rows, the peak
    after. A row fits when its end still leaves the closing peak its PEAK_S within the budget; main() starts
    a row only then, on the time actually left, so a row that does not fit here is skipped in the worst
    case (its end is when it would have ended) and runs when the ones before it end early."""
    peak = PEAK_S if budget is not None else None
    steps, end = [], 0.0
    for name, limit in (
        [("matmul peak before the rows", peak)] + list(zip(rows, limits)) + [("matmul peak after the rows", peak)]
    ):
        step = dict(name=name, limit=limit, end=end + limit if limit is not None and end is not None else None)
        if name in rows and budget is not None:
            step["fits"] = step["end"] + PEAK_S <= budget
        if step.get("fits") is not False:
            end = step["end"]
        steps.append(step)
    return steps


def plan_text(steps: list[dict], budget: float | None) -> str:
    lines = [
        f"speed.py plan: {len(steps) - 2} rows, budget {budget:.0f} s"
        if budget is not None
        else f"speed.py plan: {len(steps) - 2} rows, no budget"
    ]
    for step in steps:
        limit = f"limit {step['limit']:>4.0f} s" if step["limit"] is not None else "no limit"
        end = f"ends by {step['end']:>4.0f} s" if step["end"] is not None else "ends when done"
        fits = {True: ", fits", False: ": does not fit, so skipped unless the rows before it end early", None: ""}[
            step.get("fits")
        ]
        lines.append(f"  {step['name']:<34} {limit}, {end}{fits}")
    return "\n".join(lines)


def resolve_device(choice: str) -> str:
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda, but torch sees no GPU (torch.cuda.is_available() is False).")
    return choice


def stop(_signum, _frame):
    raise Stopped()


def main():
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="under 3 minutes: fewer rows, shorter rollouts and runs")
    parser.add_argument("--rows", nargs="+", help=f"rows as script:encoder:switches (default: {' '.join(FULL_ROWS)})")
    parser.add_argument("--env-id", default="Breakout-v5")
    parser.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        default="auto",
        help="where the learner and end-to-end runs compute (auto: the GPU when torch sees one)",
    )
    parser.add_argument(
        "--strict",
        action="store_true",
        help=f"exit {STRICT_EXIT} when the run cannot be trusted (the table's WARNING line)",
    )
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "speed.json"), help="where the results go")
    parser.add_argument("--markdown", default=str(ROOT / "benchmarks" / "speed.md"), help="where the table goes")
    parser.add_argument("--timeout", type=float, default=1200, help="seconds for any one measurement")
    parser.add_argument(
        "--row-timeout",
        type=float,
        nargs="+",
        help="seconds for each row's measurements together: one value, or one per row",
    )
    parser.add_argument(
        "--budget", type=float, help="seconds for the whole run: rows that cannot end within it are not run"
    )
    parser.add_argument(
        "--plan", action="store_true", help="print the order, the limits and what fits the budget; measure nothing"
    )
    parser.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    parser.add_argument("--spec", default="{}", help=argparse.SUPPRESS)
    opts = parser.parse_args()
    sizes = QUICK if opts.quick else Sizes()
    row_names = opts.rows or (QUICK_ROWS if opts.quick else FULL_ROWS)
    limits = row_limits(row_names, opts.row_timeout)
    if opts.budget is not None and None in limits:
        raise SystemExit("error: --budget needs --row-timeout (what each row may take)")
    if opts.plan:
        print(plan_text(plan(row_names, limits, opts.budget), opts.budget))
        return

    if opts.worker:
        result = WORKERS[opts.worker](dict(json.loads(opts.spec), device=opts.device), opts.env_id, sizes)
        print("RESULT " + json.dumps(result), flush=True)
        return

    signal.signal(signal.SIGTERM, stop)
    started = time.time()
    cpu_start, load_start = cpu_sample(), load_average()
    sys.path.insert(0, str(ROOT))
    device = resolve_device(opts.device)
    specs = [parse_row(r) for r in row_names]

    def left() -> float:  # seconds of the budget left
        return opts.budget - (time.time() - started) if opts.budget is not None else float("inf")

    peak_timeout = min(opts.timeout, PEAK_S) if opts.budget is not None else opts.timeout
    peak_errors = []

    def measure_peak(when: str) -> dict:  # a peak that fails (e.g. over PEAK_S) leaves the rows measured
        try:
            return run_worker("peak", {}, opts.env_id, opts.quick, peak_timeout, device)
        except RuntimeError as e:
            peak_errors.append(f"the matmul peak {when} the rows was not measured ({e})")
            print(f"warning: {peak_errors[-1]}", flush=True)
            return {}

    cores = os.cpu_count() or 1
    meta = dict(
        machine=machine(device),
        device=device,
        load_start=fmt_load(load_start),
        load_avg_start=load_start,
        mode="quick" if opts.quick else "full",
        env_id=opts.env_id,
        date=time.strftime("%Y-%m-%d %H:%M"),
        sizes=dataclasses.asdict(sizes),
    )
    early = judge_conditions({}, None, load_start, None, cores, None)
    if early:
        print(f"warning: {early[0]}", flush=True)
    rows, stopped = [], None
    try:
        meta["peak_start"] = measure_peak("before")
        print(f"matmul peak before the rows: {fmt_peak(meta['peak_start'])} GFLOP/s", flush=True)
        env_cache = {}
        for spec, limit in zip(specs, limits):
            row = dict(spec, switches=spec["row"].split(":", 2)[2])
            rows.append(row)
            if not (ROOT / f"{spec['module']}.py").exists():
                row["status"] = "not present"
                print(f"{spec['row']}: not present", flush=True)
                continue
            if limit is not None and left() < limit + PEAK_S:
                row["status"] = (
                    f"not run (time: {max(left(), 0):.0f} s of the budget left, the row's limit is {limit:.0f} s)"
                )
                print(f"{spec['row']}: {row['status']}", flush=True)
                continue
            row_end = time.time() + limit if limit is not None else float("inf")

            def timeout() -> float:  # for the row's next measurement
                if row_end - time.time() <= 0:
                    raise RuntimeError(f"the row's limit of {limit:.0f} s was reached")
                return min(opts.timeout, row_end - time.time())

            try:
                # The VecEnv is one shared class: measure each (training envs, eval envs) layout once.
                args = importlib.import_module(spec["module"]).Args()
                layout = (args.num_envs, args.num_eval_envs)
                if layout not in env_cache:
                    env_cache[layout] = run_worker("env", spec, opts.env_id, opts.quick, timeout(), device)
                row.update(env_cache[layout])
                kind = "learner_pqn" if spec["script"] == "pqn" else "learner_dqn"
                row.update(run_worker(kind, spec, opts.env_id, opts.quick, timeout(), device))
                row["bound_sps"] = 1.0 / (1.0 / row["env_sps"] + 1.0 / row["learner_sps"])
                row.update(run_e2e(spec, opts.env_id, sizes, timeout(), device))
                row["efficiency"] = row["e2e_sps"] / row["bound_sps"]
                row["efficiency_artefact"] = is_artefact(row["efficiency"])
                row["gflops"] = row["flops_per_step"] * row["e2e_sps"] / 1e9
            except Exception as e:  # keep measuring the other rows
                row["error"] = f"{type(e).__name__}: {e}"
            print(progress(row), flush=True)
        meta["peak_end"] = measure_peak("after")
        print(f"matmul peak after the rows: {fmt_peak(meta['peak_end'])} GFLOP/s", flush=True)
    except Stopped:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # write what was measured
        measured = {r["row"] for r in rows}
        if rows and not any(k in rows[-1] for k in ("status", "error", "efficiency")):
            rows[-1]["error"] = "stopped (SIGTERM) while measuring"
        rows += [
            dict(s, switches=s["row"].split(":", 2)[2], status="not run (stopped)")
            for s in specs
            if s["row"] not in measured
        ]
        stopped = f"the run was stopped (SIGTERM) after {sum('efficiency' in r for r in rows)} of {len(specs)} rows"
        stopped += "; the peak after the rows was not measured" if "peak_start" in meta else "; no peak was measured"
        print(f"warning: {stopped}", flush=True)
    meta.setdefault("peak_start", {})
    meta["peak"] = combined_peak(meta["peak_start"], meta.get("peak_end"))
    for row in rows:
        if "gflops" in row and meta["peak"]:
            row["peak_share"] = row["gflops"] / peak_for(meta["peak"], row["precision"])
    load_end = load_average()
    meta.update(
        load_end=fmt_load(load_end), load_avg_end=load_end, others_cpu_share=others_cpu_share(cpu_start, cpu_sample())
    )
    meta["warnings"] = (
        judge_conditions(
            meta["peak_start"], meta.get("peak_end"), load_start, load_end, cores, meta["others_cpu_share"]
        )
        + judge_rows(rows)
        + ([stopped] if stopped else [])
        + peak_errors
    )
    meta["trusted"] = not meta["warnings"]
    meta["duration_s"] = time.time() - started
    table = markdown(meta, rows)
    print("\n" + table + f"\n\n({meta['duration_s']:.0f} s)", flush=True)
    pathlib.Path(opts.json).write_text(json.dumps(dict(meta=meta, rows=rows), indent=2) + "\n")
    pathlib.Path(opts.markdown).write_text(table + "\n")
    code = exit_code(meta["warnings"], opts.strict)
    if code:
        print(
            f"error: --strict: this run cannot be trusted ({len(meta['warnings'])} warning(s), the table's first line)",
            file=sys.stderr,
        )
    sys.exit(code)


if __name__ == "__main__":
    main()
