"""The fused Hadamax block (--compile on the CPU) against the reference block, interleaved in one process.

    python benchmarks/fused_hadamax.py [--precisions bf16 fp32] [--repeats 7] [--out benchmarks/fused_hadamax.md]
    python benchmarks/fused_hadamax.py --profile   # also where a train step of each network spends its time
    python benchmarks/fused_hadamax.py --end-to-end 2   # also the script itself, with and without --compile

For each precision it builds pqn_hadamax.py's Hadamax Q-network on 84x84 Atari frames, copies it and fuses
the copy's blocks (fuse_hadamax_blocks, as --compile does), compiles the fused kernels once, then times, in
turns (reference, fused, reference, fused, ...), the script's own train_step on a minibatch of 128 and its
acting pass (max_q) on the 136 envs of a default run. It reports each median, the ratios of the medians,
and the error of each network's Q-values against the fp32 reference, and writes a Markdown table. With
--profile it adds, per network, torch.profiler's self time of a train step grouped as convolutions (forward
and backward), the fused kernels (Inductor's compiled graphs), the element-wise ATen ops of the reference
blocks, and the rest. With --end-to-end N it also runs pqn_hadamax.py itself on Breakout with its defaults,
without and with --compile in turns, N times each, and reads its steady rate from its progress lines
(benchmarks/speed.py's reading: from the first update's line to the one after --e2e-updates updates, so
that --compile's compilation in the first update is left out). The machine's load is printed beside the
figures: on a shared machine only the ratios of one run mean much.
"""

import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import speed  # noqa: E402  (its cpu(): the machine line of the output)

sys.path.insert(0, str(ROOT))
import pqn_hadamax as pqn  # noqa: E402


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def grouped_profile(step, steps: int = 3) -> dict[str, float]:
    """Self CPU ms per call of `step`, in groups."""
    with torch.profiler.profile() as prof:
        for _ in range(steps):
            step()
    groups = {"convolutions": 0.0, "fused kernels": 0.0, "other element-wise ops": 0.0, "rest": 0.0}
    for event in prof.key_averages():
        name, ms = event.key, event.self_cpu_time_total / 1e3 / steps
        if "convolution" in name:
            groups["convolutions"] += ms
        elif "CompiledFxGraph" in name:
            groups["fused kernels"] += ms
        elif name.split("::")[-1] in {
            "native_layer_norm",
            "native_layer_norm_backward",
            "gelu",
            "gelu_backward",
            "mul",
            "max_pool2d_with_indices",
            "max_pool2d_with_indices_backward",
            "constant_pad_nd",
            "copy_",
            "fill_",
            "add",
            "sum",
            "clone",
        }:
            groups["other element-wise ops"] += ms
        else:
            groups["rest"] += ms
    return groups


def measure(precision: str, repeats: int, batch: int, acting_batch: int, profile: bool = False) -> dict:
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
    profiles = {name: grouped_profile(train(name)) for name in networks} if profile else None
    return {
        "precision": precision,
        "profiles": profiles,
        "compile_s": compile_s,
        "median": median,
        "errors": errors,
        "train_ratio": median["train", "reference"] / median["train", "fused"],
        "act_ratio": median["act", "reference"] / median["act", "fused"],
        "train_ratios": sorted(r / f for r, f in zip(times["train", "reference"], times["train", "fused"])),
        "act_ratios": sorted(r / f for r, f in zip(times["act", "reference"], times["act", "fused"])),
    }


def end_to_end(precision: str, pairs: int, updates: int, timeout: float) -> dict:
    """Steady agent steps/s of pqn_hadamax.py on Breakout-v5, without then with --compile, `pairs` times."""
    sizes = speed.Sizes(pqn_updates_e2e=updates)
    rates = {False: [], True: []}
    for _ in range(pairs):
        for compiled in (False, True):
            spec = dict(
                row=f"pqn:hadamax:{precision}" + ("+compile" if compiled else ""),
                script="pqn",
                module="pqn_hadamax",
                encoder="hadamax",
                precision=precision,
                compile=compiled,
            )
            result = speed.run_pqn_as_run(spec, "Breakout-v5", sizes, timeout)
            rates[compiled].append(result["e2e_steady_sps"])
            print(
                f"  {spec['row']}: steady {result['e2e_steady_sps']:.1f} agent steps/s "
                f"(cumulative {result['e2e_sps']:.0f}, {result['e2e_wall_s']:.0f} s)",
                flush=True,
            )
    return {
        "precision": precision,
        "eager": rates[False],
        "compiled": rates[True],
        "ratio": statistics.median(rates[True]) / statistics.median(rates[False]),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--precisions", nargs="+", default=["bf16", "fp32"], choices=["bf16", "fp32"])
    p.add_argument("--repeats", type=int, default=7, help="timed turns of each network")
    p.add_argument("--batch", type=int, default=128, help="the training minibatch (PQN's default: 4096 / 32)")
    p.add_argument("--acting-batch", type=int, default=136, help="the acting batch (128 training + 8 eval envs)")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "fused_hadamax.md")
    p.add_argument("--profile", action="store_true", help="add each network's train step profile, grouped")
    p.add_argument(
        "--end-to-end",
        type=int,
        default=0,
        metavar="N",
        help="also run pqn_hadamax.py on Breakout without and with --compile, N times each (about 10 min each pair)",
    )
    p.add_argument("--e2e-updates", type=int, default=4, help="updates of 4,096 agent steps per end-to-end run")
    args = p.parse_args()
    pqn.tune_malloc()  # as the script does: without it page faults on the big maps weigh on the reference
    load_start = os.getloadavg()
    rows = []
    for precision in args.precisions:
        r = measure(precision, args.repeats, args.batch, args.acting_batch, args.profile)
        rows.append(r)
        m = r["median"]
        print(
            f"{precision}: train step {m['train', 'reference'] * 1e3:.0f} -> {m['train', 'fused'] * 1e3:.0f} ms "
            f"({r['train_ratio']:.2f}x), acting {m['act', 'reference'] * 1e3:.0f} -> {m['act', 'fused'] * 1e3:.0f} ms "
            f"({r['act_ratio']:.2f}x), compile {r['compile_s']:.0f} s",
            flush=True,
        )
    e2e = []
    for precision in args.precisions if args.end_to_end else []:
        e2e.append(end_to_end(precision, args.end_to_end, args.e2e_updates, timeout=1800))
        print(f"{precision} end to end: {e2e[-1]['ratio']:.2f}x", flush=True)
    load_end = os.getloadavg()
    lines = [
        f"Output of `python benchmarks/fused_hadamax.py` ({speed.cpu()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; load average "
        f"{load_start[0]:.2f} at start, {load_end[0]:.2f} at end; {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        f"pqn_hadamax.py's Hadamax Q-network on 84x84 frames: `train_step` on a minibatch of {args.batch}, the "
        f"acting pass (`max_q`) on {args.acting_batch} envs; medians of {args.repeats} turns, the two networks "
        "timed in alternation with the same weights. Ratio: reference time / fused time (the per-turn ratios' "
        "range in brackets). Error: max |Q - Q_fp32 reference| on the acting batch.",
        "",
        "| precision | train step, reference | fused | ratio | acting pass, reference | fused | ratio "
        "| error, reference | fused | compile |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        m = r["median"]
        lines.append(
            f"| {r['precision']} | {m['train', 'reference'] * 1e3:.0f} ms | {m['train', 'fused'] * 1e3:.0f} ms | "
            f"**{r['train_ratio']:.2f}x** ({r['train_ratios'][0]:.2f}-{r['train_ratios'][-1]:.2f}) | "
            f"{m['act', 'reference'] * 1e3:.0f} ms | {m['act', 'fused'] * 1e3:.0f} ms | "
            f"**{r['act_ratio']:.2f}x** ({r['act_ratios'][0]:.2f}-{r['act_ratios'][-1]:.2f}) | "
            f"{r['errors']['reference']:.1e} | {r['errors']['fused']:.1e} | {r['compile_s']:.0f} s |"
        )
    if e2e:
        lines += [
            "",
            f"pqn_hadamax.py itself on Breakout-v5 with its defaults (128 + 8 envs), the steady rate from the "
            f"first update's progress line to the one after {args.e2e_updates} updates (agent steps/s), the runs "
            "without and with --compile in turns:",
            "",
            "| precision | without --compile | with --compile | ratio of the medians |",
            "|---|---|---|---:|",
        ]
        for r in e2e:
            lines.append(
                f"| {r['precision']} | {', '.join(f'{x:.1f}' for x in r['eager'])} | "
                f"{', '.join(f'{x:.1f}' for x in r['compiled'])} | **{r['ratio']:.2f}x** |"
            )
    for r in rows:
        if r["profiles"]:
            groups = list(r["profiles"]["reference"])
            lines += [
                "",
                f"A {r['precision']} train step, torch.profiler's self time (ms, mean of 3 steps):",
                "",
                "| network | " + " | ".join(groups) + " | total |",
                "|---|" + "---:|" * (len(groups) + 1),
            ]
            for name, profile in r["profiles"].items():
                lines.append(
                    f"| {name} | "
                    + " | ".join(f"{profile[g]:.0f}" for g in groups)
                    + f" | {sum(profile.values()):.0f} |"
                )
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
