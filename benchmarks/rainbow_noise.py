"""Rainbow's noise draw before every gradient step: one thread against two, interleaved in one process.

    python benchmarks/rainbow_noise.py [--encoders nature hadamax] [--repeats 15] [--out benchmarks/rainbow_noise.md]

rainbow_hadamax.py draws a unit normal for every noisy weight of both networks before every gradient step
(CleanRL's independent noise). torch's CPU normal_ is serial, so the loop draws the target network's noise
on a second thread from a generator of its own while the online network draws from torch's global one
(rainbow_hadamax.reset_noise). For each encoder this builds the script's network for Breakout's 4 actions
(84x84 frames, its defaults otherwise) and times, in turns:
- the draw alone: one thread (online, then target, both from torch's global generator: the loop before
  2026-12-21) against reset_noise;
- one gradient step as the loop makes it, each with its own draw: the draw, the target and online passes
  on the next observations, the online forward, backward and Adam step, at the script's batch of 32;
- one cycle of the loop's learner work: that gradient step and --train-frequency acting passes at batch 1
  (the env steps and the replay memory, about 5 ms a cycle on the Nature CNN, are left out).
It reports the medians, the ratio of the medians and the range of the per-turn ratios.

libgomp reads its spin count (GOMP_SPINCOUNT, see rainbow_hadamax.py) once, when torch loads, so each
setting runs in a process of its own: libgomp's default (300,000, the loop before 2026-12-21) and the
script's (10,000), one after the other; the before/after ratio compares the one-thread draw under the
default with the two-thread draw under the script's setting. Only ratios of one run mean much on a shared
machine; the load average is printed beside them.
"""

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import speed  # noqa: E402  (its cpu(): the machine line of the output)

SPIN_COUNTS = {"libgomp's default": "300000", "the script's": None}  # None: rainbow_hadamax.py sets it


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(encoder: str, repeats: int) -> dict:
    """In a child process: {"noisy": weights, "rows": [(what, one-thread times, two-thread times)]}."""
    import torch

    import rainbow_hadamax as rb  # before torch, so that its GOMP_SPINCOUNT applies

    torch.manual_seed(0)
    args = rb.Args(encoder=encoder)
    online = rb.make_network((4, 84, 84), 4, args)
    target = copy.deepcopy(online)
    optimizer = rb.make_optimizer(online, args.learning_rate, args.adam_eps)
    target_rng, worker = torch.Generator().manual_seed(1), ThreadPoolExecutor(1)
    obs, next_obs = (torch.randint(0, 256, (args.batch_size, 4, 84, 84), dtype=torch.uint8) for _ in range(2))
    acting_obs = torch.randint(0, 256, (1, 4, 84, 84), dtype=torch.uint8)
    actions = torch.randint(0, 4, (args.batch_size,))
    rows = torch.arange(args.batch_size)
    noisy = sum(
        m.weight_epsilon.numel() + m.bias_epsilon.numel() for m in online.modules() if isinstance(m, rb.NoisyLinear)
    )

    def serial_draw(online, target, target_rng, worker):
        online.reset_noise()
        target.reset_noise()

    def gradient_step(draw):
        draw(online, target, target_rng, worker)
        with torch.no_grad():
            target(next_obs).exp()
            online.q_values(next_obs)
        loss = -online(obs)[rows, actions].mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def cycle(draw):
        gradient_step(draw)
        with torch.inference_mode():
            for _ in range(args.train_frequency):
                online.act(acting_obs, 1).argmax(1).item()

    rows_out = []
    for name, work in [
        ("the draw", lambda draw: draw(online, target, target_rng, worker)),
        ("a gradient step", gradient_step),
        ("a cycle (gradient step + acting)", cycle),
    ]:
        for draw in (serial_draw, rb.reset_noise):  # warm-up
            work(draw)
        one, two = [], []
        for _ in range(repeats):
            one.append(timed(lambda: work(serial_draw)))
            two.append(timed(lambda: work(rb.reset_noise)))
        rows_out.append((name, one, two))
    return {
        "noisy": noisy,
        "rows": rows_out,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "spin": os.environ["GOMP_SPINCOUNT"],
    }


def child(encoder: str, repeats: int, spin: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"} | ({"GOMP_SPINCOUNT": spin} if spin else {})
    out = subprocess.run(
        [sys.executable, __file__, "--child", encoder, "--repeats", str(repeats)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return json.loads(out.splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoders", nargs="+", default=["nature", "hadamax"], choices=["nature", "hadamax"])
    p.add_argument("--repeats", type=int, default=15, help="turns of each variant per row")
    p.add_argument("--out", type=Path, help="also write the tables to this Markdown file")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        sys.path.insert(0, str(ROOT))
        print(json.dumps(measure(args.child, args.repeats)))
        return
    load_start = os.getloadavg()[0]
    lines = [
        "| encoder | noisy weights a network | what | spin count | one thread | two threads | ratio | "
        "per-turn ratios | before → after |",
        "|---|---:|---|---|---:|---:|---:|---|---:|",
    ]
    for encoder in args.encoders:
        results = {name: child(encoder, args.repeats, spin) for name, spin in SPIN_COUNTS.items()}
        before, after = results["libgomp's default"], results["the script's"]
        for row in range(len(before["rows"])):
            for name, result in results.items():
                what, one, two = result["rows"][row]
                ratios = sorted(a / b for a, b in zip(one, two))
                gain = statistics.median(before["rows"][row][1]) / statistics.median(after["rows"][row][2])
                lines.append(
                    f"| {encoder} | {result['noisy'] / 1e6:.1f}M | {what} | {name} ({result['spin']}) | "
                    f"{statistics.median(one) * 1e3:.1f} ms | {statistics.median(two) * 1e3:.1f} ms | "
                    f"**{statistics.median(one) / statistics.median(two):.2f}x** | "
                    f"{ratios[0]:.2f}-{ratios[-1]:.2f} | {f'**{gain:.2f}x**' if result is after else ''} |"
                )
                print(lines[-1], flush=True)
    header = (
        f"Output of `python benchmarks/rainbow_noise.py --repeats {args.repeats}` ({speed.cpu()}, "
        f"torch {before['torch']}, {before['threads']} threads; load average "
        f"{load_start:.2f} at start, {os.getloadavg()[0]:.2f} at end; "
        f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC).\n\n"
        "Medians over the turns; in each process the two variants alternate. One thread: both networks' "
        "noise from torch's global generator, one after the other (the loop before 2026-12-21). Two threads: "
        "rainbow_hadamax.reset_noise, as the loop draws it now. Before → after: the one-thread time under "
        "libgomp's default spin count over the two-thread time under the script's.\n"
    )
    text = header + "\n" + "\n".join(lines) + "\n"
    print("\n" + text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
