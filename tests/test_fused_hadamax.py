"""--compile's fused Hadamax block against the reference HadamaxBlock it replaces.

The kernels are plain tensor code, so most tests run them eagerly (fast, and the same math Inductor
compiles); one test compiles them and holds the compiled network to the reference too.
"""

import copy

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import c51_hadamax
import dqn_hadamax
import pqn_hadamax as pqn
import rainbow_hadamax

EAGER_KERNELS = (pqn.hadamax_pool_forward, pqn.hadamax_pool_backward)
# (block settings, input size): the two pools that tile the map, 4x4/4 VALID (block 1) and 2x2/2 SAME (block 2),
# the first on a map it divides and on one whose last rows it leaves out, the second on an odd map (it pads
# with -inf) and an even one.
GEOMETRIES = {
    "pool4_valid": (dict(stride=1, pool=4, pool_stride=4, pool_same=False), 20),
    "pool4_valid_remainder": (dict(stride=1, pool=4, pool_stride=4, pool_same=False), 22),
    "pool2_same_odd": (dict(stride=1, pool=2, pool_stride=2), 11),
    "pool2_same_even": (dict(stride=1, pool=2, pool_stride=2), 12),
}


def randomized(module: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial LayerNorm scales and biases and conv biases (they start at 1 and 0)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("norms.0.weight") or name.endswith("norms.1.weight"):
                p.copy_(1 + 0.3 * torch.randn(p.shape, generator=generator))
            elif "norms" in name or "convs" in name and name.endswith("bias"):
                p.copy_(0.2 * torch.randn(p.shape, generator=generator))
    return module


def fused_copy(module: nn.Module, kernels=EAGER_KERNELS) -> nn.Module:
    """A copy of `module` whose HadamaxBlocks with a tiling pool are FusedHadamaxBlocks, as fuse_hadamax_blocks
    swaps them, with eager kernels unless given."""
    fused = copy.deepcopy(module)
    if isinstance(fused, pqn.HadamaxBlock):
        return pqn.FusedHadamaxBlock(fused, kernels)
    blocks = [
        (parent, name, child)
        for parent in fused.modules()
        for name, child in parent.named_children()
        if isinstance(child, pqn.HadamaxBlock) and child.pool and child.pool == child.pool_stride
    ]
    assert blocks
    for parent, name, block in blocks:
        setattr(parent, name, pqn.FusedHadamaxBlock(block, kernels))
    return fused


def outputs_and_grads(module: nn.Module, x: torch.Tensor, grad_out=None, bf16: bool = False):
    x = x.detach().clone().requires_grad_(x.is_floating_point())
    with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        out = module(x)
    out = out.float()
    grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)) if grad_out is None else grad_out
    inputs = [x] if x.requires_grad else []
    grads = torch.autograd.grad(out, inputs + list(module.parameters()), grad_out)
    return (
        out.detach(),
        dict(zip((["input"] if inputs else []) + [n for n, _ in module.named_parameters()], grads)),
        grad_out,
    )


def relative_errors(a, b):
    return {k: ((a[k] - b[k]).abs().max() / b[k].abs().max().clamp_min(1e-12)).item() for k in b}


@pytest.mark.parametrize("geometry", list(GEOMETRIES))
def test_fused_block_equals_the_reference_block_in_fp32(geometry):
    settings, size = GEOMETRIES[geometry]
    torch.manual_seed(0)
    block = randomized(pqn.HadamaxBlock(3, 8, 4, **settings))
    x = torch.randn(2, 3, size, size).contiguous(memory_format=torch.channels_last)
    ref_out, ref_grads, grad_out = outputs_and_grads(block, x)
    out, grads, _ = outputs_and_grads(fused_copy(block), x, grad_out)
    assert out.shape == ref_out.shape
    assert ((out - ref_out).abs().max() / ref_out.abs().max()).item() < 1e-5
    assert list(grads) == list(ref_grads)  # the same parameters, in the same order, under the same names
    worst = relative_errors(grads, ref_grads)
    assert max(worst.values()) < 1e-5, worst


@pytest.mark.parametrize("variant", [dict(), dict(depth=5), dict(depth=7)], ids=["depth3", "depth5", "depth7"])
def test_fused_encoder_equals_the_reference_encoder_in_fp32(variant):
    torch.manual_seed(0)
    encoder = randomized(pqn.Hadamax((4, 36, 36), **variant))
    obs = torch.randint(0, 256, (3, 4, 36, 36), dtype=torch.uint8)
    ref_out, ref_grads, grad_out = outputs_and_grads(encoder, obs)
    out, grads, _ = outputs_and_grads(fused_copy(encoder), obs, grad_out)
    assert ((out - ref_out).abs().max() / ref_out.abs().max()).item() < 1e-5
    worst = relative_errors(grads, ref_grads)
    assert max(worst.values()) < 1e-5, max(worst.items(), key=lambda kv: kv[1])


def test_fused_encoder_in_bf16_is_no_worse_than_the_reference_in_bf16():
    """Against the fp32 reference, under the same bf16 autocast: the fused block's Q-values and its gradient as
    a whole may not be further off than the reference block's. (It computes LayerNorm and GELU in fp32 from the
    bf16 conv output; measured on seeds 0-2, its errors were 0.73-0.83x the reference's for the output and
    0.74-0.89x for the gradient.) A single parameter's error is a rounding draw of its own, up to 2.4x the
    reference's over those seeds: each is held within 3x, which a wrong formula would exceed by far."""
    torch.manual_seed(0)
    encoder = randomized(pqn.Hadamax((4, 84, 84)))
    obs = torch.randint(0, 256, (4, 4, 84, 84), dtype=torch.uint8)
    exact_out, exact_grads, grad_out = outputs_and_grads(encoder, obs)
    ref_out, ref_grads, _ = outputs_and_grads(encoder, obs, grad_out, bf16=True)
    out, grads, _ = outputs_and_grads(fused_copy(encoder), obs, grad_out, bf16=True)
    assert (out - exact_out).abs().max() <= (ref_out - exact_out).abs().max()
    flat = lambda g: torch.cat([v.flatten() for v in g.values()])  # noqa: E731
    error = lambda g: ((flat(g) - flat(exact_grads)).norm() / flat(exact_grads).norm()).item()  # noqa: E731
    assert error(grads) <= error(ref_grads), (error(grads), error(ref_grads))
    ref_worst, worst = relative_errors(ref_grads, exact_grads), relative_errors(grads, exact_grads)
    for name in exact_grads:
        assert worst[name] <= 3 * ref_worst[name], (name, worst[name], ref_worst[name])


def test_ties_in_the_pool_route_the_gradient_as_max_pool2d():
    """A map that is constant over each window (an input that is constant, so every pixel of a conv output
    away from the border is the same): every window is a tie, and max_pool2d gives the gradient to the first
    pixel of a window in row-major order. The fused block must pick the same pixels."""
    torch.manual_seed(0)
    for settings in (dict(stride=1, pool=4, pool_stride=4, pool_same=False), dict(stride=1, pool=2, pool_stride=2)):
        block = randomized(pqn.HadamaxBlock(2, 4, 1, **settings))  # a 1x1 conv: constant in, constant out
        x = torch.full((1, 2, 9, 9), 0.7).contiguous(memory_format=torch.channels_last)
        x[..., 4:, :] = -0.3  # two constant regions, each a tie over its windows (and 2x2/2 pads the odd map)
        ref_out, ref_grads, grad_out = outputs_and_grads(block, x)
        out, grads, _ = outputs_and_grads(fused_copy(block), x, grad_out)
        torch.testing.assert_close(out, ref_out, rtol=1e-6, atol=1e-6)
        # The input's gradient says which pixel each window routed to: zero everywhere else.
        assert torch.equal(grads["input"] != 0, ref_grads["input"] != 0), settings
        for name in ref_grads:
            torch.testing.assert_close(grads[name], ref_grads[name], rtol=1e-5, atol=1e-6)


def test_the_fused_forward_picks_the_first_maximum_of_each_window_as_max_pool2d():
    """hadamax_pool_forward's argmax against max_pool2d's indices on the reference's own product map, for conv
    outputs of 0s and 1s over 2 channels a branch: pixels with the same channels give exactly the same value in
    either computation, so most windows hold ties, and both must name the window's first maximum."""
    generator = torch.Generator().manual_seed(0)
    weight, bias = 1 + 0.3 * torch.randn(4, generator=generator), 0.2 * torch.randn(4, generator=generator)
    gelu = nn.GELU(approximate="tanh")
    for pool, size, pad in ((4, 12, (0, 0, 0, 0)), (2, 7, (0, 1, 0, 1))):
        y = torch.randint(0, 2, (2, 4, size, size), generator=generator).float()
        y = y.contiguous(memory_format=torch.channels_last)
        branches = [
            F.layer_norm(
                y[:, h * 2 : (h + 1) * 2].permute(0, 2, 3, 1),
                (2,),
                weight[h * 2 : (h + 1) * 2],
                bias[h * 2 : (h + 1) * 2],
                1e-6,
            ).permute(0, 3, 1, 2)
            for h in (0, 1)
        ]
        product = F.pad(gelu(branches[0]) * gelu(branches[1]), pad, value=float("-inf"))
        _, expected = F.max_pool2d(product, pool, pool, return_indices=True)  # flat indices into the padded map
        _, index = pqn.hadamax_pool_forward(y, weight, bias, 1e-6, pool, pad)
        index = index.long()
        rows = torch.arange(index.shape[2]).view(1, 1, -1, 1) * pool + index // pool
        cols = torch.arange(index.shape[3]).view(1, 1, 1, -1) * pool + index % pool
        assert torch.equal(rows * product.shape[3] + cols, expected), pool


@pytest.mark.parametrize(
    "ablation",
    [dict(hadamard=False), dict(activation="relu"), dict(maxpool=False)],
    ids=["no_hadamard", "relu", "no_maxpool"],
)
def test_ablations_fall_back_to_the_reference_block_and_say_so(ablation):
    network = pqn.QNetwork(pqn.Hadamax((4, 36, 36), **ablation), 3)
    before = {k: v.clone() for k, v in network.state_dict().items()}
    fused, note = pqn.fuse_hadamax_blocks(network)
    assert not fused and "the reference blocks run" in note
    assert not any(isinstance(m, pqn.FusedHadamaxBlock) for m in network.modules())
    assert sum(isinstance(m, pqn.HadamaxBlock) for m in network.modules()) == 3
    assert all(torch.equal(before[k], v) for k, v in network.state_dict().items())
    _, _, line = pqn.compile_networks(network, torch.device("cpu"))
    assert line.startswith("--compile: the fused Hadamax block needs ") and line.endswith("; acting compiled")


@pytest.mark.parametrize("depth", [3, 5, 7])
def test_only_the_blocks_with_a_tiling_pool_are_fused(depth):
    """The 3x3/1 pool's block and the deeper variants' blocks without a pool stay the reference."""
    network = pqn.QNetwork(pqn.Hadamax((4, 36, 36), depth=depth), 3)
    assert pqn.fuse_hadamax_blocks(network) == (
        True,
        f"2 of {depth} Hadamax blocks fused (those with a 4x4/4 or 2x2/2 pool)",
    )
    blocks = list(network.encoder.blocks)[:-1]  # the last is the Flatten
    assert [type(b).__name__ for b in blocks] == ["FusedHadamaxBlock"] * 2 + ["HadamaxBlock"] * (depth - 2)
    assert [b.pool for b in blocks[2:]] == [0] * ((depth - 3) // 2) + [3] + [0] * ((depth - 3) // 2)


def test_fused_networks_keep_the_state_dict_keys_so_files_load_either_way():
    torch.manual_seed(0)
    reference = randomized(pqn.QNetwork(pqn.Hadamax((4, 36, 36)), 3))
    fused = pqn.QNetwork(pqn.Hadamax((4, 36, 36)), 3)
    assert pqn.fuse_hadamax_blocks(fused) == (True, "2 of 3 Hadamax blocks fused (those with a 4x4/4 or 2x2/2 pool)")
    assert list(fused.state_dict()) == list(reference.state_dict())
    fused.load_state_dict(reference.state_dict())  # a reference checkpoint into a --compile run
    obs = torch.randint(0, 256, (2, 4, 36, 36), dtype=torch.uint8)
    fused_eager = fused_copy(reference)
    torch.testing.assert_close(fused_eager(obs), reference(obs), rtol=1e-5, atol=1e-6)
    back = pqn.QNetwork(pqn.Hadamax((4, 36, 36)), 3)
    back.load_state_dict(fused.state_dict())  # and a --compile checkpoint into a plain run
    torch.testing.assert_close(back(obs), reference(obs), rtol=0, atol=0)


@pytest.mark.parametrize("module", [dqn_hadamax, c51_hadamax, rainbow_hadamax], ids=lambda m: m.__name__)
def test_the_dqn_family_fuses_both_networks_under_compile_on_the_cpu(module):
    obs_shape = (4, 36, 36)
    if module is rainbow_hadamax:
        args = rainbow_hadamax.Args()
        q_network, target_network = (rainbow_hadamax.make_network(obs_shape, 3, args) for _ in range(2))
    else:
        make = lambda: module.QNetwork(module.make_encoder(obs_shape, nature_layer_norm=False), 3)  # noqa: E731
        q_network, target_network = make(), make()
    passes = module.compile_networks(q_network, target_network, torch.device("cpu"))
    assert passes[-1] == "--compile: 2 of 3 Hadamax blocks fused (those with a 4x4/4 or 2x2/2 pool) in both networks"
    for network in (q_network, target_network):
        assert sum(isinstance(m, module.FusedHadamaxBlock) for m in network.modules()) == 2
        assert sum(isinstance(m, module.HadamaxBlock) for m in network.modules()) == 1
    target_network.load_state_dict(q_network.state_dict())  # the target update still finds every key


@pytest.mark.slow
def test_compiled_fused_network_equals_the_reference():
    """The compiled kernels (Inductor's C++), on a small Hadamax: blocks 1 and 2 fused, block 3 the reference."""
    torch.manual_seed(0)
    reference = randomized(pqn.QNetwork(pqn.Hadamax((4, 36, 36)), 3))
    compiled = copy.deepcopy(reference)
    assert pqn.fuse_hadamax_blocks(compiled)[0]
    obs = torch.randint(0, 256, (5, 4, 36, 36), dtype=torch.uint8)
    ref_out, ref_grads, grad_out = outputs_and_grads(reference, obs)
    out, grads, _ = outputs_and_grads(compiled, obs, grad_out)
    assert ((out - ref_out).abs().max() / ref_out.abs().max()).item() < 1e-5
    worst = relative_errors(grads, ref_grads)
    assert max(worst.values()) < 1e-5, max(worst.items(), key=lambda kv: kv[1])
    with torch.no_grad():  # the acting pass: no graph, the same values
        torch.testing.assert_close(compiled(obs), reference(obs), rtol=1e-5, atol=1e-6)


def test_the_fft_convolution_benchmark_computes_block_1s_convolution_and_its_weight_gradient(tmp_path):
    """benchmarks/conv_fft.py, which measured FFT convolution against the direct one for block 1, compares like
    with like: its FFT forward equals F.conv2d and its weight gradient equals autograd's, on block 1's 8x8
    kernels and a small frame, at an FFT side just big enough and at a larger one; a side too small is refused."""
    import importlib.util
    import subprocess
    import sys

    from conftest import ROOT

    spec = importlib.util.spec_from_file_location("conv_fft", ROOT / "benchmarks" / "conv_fft.py")
    conv_fft = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conv_fft)
    torch.manual_seed(0)
    x = torch.rand(3, 4, 19, 19, dtype=torch.float64)
    weight = torch.randn(6, 4, 8, 8, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(6, dtype=torch.float64)
    reference = F.conv2d(x, weight, bias)
    grad_out = torch.randn_like(reference)
    (reference * grad_out).sum().backward()
    for size in (19, 32):
        assert torch.allclose(conv_fft.fft_conv2d(x, weight.detach(), bias, size), reference, atol=1e-10)
        assert torch.allclose(conv_fft.fft_conv2d_weight_grad(x, grad_out, 8, size), weight.grad, atol=1e-10)
    with pytest.raises(ValueError, match="would wrap"):
        conv_fft.fft_conv2d(x, weight.detach(), bias, 18)
    out = tmp_path / "conv_fft.md"
    subprocess.run(
        [sys.executable, ROOT / "benchmarks" / "conv_fft.py", "--batch", "2", "--repeats", "1", "--out", out],
        check=True,
        capture_output=True,
        timeout=120,
    )
    rows = [
        line
        for line in out.read_text().splitlines()
        if line.startswith("| forward") or line.startswith("| weight gradient")
    ]
    assert len(rows) == 2 and all(float(row.split("|")[-2]) < 1e-4 for row in rows)
