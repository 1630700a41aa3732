"""--compile against eager in DQN, C51 and Rainbow: the same short run of each script twice on one device.

    python benchmarks/compile_check.py --device cuda --markdown OUT/compile.md --json OUT/compile.json

On a GPU --compile records CUDA graphs ("reduce-overhead"), whose outputs a later replay may overwrite; a script
that read one after a later call would fail ("accessing tensor output of CUDAGraphs that has been overwritten")
or train on other numbers. Each row runs the script eagerly, then with --compile, from the same seed, and passes
when both runs end, every logged loss is finite and the first loss (the first gradient step: the same weights and
the same batch in both runs) agrees within the precision's tolerance. Later losses are shown, not judged: the
runs' actions, and so their data, may part after a rounding difference. Used by benchmarks/gpu_check.sh (step 3);
tests/test_cluster.py runs it on the CPU.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("dqn", "c51", "rainbow")
# the first gradient step's loss, relative: TF32 rounds each matmul to 10 mantissa bits, bf16 to 7
TOLERANCE = {"tf32": 1e-2, "fp32": 1e-3, "bf16": 5e-2}
LOSS_TAG = {"dqn": "losses/td_loss", "c51": "losses/loss", "rainbow": "losses/loss"}
# a short Atari run with a gradient step per agent step (losses logged every 100 of them)
RUN = (
    "--num-envs 4 --num-eval-envs 0 --total-timesteps 1200 --learning-starts 400 --buffer-size 1200"
    " --batch-size 32 --train-frequency 1 --target-network-frequency 100 --seed 1"
)


def losses(run_root: Path, tag: str) -> list[float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (run_dir,) = (run_root / "runs").iterdir()
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return [e.value for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def run(script: str, flags: list[str], folder: Path, limit: float) -> tuple[int | str, float, str]:
    """(exit status or "timed out", seconds, the last line of its output) of one run in folder."""
    folder.mkdir(parents=True)
    start = time.time()
    try:
        proc = subprocess.run(
            [sys.executable, str(ROOT / f"{script}_hadamax.py"), *flags],
            cwd=folder,
            capture_output=True,
            text=True,
            timeout=max(limit, 1),
        )
    except subprocess.TimeoutExpired:
        return "timed out", time.time() - start, ""
    (folder / "log.txt").write_text(proc.stdout + proc.stderr)
    last = (proc.stderr.strip() or proc.stdout.strip()).splitlines()[-1:] or [""]
    return proc.returncode, time.time() - start, last[0]


def check(script: str, device: str, precision: str, env_id: str, limit: float, out: Path) -> dict:
    """One row: the eager run gets a third of the limit, the compiled one (compilation included) the rest."""
    flags = ["--env-id", env_id, "--precision", precision, *RUN.split(), "--cuda" if device == "cuda" else "--no-cuda"]
    row = {"script": f"{script}_hadamax.py", "precision": precision, "device": device}
    eager = run(script, flags, out / script / "eager", limit / 3)
    compiled = run(script, flags + ["--compile"], out / script / "compile", limit - eager[1])
    row |= {"eager_exit": eager[0], "eager_s": round(eager[1], 1), "compile_exit": compiled[0]}
    row |= {"compile_s": round(compiled[1], 1), "compile_last_line": compiled[2]}
    if eager[0] != 0 or compiled[0] != 0:
        return row | {"verdict": "FAILED: a run did not end (its log.txt)"}
    a, b = losses(out / script / "eager", LOSS_TAG[script]), losses(out / script / "compile", LOSS_TAG[script])
    diffs = [abs(x - y) / max(abs(x), 1e-12) for x, y in zip(a, b)]
    row |= {"eager_losses": a, "compile_losses": b, "relative_differences": diffs}
    if not a or len(a) != len(b) or not all(math.isfinite(x) for x in a + b):
        return row | {"verdict": "FAILED: losses missing or not finite"}
    ok = diffs[0] <= TOLERANCE[precision]
    return row | {"verdict": "ok" if ok else f"FAILED: first loss differs by more than {TOLERANCE[precision]:g}"}


def markdown(rows: list[dict]) -> str:
    lines = [
        "| script | precision | eager | --compile | first loss, eager / compiled | relative difference | "
        "largest later difference | verdict |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        first = (
            f"{r['eager_losses'][0]:.6g} / {r['compile_losses'][0]:.6g}"
            if r.get("eager_losses") and r.get("compile_losses")
            else "-"
        )
        diffs = r.get("relative_differences") or []
        lines.append(
            f"| {r['script']} | {r['precision']} | {r['eager_s']} s, exit {r['eager_exit']} | "
            f"{r['compile_s']} s, exit {r['compile_exit']} | {first} | {f'{diffs[0]:.2e}' if diffs else '-'} | "
            f"{f'{max(diffs[1:]):.2e}' if len(diffs) > 1 else '-'} | {r['verdict']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    p.add_argument("--precision", choices=sorted(TOLERANCE), default="tf32")
    p.add_argument("--env-id", default="Breakout-v5")
    p.add_argument("--scripts", nargs="+", choices=SCRIPTS, default=list(SCRIPTS))
    p.add_argument("--row-timeout", type=float, nargs="+", default=[70.0], help="seconds per row: one, or one a row")
    p.add_argument("--out", type=Path, default=Path("compile_check"), help="folder for the runs")
    p.add_argument("--markdown", type=Path)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    limits = args.row_timeout * len(args.scripts) if len(args.row_timeout) == 1 else args.row_timeout
    if len(limits) != len(args.scripts):
        p.error(f"--row-timeout: one value or one per script ({len(args.scripts)})")
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    rows = []
    for script, limit in zip(args.scripts, limits):
        rows.append(check(script, args.device, args.precision, args.env_id, limit, args.out))
        print(f"{rows[-1]['script']}: {rows[-1]['verdict']}", flush=True)
    table = markdown(rows)
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if all(r["verdict"] == "ok" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
