"""Where one Hadamax-PQN train step spends its time: the profile behind the misses in speed.md.

    python benchmarks/profile_hadamax.py            # fp32 and bf16, minibatch 128 (PQN's), about 1 minute
    python benchmarks/profile_hadamax.py --batch 64

It runs pqn_hadamax.py's own `train_step` (channels_last, its allocator setting) on random frames,
reports samples/s, then groups torch.profiler's self time of two steps by where it goes:
block 1's convolutions, block 1's element-wise work (LayerNorm, GELU, the product, padding, pooling,
and the fills and copies of its 84x84 maps, the input's conversion included), the other blocks'
convolutions and element-wise work, and the rest (linear layers, the loss, the optimizer). Last, the ATen
kernels of block 1's element-wise work alone on one 128x32x84x84 map, with a plain product as the
memory-bound yardstick. Compare numbers of one run.
"""

import argparse
import pathlib
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
import pqn_hadamax as pqn  # noqa: E402


def train_rate(net, optimizer, obs, actions, returns, bf16, steps):
    for _ in range(2):
        pqn.train_step(net, optimizer, obs, actions, returns, 10.0, bf16)
    start = time.perf_counter()
    for _ in range(steps):
        pqn.train_step(net, optimizer, obs, actions, returns, 10.0, bf16)
    return obs.shape[0] * steps / (time.perf_counter() - start)


def grouped_profile(net, optimizer, obs, actions, returns, bf16, unprofiled_ms, attempts=5):
    """Self CPU ms per train step, by group. An op belongs to block 1 when one of its inputs is a map of
    84 or more pixels a side (block 1 works at 84x84; the others at 24x24 and less). Profiled steps
    sometimes run 2-3x slower than unprofiled ones (the profiler's own allocations fragment the heap
    the big maps reuse), so a profile is kept only when its total is within 25% of the unprofiled step."""
    for _ in range(attempts):
        with torch.profiler.profile(record_shapes=True) as prof:
            for _ in range(2):
                pqn.train_step(net, optimizer, obs, actions, returns, 10.0, bf16)
        groups = dict.fromkeys(
            [
                "block 1 convolutions",
                "block 1 element-wise",
                "other convolutions",
                "other element-wise",
                "rest (linear layers, loss, optimizer)",
            ],
            0.0,
        )
        for event in prof.key_averages(group_by_input_shape=True):
            maps = [s for s in event.input_shapes if len(s) == 4]
            block1 = any(max(s[1:]) >= 84 for s in maps)
            if "convolution" in event.key:
                group = "block 1 convolutions" if block1 else "other convolutions"
            elif maps:
                group = "block 1 element-wise" if block1 else "other element-wise"
            else:
                group = "rest (linear layers, loss, optimizer)"
            groups[group] += event.self_cpu_time_total / 1e3 / 2
        if sum(groups.values()) < 1.25 * unprofiled_ms:
            break
    return groups


def kernel_times(dtype, batch):
    """ms of each ATen kernel of block 1's element-wise work on one (batch, 32, 84, 84) map."""
    x = torch.randn(batch, 32, 84, 84, dtype=dtype).contiguous(memory_format=torch.channels_last)
    weight, bias = torch.ones(32, dtype=dtype), torch.zeros(32, dtype=dtype)
    kernels = {
        "product x * x (memory-bound yardstick)": lambda: x * x,
        "LayerNorm over the 32 channels": lambda: F.layer_norm(x.permute(0, 2, 3, 1), (32,), weight, bias, 1e-6),
        "GELU, tanh form (the encoder's)": lambda: F.gelu(x, approximate="tanh"),
        "GELU, erf form (for comparison)": lambda: F.gelu(x),
        "tanh alone": lambda: torch.tanh(x),
    }
    out = {}
    for name, fn in kernels.items():
        fn()
        start = time.perf_counter()
        for _ in range(5):
            fn()
        out[name] = (time.perf_counter() - start) / 5 * 1e3
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=128, help="the train minibatch (PQN's is 128)")
    parser.add_argument("--steps", type=int, default=6, help="timed train steps per precision")
    opts = parser.parse_args()
    pqn.tune_malloc()
    torch.manual_seed(0)
    obs = torch.randint(0, 256, (opts.batch, 4, 84, 84), dtype=torch.uint8)
    actions, returns = torch.randint(0, 4, (opts.batch,)), torch.randn(opts.batch)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, minibatch {opts.batch}\n")
    for precision in ("fp32", "bf16"):
        bf16 = precision == "bf16"
        net = pqn.QNetwork(pqn.make_encoder((4, 84, 84)), 4).to(memory_format=torch.channels_last)
        optimizer = pqn.make_optimizer(net, 2.5e-4)
        rate = train_rate(net, optimizer, obs, actions, returns, bf16, opts.steps)
        unprofiled_ms = opts.batch / rate * 1e3
        groups = grouped_profile(net, optimizer, obs, actions, returns, bf16, unprofiled_ms)
        total = sum(groups.values())
        print(
            f"## {precision}: {rate:,.0f} train samples/s, {unprofiled_ms:,.0f} ms per step "
            f"({total:,.0f} ms profiled)\n"
        )
        print("| where | ms per step (profiled) | share |\n|---|---:|---:|")
        for name, ms in groups.items():
            print(f"| {name} | {ms:,.0f} | {ms / total:.0%} |")
        print()
        dtype = torch.bfloat16 if bf16 else torch.float32
        print(f"ATen kernels on one {opts.batch}x32x84x84 {precision} map (forward only):\n")
        print("| kernel | ms |\n|---|---:|")
        for name, ms in kernel_times(dtype, opts.batch).items():
            print(f"| {name} | {ms:,.1f} |")
        print()


if __name__ == "__main__":
    main()
