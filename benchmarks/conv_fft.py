"""Block 1's convolution by FFT against the direct convolution the scripts use, interleaved in one process.

    python benchmarks/conv_fft.py [--batch 128] [--fft-size 96] [--repeats 5] [--out benchmarks/conv_fft.md]

Hadamax's first block convolves the 4 stacked frames, SAME-padded to 91x91, with 8x8 kernels into 2 x 32
channels (both branches as one convolution, as the fused block runs them). On an AVX2 CPU that convolution,
forward and weight gradient, is most of a fp32 train step (docs/speed.md), so the question is whether a
cheaper algorithm exists for it. An 8x8 kernel is where FFT convolution starts to pay in arithmetic: about
30 MFLOP a frame stack against 231 MFLOP direct. This measures, at the train step's minibatch:
- forward: F.conv2d on channels_last tensors (the scripts' layout), and rfft2 of the input and the kernels,
  a per-frequency product summed over the 4 input channels (one batched matmul), irfft2, cropped to 84x84;
- weight gradient: ATen's convolution_backward for the weight alone, and the FFT correlation of the input
  with the output gradient summed over the batch (one batched matmul per frequency), cropped to 8x8.
Both are checked against the direct results first (max abs difference over the max abs value). It reports
medians, the ratio of the medians and the range of the per-turn ratios; only ratios of one run mean much
on a shared machine, so the load average is printed beside them.
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import speed  # noqa: E402  (its machine(): the CPU's name and instruction sets, cores, torch, threads)

IN_CHANNELS, OUT_CHANNELS, KERNEL, FRAME = 4, 64, 8, 84
PADDED = FRAME + KERNEL - 1  # SAME padding of an 84x84 frame for an 8x8 kernel at stride 1


def fft_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, size: int) -> torch.Tensor:
    """Valid cross-correlation of x (B, C, H, W) with weight (O, C, k, k), as F.conv2d, by a size x size FFT."""
    batch, k, out = x.shape[0], weight.shape[-1], x.shape[-1] - weight.shape[-1] + 1
    if size < x.shape[-1]:
        raise ValueError(f"--fft-size {size} is below the padded frame's {x.shape[-1]}: the product would wrap")
    xs = torch.fft.rfft2(x, s=(size, size)).flatten(2).permute(2, 0, 1)  # (F, B, C)
    ws = torch.fft.rfft2(weight.flip(-1, -2), s=(size, size)).flatten(2).permute(2, 1, 0)  # (F, C, O)
    ys = torch.bmm(xs, ws).permute(1, 2, 0).reshape(batch, weight.shape[0], size, size // 2 + 1)
    y = torch.fft.irfft2(ys, s=(size, size))[..., k - 1 : k - 1 + out, k - 1 : k - 1 + out]
    return y + bias.view(1, -1, 1, 1)


def fft_conv2d_weight_grad(x: torch.Tensor, grad_out: torch.Tensor, k: int, size: int) -> torch.Tensor:
    """d(sum(grad_out * conv2d(x, w)))/dw for a k x k kernel: sum over the batch of x correlated with grad_out."""
    out = grad_out.shape[-1]
    xs = torch.fft.rfft2(x, s=(size, size)).flatten(2).permute(2, 1, 0)  # (F, C, B)
    gs = torch.fft.rfft2(grad_out.flip(-1, -2), s=(size, size)).flatten(2).permute(2, 0, 1)  # (F, B, O)
    ws = torch.bmm(xs, gs).permute(2, 1, 0).reshape(grad_out.shape[1], x.shape[1], size, size // 2 + 1)
    return torch.fft.irfft2(ws, s=(size, size))[..., out - 1 : out - 1 + k, out - 1 : out - 1 + k]


def direct_weight_grad(x: torch.Tensor, grad_out: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    mask = (False, True, False)  # the weight's gradient only: block 1's input is the frames
    return torch.ops.aten.convolution_backward(
        grad_out, x, weight, None, (1, 1), (0, 0), (1, 1), False, (0, 0), 1, mask
    )[1]


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).abs().max() / b.abs().max()).item()


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=128, help="frame stacks per call (PQN's minibatch: 128)")
    parser.add_argument("--fft-size", type=int, default=96, help="FFT side, at least the padded frame's 91")
    parser.add_argument("--repeats", type=int, default=5, help="timed turns of each variant, after one warm-up")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "conv_fft.md"), help="where the table goes")
    opts = parser.parse_args()
    torch.manual_seed(0)
    x = torch.rand(opts.batch, IN_CHANNELS, PADDED, PADDED)
    weight = torch.randn(OUT_CHANNELS, IN_CHANNELS, KERNEL, KERNEL) * 0.05
    bias = torch.randn(OUT_CHANNELS) * 0.1
    grad_out = torch.randn(opts.batch, OUT_CHANNELS, FRAME, FRAME)
    x_cl, weight_cl, grad_cl = (t.contiguous(memory_format=torch.channels_last) for t in (x, weight, grad_out))

    pairs = {
        "forward": (lambda: F.conv2d(x_cl, weight_cl, bias), lambda: fft_conv2d(x, weight, bias, opts.fft_size)),
        "weight gradient": (
            lambda: direct_weight_grad(x_cl, grad_cl, weight_cl),
            lambda: fft_conv2d_weight_grad(x, grad_out, KERNEL, opts.fft_size),
        ),
    }
    errors = {name: relative_error(fft(), direct()) for name, (direct, fft) in pairs.items()}
    load_start = os.getloadavg()
    rows = []
    for name, (direct, fft) in pairs.items():
        times = {"direct": [], "fft": []}
        for _ in range(opts.repeats + 1):  # the first turn warms both up and is dropped
            times["direct"].append(timed(direct))
            times["fft"].append(timed(fft))
        direct_t, fft_t = times["direct"][1:], times["fft"][1:]
        turns = [d / f for d, f in zip(direct_t, fft_t)]
        rows.append((name, statistics.median(direct_t), statistics.median(fft_t), min(turns), max(turns)))
    load_end = os.getloadavg()

    lines = [
        f"Machine: {speed.machine()}, fp32. Batch {opts.batch}, input {IN_CHANNELS}x{PADDED}x{PADDED}, "
        f"{OUT_CHANNELS} filters of {KERNEL}x{KERNEL}, FFT {opts.fft_size}x{opts.fft_size}, medians of "
        f"{opts.repeats} interleaved turns. Load average (1/5/15 min) at start "
        f"{' '.join(f'{v:.2f}' for v in load_start)}, at end {' '.join(f'{v:.2f}' for v in load_end)}.",
        "",
        "| block 1's convolution | direct, ms | FFT, ms | FFT speed against direct | per-turn range "
        "| FFT error (max abs / max) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, direct_s, fft_s, low, high in rows:
        lines.append(
            f"| {name} | {direct_s * 1e3:,.0f} | {fft_s * 1e3:,.0f} | {direct_s / fft_s:.2f}x | "
            f"{low:.2f}-{high:.2f}x | {errors[name]:.1e} |"
        )
    text = "\n".join(lines) + "\n"
    Path(opts.out).write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
