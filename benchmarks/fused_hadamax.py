"""The fused Hadamax block (--compile on the CPU) against the reference block, interleaved in one process.

    python benchmarks/fused_hadamax.py [--precisions bf16 fp32] [--repeats 7] [--out benchmarks/fused_hadamax.md]

For each precision it builds pqn_hadamax.py's Hadamax Q-network on 84x84 Atari frames, copies it and fuses
the copy's blocks (fuse_hadamax_blocks, as --compile does), compiles the fused kernels once, then times, in
turns (reference, fused, reference, fused, ...), the script's own train_step on a minibatch of 128 and its
acting pass (max_q) on the 136 envs of a default run. It reports each median, the ratios of the medians,
and the error of each network's Q-values against the fp32 reference, and writes a Markdown table. The
machine's load is printed beside the figures: on a shared machine only the ratios of one run mean much.
"""
import argparse
import copy
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import pqn_hadamax as pqn  # noqa: E402


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(precision: str, repeats: int, batch: int, acting_batch: int) -> dict:
    bf16 = precision == "bf16"
    torch.manual_seed(0)
    reference = pqn.QNetwork(pqn.make_encoder((4, 84, 84)), 4).to(memory_format=torch.channels_last)
    fused = copy.deepcopy(reference)
    assert pqn.fuse_hadamax_blocks(fused)[0]
    optimizers = {"reference": pqn.make_optimizer(reference, 1e-12), "fused": pqn.make_optimizer(fused, 1e-12)}
    networks = {"reference": reference, "fused": fused}
    obs = torch.randint(0, 256, (batch, 4, 84, 84), dtype=torch.uint8)
    acting_obs = torch.randint(0, 256, (acting_batch, 4, 84, 84), dtype=torch.uint8)
    actions, returns = torch.randint(0, 4, (batch,)), torch.randn(batch)

    def train(name):
        return lambda: pqn.train_step(networks[name], optimizers[name], obs, actions, returns, 10.0, bf16)

    def act(name):
        return lambda: pqn.max_q(networks[name], acting_obs, bf16)

    start = time.perf_counter()
    train("fused")(), act("fused")()  # compiles the kernels for both batch sizes
    compile_s = time.perf_counter() - start
    train("reference")(), act("reference")()
    with torch.no_grad():
        exact = reference(acting_obs).float()
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            errors = {name: (net(acting_obs).float() - exact).abs().max().item() for name, net in networks.items()}
    times = {(kind, name): [] for kind in ("train", "act") for name in networks}
    for _ in range(repeats):
        for name in networks:
            times["train", name].append(timed(train(name)))
            times["act", name].append(timed(act(name)))
    median = {key: statistics.median(values) for key, values in times.items()}
    return {"precision": precision, "compile_s": compile_s, "median": median, "errors": errors,
            "train_ratio": median["train", "reference"] / median["train", "fused"],
            "act_ratio": median["act", "reference"] / median["act", "fused"],
            "train_ratios": sorted(r / f for r, f in zip(times["train", "reference"], times["train", "fused"])),
            "act_ratios": sorted(r / f for r, f in zip(times["act", "reference"], times["act", "fused"]))}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    p.add_argument("--repeats", type=int, default=7, help="timed turns of each network")
    p.add_argument("--batch", type=int, default=128, help="the training minibatch (PQN's default: 4096 / 32)")
    p.add_argument("--acting-batch", type=int, default=136, help="the acting batch (128 training + 8 eval envs)")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "fused_hadamax.md")
    args = p.parse_args()
    load_start = os.getloadavg()
    rows = []
    for precision in args.precisions:
        r = measure(precision, args.repeats, args.batch, args.acting_batch)
        rows.append(r)
        m = r["median"]
        print(f"{precision}: train step {m['train', 'reference'] * 1e3:.0f} -> {m['train', 'fused'] * 1e3:.0f} ms "
              f"({r['train_ratio']:.2f}x), acting {m['act', 'reference'] * 1e3:.0f} -> {m['act', 'fused'] * 1e3:.0f} ms "
              f"({r['act_ratio']:.2f}x), compile {r['compile_s']:.0f} s", flush=True)
    load_end = os.getloadavg()
    lines = [
        f"Output of `python benchmarks/fused_hadamax.py` ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads; load average "
        f"{load_start[0]:.2f} at start, {load_end[0]:.2f} at end; {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        f"pqn_hadamax.py's Hadamax Q-network on 84x84 frames: `train_step` on a minibatch of {args.batch}, the "
        f"acting pass (`max_q`) on {args.acting_batch} envs; medians of {args.repeats} turns, the two networks "
        "timed in alternation with the same weights. Ratio: reference time / fused time (the per-turn ratios' "
        "range in brackets). Error: max |Q - Q_fp32 reference| on the acting batch.",
        "",
        "| precision | train step, reference | fused | ratio | acting pass, reference | fused | ratio | error, reference | fused | compile |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        m = r["median"]
        lines.append(
            f"| {r['precision']} | {m['train', 'reference'] * 1e3:.0f} ms | {m['train', 'fused'] * 1e3:.0f} ms | "
            f"**{r['train_ratio']:.2f}x** ({r['train_ratios'][0]:.2f}-{r['train_ratios'][-1]:.2f}) | "
            f"{m['act', 'reference'] * 1e3:.0f} ms | {m['act', 'fused'] * 1e3:.0f} ms | "
            f"**{r['act_ratio']:.2f}x** ({r['act_ratios'][0]:.2f}-{r['act_ratios'][-1]:.2f}) | "
            f"{r['errors']['reference']:.1e} | {r['errors']['fused']:.1e} | {r['compile_s']:.0f} s |")
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
