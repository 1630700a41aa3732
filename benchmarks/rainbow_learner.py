"""Where the time of a Rainbow gradient step goes, beside DQN's, measured in turns in one process.

    python benchmarks/rainbow_learner.py [--encoder nature] [--steps 40] [--precision fp32]
        [--compare-with REV] [--profile] [--out benchmarks/rainbow_learner.md]

For each learner it builds the script's own networks, optimizer and replay memory for Breakout (84x84
frames, 4 actions, the script's defaults otherwise) and runs its loop's learner work, section by section
with the script's functions, as main() calls them:

- Rainbow (rainbow_hadamax.py): the noise draw of both networks (reset_noise), the prioritized sample, the
  target network's pass and the online network's q-values on the next observations, the double-Q
  projection, the training forward, the backward, the Adam step, the priority update, then the
  --train-frequency acting passes at batch 1 that follow a gradient step in the loop (their noisy weights
  are built again after every step);
- DQN (dqn_hadamax.py): the target pass, the training forward, the backward, the Adam step and the acting
  passes (its uniform sample is numpy indexing of the same size, left out as speed.py leaves it out).

The learners take turns step by step, so a change of the machine's speed falls on both. --compare-with REV
adds rainbow_hadamax.py as it was at the git revision REV (a third learner in the turns), so that a change
to the script is measured against its predecessor in one run; --factorised adds Rainbow with the paper's
factorised noise (in + out normals a layer: the draw almost free), to show what CleanRL's independent noise
costs. Reported: the median of each section over
the timed steps, a cycle (one gradient step and its acting passes) as agent steps/s (train_frequency agent
steps a cycle, the replay memory left out as in speed.py's learner-only column, and with it), the FLOPs of
a cycle (FlopCounterMode) and their rate against this machine's fp32 matmul peak (speed.py's). --profile
adds torch.profiler's operators of the Rainbow cycles by their own CPU time.
"""

import argparse
import copy
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import rainbow_hadamax  # noqa: E402  (first: its GOMP_SPINCOUNT must be set before torch loads)
import speed  # noqa: E402

OBS_SHAPE, ACTIONS = (4, 84, 84), 4


class Sections:
    """Seconds per named section, one list entry per cycle."""

    def __init__(self):
        self.times, self.cycle = {}, {}

    def __call__(self, name, fn, *args):
        start = time.perf_counter()
        out = fn(*args)
        self.cycle[name] = self.cycle.get(name, 0.0) + time.perf_counter() - start
        return out

    def end_cycle(self):
        for name, seconds in self.cycle.items():
            self.times.setdefault(name, []).append(seconds)
        self.cycle = {}

    def medians(self) -> dict:
        return {name: statistics.median(values) for name, values in self.times.items()}


def rainbow_learner(mod, encoder: str, precision: str, noise: str = "independent"):
    """(cycle(time), label) for the Rainbow script module mod: a gradient step as its loop makes it, then
    train_frequency acting passes."""
    import numpy as np
    import torch

    torch.manual_seed(0)
    args = mod.Args(encoder=encoder, precision=precision, batch_size=32, noise=noise)
    online = mod.make_network(OBS_SHAPE, ACTIONS, args).to(memory_format=torch.channels_last)
    target = copy.deepcopy(online)
    optimizer = mod.make_optimizer(online, args.learning_rate, args.adam_eps)
    target_rng, worker = torch.Generator().manual_seed(args.seed + 1), ThreadPoolExecutor(1)
    memory = mod.PrioritizedReplay(
        1, 20_000, OBS_SHAPE[1:], np.uint8, OBS_SHAPE[0], args.n_step, args.gamma,
        args.prioritized_replay_alpha, args.prioritized_replay_eps, 0,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    no = np.zeros(1, dtype=bool)
    for step in range(5000):  # random frames, games of 500 steps
        frames = rng.integers(0, 256, (1, *OBS_SHAPE), dtype=np.uint8)
        end = np.array([step % 500 == 499])
        memory.add(frames, rng.integers(0, ACTIONS, 1), rng.integers(-1, 2, 1).astype(np.float32), end, no, frames, end)
    rows = torch.arange(args.batch_size)
    acting_obs = torch.randint(0, 256, (1, *OBS_SHAPE), dtype=torch.uint8)
    bf16 = precision == "bf16"

    def cycle(t: Sections):
        t("noise draw", mod.reset_noise, online, target, target_rng, worker)
        batch = t("replay sample", memory.sample, args.batch_size, 0.4, args.importance_weight_norm)
        b_obs, b_next_obs, b_actions, b_returns, b_discounts, b_weights = (
            torch.as_tensor(batch[k]) for k in ("obs", "next_obs", "actions", "returns", "discounts", "weights")
        )
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            next_probs = t("target pass (next obs)", lambda: target(b_next_obs).exp())
            next_q = t("online q-values (next obs)", online.q_values, b_next_obs)
            projected = t(
                "double-Q projection",
                mod.double_q_target,
                next_q,
                next_probs,
                b_returns,
                b_discounts,
                args.v_min,
                args.v_max,
            )
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            log_probs = t("training forward", lambda: online(b_obs)[rows, b_actions])
        loss_per_sample = -(projected * log_probs).sum(1)
        loss = (loss_per_sample * b_weights).mean()

        def backward():
            optimizer.zero_grad(set_to_none=True)
            loss.backward()

        t("backward", backward)
        t("Adam step", optimizer.step)
        t("priority update", lambda: (memory.update_priorities(batch["indices"], loss_per_sample), memory.flush()))
        for _ in range(args.train_frequency):
            with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                t("acting passes", lambda: online.act(acting_obs, 1).argmax(1).numpy())

    return cycle, args.train_frequency


def dqn_learner(encoder: str, precision: str):
    import torch
    import torch.nn.functional as F

    import dqn_hadamax as mod

    torch.manual_seed(0)
    args = mod.Args(encoder=encoder, precision=precision)
    online = mod.make_network(OBS_SHAPE, ACTIONS, args).to(memory_format=torch.channels_last)
    target = copy.deepcopy(online)
    optimizer = mod.make_optimizer(online, args.learning_rate)
    obs, next_obs = (torch.randint(0, 256, (args.batch_size, *OBS_SHAPE), dtype=torch.uint8) for _ in range(2))
    actions, rewards = torch.randint(0, ACTIONS, (args.batch_size,)), torch.randn(args.batch_size)
    acting_obs = torch.randint(0, 256, (1, *OBS_SHAPE), dtype=torch.uint8)
    bf16 = precision == "bf16"

    def cycle(t: Sections):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            target_max = t("target pass (next obs)", lambda: target(next_obs).float().max(1).values)
        td_target = rewards + args.gamma * target_max
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            old_val = t("training forward", lambda: online(obs).float().gather(1, actions[:, None]).squeeze(1))
        loss = F.mse_loss(td_target, old_val)

        def backward():
            optimizer.zero_grad(set_to_none=True)
            loss.backward()

        t("backward", backward)
        t("Adam step", optimizer.step)
        for _ in range(args.train_frequency):
            with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                t("acting passes", lambda: online(acting_obs).argmax(1).numpy())

    return cycle, args.train_frequency


def script_at(revision: str, tmp: Path):
    """rainbow_hadamax.py as it was at a git revision, imported as a module of its own."""
    source = subprocess.run(
        ["git", "show", f"{revision}:rainbow_hadamax.py"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    name = f"rainbow_at_{revision.replace('/', '_').replace('~', '_').replace('^', '_')}"
    (tmp / f"{name}.py").write_text(source)
    sys.path.insert(0, str(tmp))
    return __import__(name)


REPLAY = ("replay sample", "priority update")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", default="nature", choices=["nature", "hadamax"])
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--steps", type=int, default=40, help="timed cycles of each learner (after 5 untimed)")
    p.add_argument("--compare-with", metavar="REV", help="also time rainbow_hadamax.py of this git revision")
    p.add_argument("--profile", action="store_true", help="torch.profiler's operators of 10 Rainbow cycles")
    p.add_argument(
        "--factorised",
        action="store_true",
        help="also time Rainbow with --noise factorised (the paper's noise: in + out normals a layer, not CleanRL's)",
    )
    p.add_argument("--out", type=Path, help="write the markdown here as well")
    opts = p.parse_args()

    import torch

    load_start = os.getloadavg()
    peak = speed.worker_peak({"device": "cpu"}, None, None)["fp32"]
    learners = {"Rainbow": rainbow_learner(rainbow_hadamax, opts.encoder, opts.precision)}
    tmp = Path(tempfile.mkdtemp())
    if opts.compare_with:
        old = script_at(opts.compare_with, tmp)
        learners[f"Rainbow at {opts.compare_with}"] = rainbow_learner(old, opts.encoder, opts.precision)
    if opts.factorised:
        learners["Rainbow, factorised noise"] = rainbow_learner(
            rainbow_hadamax, opts.encoder, opts.precision, "factorised"
        )
    learners["DQN"] = dqn_learner(opts.encoder, opts.precision)
    flops = {name: speed.count_flops(lambda: cycle(Sections())) for name, (cycle, _) in learners.items()}
    timers = {name: Sections() for name in learners}
    for _ in range(5):
        for name, (cycle, _) in learners.items():
            cycle(Sections())
    for _ in range(opts.steps):
        for name, (cycle, _) in learners.items():
            cycle(timers[name])
            timers[name].end_cycle()
    load_end = os.getloadavg()

    medians = {name: t.medians() for name, t in timers.items()}
    names = list(learners)
    sections = list(dict.fromkeys(s for m in medians.values() for s in m))
    lines = [
        f"Output of `python benchmarks/rainbow_learner.py {' '.join(sys.argv[1:])}` ({speed.cpu()}, torch "
        f"{torch.__version__}, {torch.get_num_threads()} threads; fp32 matmul peak {peak:,.0f} GFLOP/s; load "
        f"average {load_start[0]:.2f} at start, {load_end[0]:.2f} at end; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
        "",
        f"Encoder {opts.encoder}, {opts.precision}, batch 32; medians over {opts.steps} cycles (one gradient step "
        "and the acting passes after it), the learners in turns.",
        "",
        "| section | " + " | ".join(f"{n} ms | share" for n in names) + " |",
        "|---|" + "---:|---:|" * len(names),
    ]
    totals = {n: sum(medians[n].values()) for n in names}
    for s in sections:
        cells = []
        for n in names:
            ms = medians[n].get(s)
            cells += ["", ""] if ms is None else [f"{ms * 1e3:.1f}", f"{ms / totals[n]:.0%}"]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    learner = {n: totals[n] - sum(medians[n].get(s, 0.0) for s in REPLAY) for n in names}
    rows = [
        ("a cycle, ms", {n: f"{totals[n] * 1e3:.1f}" for n in names}),
        ("a cycle without the replay memory, ms", {n: f"{learner[n] * 1e3:.1f}" for n in names}),
        ("agent steps/s, learner only", {n: f"{learners[n][1] / learner[n]:.0f}" for n in names}),
        ("GFLOP a cycle", {n: f"{flops[n] / 1e9:.2f}" for n in names}),
        ("GFLOP/s, learner only", {n: f"{flops[n] / learner[n] / 1e9:.1f}" for n in names}),
        ("% of the fp32 matmul peak", {n: f"{flops[n] / learner[n] / 1e9 / peak:.0%}" for n in names}),
    ]
    for label, values in rows:
        lines.append(f"| **{label}** | " + " | ".join(f"**{values[n]}** | " for n in names) + " |")
    if opts.compare_with:
        old = f"Rainbow at {opts.compare_with}"
        rate = {n: flops[n] / learner[n] for n in names}
        lines += [
            "",
            f"Rainbow's learner against its own at {opts.compare_with}: {learner[old] / learner['Rainbow']:.2f}x "
            f"faster (a cycle without the replay memory); its efficiency (GFLOP/s) over DQN's: "
            f"{rate['Rainbow'] / rate['DQN']:.2f} now, {rate[old] / rate['DQN']:.2f} at {opts.compare_with}.",
        ]
    if opts.profile:
        from torch.profiler import ProfilerActivity, profile

        cycle = learners["Rainbow"][0]
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(10):
                cycle(Sections())
        table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=40)
        lines += ["", "torch.profiler, 10 Rainbow cycles, by own CPU time:", "", "```text", table.rstrip(), "```"]
    text = "\n".join(lines) + "\n"
    print(text)
    if opts.out:
        opts.out.write_text(text)


if __name__ == "__main__":
    main()
