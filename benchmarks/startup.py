"""Where a PQN run's time before its first step goes, and what ale-py lets a script do about it.

    python benchmarks/startup.py [--env-id Pong-v5] [--num-envs 136] [--out benchmarks/startup.md]

A default pqn_hadamax.py run builds 128 training and 8 eval envs in one ale-py AtariVectorEnv and resets
them with its seed before it acts. This measures, in one process (the last row in a subprocess):
- importing pqn_hadamax (torch, gymnasium, ale-py, tensorboard, tyro);
- one ALEInterface's loadROM, which each env does when it is built and again in a seeded reset;
- the script's VecEnv: building the envs, their seeded reset (what the script does), and, for
  comparison only, an unseeded reset, which skips the ROM reload and is not reproducible;
- building two vector envs of half the size in two Python threads against one after the other (does
  ale-py's constructor let go of the GIL?), and resetting them in two threads against in turn;
- building the envs in 4 vector envs, each reset in a background thread as soon as it is built, so
  that building and resetting overlap;
- the script itself, `pqn_hadamax.py --env-id ENV --total-timesteps 4096`: the time to its first line
  (printed once the envs and the network are built) and to its end (one update; it saves nothing).
Only ratios within one run mean much on a shared machine; the load average is printed beside them.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import speed  # noqa: E402  (its cpu(): the machine line of the output)


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def in_threads(fns) -> float:
    threads = [threading.Thread(target=fn) for fn in fns]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return time.perf_counter() - start


def import_seconds() -> float:
    code = "import time; t = time.perf_counter(); import pqn_hadamax; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def script_seconds(env_id: str) -> tuple[float, float]:
    """Seconds to the script's first line and to its exit, for a one-update run."""
    cmd = [
        sys.executable,
        str(ROOT / "pqn_hadamax.py"),
        "--env-id",
        env_id,
        "--total-timesteps",
        "4096",
        "--exp-name",
        "startup",
    ]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=tempfile.gettempdir(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = None
    for line in proc.stdout:
        if first is None and "encoder" in line and "parameters" in line:
            first = time.perf_counter() - start
    proc.wait()
    if proc.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed with exit code {proc.returncode}")
    return first, time.perf_counter() - start


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="Pong-v5")
    p.add_argument("--num-envs", type=int, default=136, help="envs in the vector (a default PQN run: 128 + 8)")
    p.add_argument("--chunks", type=int, default=4, help="vector envs in the overlapped build")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "startup.md")
    args = p.parse_args()
    load_start = os.getloadavg()
    rows = [("import pqn_hadamax", import_seconds(), "")]

    sys.path.insert(0, str(ROOT))
    from ale_py import ALEInterface, LoggerMode, roms
    from ale_py.vector_env import AtariVectorEnv

    import pqn_hadamax as pqn

    rom, n = pqn.atari_rom(args.env_id), args.num_envs
    ALEInterface.setLoggerMode(LoggerMode.Error)
    loads = [timed(lambda: ALEInterface().loadROM(roms.get_rom_path(rom))) for _ in range(5)]
    rows.append(
        ("one ALEInterface loadROM (median of 5)", statistics.median(loads), "per env, twice: built, then seeded")
    )

    holder = {}
    build = timed(lambda: holder.setdefault("envs", pqn.VecEnv(args.env_id, n, 1, relaunch=pqn.RELAUNCH)))
    envs = holder["envs"]
    rows.append((f"VecEnv of {n} envs: build", build, f"{1e3 * build / n:.0f} ms an env"))
    seeded = timed(envs.reset)
    rows.append((f"VecEnv of {n} envs: seeded reset (the script's)", seeded, f"{1e3 * seeded / n:.0f} ms an env"))
    unseeded = timed(lambda: envs.envs.reset())
    rows.append((f"VecEnv of {n} envs: unseeded reset (not reproducible)", unseeded, "no ROM reload"))
    envs.close()

    def make(size):
        return AtariVectorEnv(rom, size, autoreset_mode="SameStep", **pqn.ATARI_SETTINGS)

    half = [n // 2, n - n // 2]
    pair = [None, None]
    serial = timed(lambda: [pair.__setitem__(i, make(s)) for i, s in enumerate(half)])
    threaded = in_threads([lambda i=i, s=s: pair.__setitem__(i, make(s)) for i, s in enumerate(half)])
    rows.append((f"build 2 x {n // 2} envs: in turn / in 2 threads", serial, f"{threaded:.2f} s in threads"))
    serial = timed(lambda: [e.reset(seed=1 + i * half[0]) for i, e in enumerate(pair)])
    threaded = in_threads([lambda i=i, e=e: e.reset(seed=1 + i * half[0]) for i, e in enumerate(pair)])
    rows.append((f"seeded reset of 2 x {n // 2} envs: in turn / in 2 threads", serial, f"{threaded:.2f} s in threads"))
    for e in pair:
        e.close()

    def overlapped():
        sizes = [n // args.chunks + (i < n % args.chunks) for i in range(args.chunks)]
        threads, offset = [], 0
        for size in sizes:
            env = make(size)
            threads.append(threading.Thread(target=env.reset, kwargs={"seed": 1 + offset}))
            threads[-1].start()
            offset += size
        for t in threads:
            t.join()

    both = timed(overlapped)
    rows.append(
        (
            f"{args.chunks} vector envs, each reset while the next is built",
            both,
            f"against {build + seeded:.2f} s for one vector's build + reset",
        )
    )
    first_line, total = script_seconds(args.env_id)
    rows.append(
        (
            f"pqn_hadamax.py --env-id {args.env_id} --total-timesteps 4096: to its first line",
            first_line,
            f"{total:.1f} s to its end",
        )
    )
    load_end = os.getloadavg()

    lines = [
        f"Output of `python benchmarks/startup.py --env-id {args.env_id} --num-envs {n}` "
        f"({speed.cpu()}; load average {load_start[0]:.2f} at "
        f"start, {load_end[0]:.2f} at end; {time.strftime('%Y-%m-%d %H:%M')}).",
        "",
        "| what | seconds | note |",
        "|---|---:|---|",
        *[f"| {what} | {seconds:.2f} | {note} |" for what, seconds, note in rows],
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
