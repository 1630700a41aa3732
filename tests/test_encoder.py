"""The Hadamax encoder against the authors' JAX reference (SPEC 1), checked with independent computations."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import pqn_hadamax as pqn


def count(module):
    return sum(p.numel() for p in module.parameters())


def test_block_shapes_at_84x84():
    encoder = pqn.make_encoder((4, 84, 84))
    x = torch.rand(2, 4, 84, 84)
    shapes = []
    for block in encoder.blocks[:-1]:
        x = block(x)
        shapes.append(tuple(x.shape[1:]))
    assert shapes == [(32, 21, 21), (64, 11, 11), (64, 11, 11)]
    assert encoder.blocks[-1](x).shape == (2, 7744)
    assert encoder.fc.in_features == 7744 and encoder.out_features == 512


@pytest.mark.parametrize("num_actions, expected", [(6, 4_126_150), (4, 4_125_124)])
def test_parameter_count(num_actions, expected):
    assert count(pqn.QNetwork(pqn.make_encoder((4, 84, 84)), num_actions)) == expected


def brute_force_conv(x, weight, bias, pad_before, pad_after):
    """Stride-1 cross-correlation by explicit loops, padding pad_before rows/cols at the start, pad_after at the end."""
    c, h, w = x.shape
    xp = np.zeros((c, h + pad_before + pad_after, w + pad_before + pad_after))
    xp[:, pad_before : pad_before + h, pad_before : pad_before + w] = x
    o, _, k, _ = weight.shape
    out = np.zeros((o, h + pad_before + pad_after - k + 1, w + pad_before + pad_after - k + 1))
    for i in range(out.shape[1]):
        for j in range(out.shape[2]):
            out[:, i, j] = np.tensordot(weight, xp[:, i : i + k, j : j + k], axes=3) + bias
    return out


@pytest.mark.parametrize("kernel, before, after", [(8, 3, 4), (4, 1, 2), (3, 1, 1)])
def test_same_padding_is_asymmetric_like_jax(kernel, before, after):
    """The block's conv equals a brute-force conv padded (before, after) as SPEC 1 states, and neither the
    mirrored padding nor the symmetric k//2 padding of the authors' PyTorch port (which grows 84 to 85)."""
    torch.manual_seed(0)
    block = pqn.HadamaxBlock(2, 3, kernel, hadamard=False)
    x = torch.randn(1, 2, 9, 9, dtype=torch.float64)
    conv = block.convs[0].double()
    got = conv(pqn.pad_same(x, kernel, 1)).detach().numpy()[0]
    w, b = conv.weight.detach().numpy(), conv.bias.detach().numpy()
    expected = brute_force_conv(x.numpy()[0], w, b, before, after)
    assert got.shape == expected.shape == (3, 9, 9)
    np.testing.assert_allclose(got, expected, atol=1e-10)
    if before != after:
        mirrored = brute_force_conv(x.numpy()[0], w, b, after, before)
        assert not np.allclose(got, mirrored, atol=1e-6)
        symmetric = brute_force_conv(x.numpy()[0], w, b, kernel // 2, kernel // 2)  # the PyTorch port's padding
        assert symmetric.shape != got.shape


def test_same_padding_formula():
    assert pqn.same_padding(84, 8, 1) == (3, 4)
    assert pqn.same_padding(21, 4, 1) == (1, 2)
    assert pqn.same_padding(21, 2, 2) == (0, 1)  # the -inf row/col of block 2's pool goes at the end
    assert pqn.same_padding(11, 3, 1) == (1, 1)
    assert pqn.same_padding(84, 4, 4) == (0, 0)


def test_maxpool_pads_with_minus_infinity_at_the_end():
    # A map that is negative everywhere: padding with 0 would put zeros on the border.
    x = -torch.rand(1, 1, 21, 21) - 0.5
    pooled = F.max_pool2d(pqn.pad_same(x, 2, 2, float("-inf")), 2, 2)
    assert pooled.shape[-2:] == (11, 11)
    expected = np.full((11, 11), -np.inf)
    xn = x.numpy()[0, 0]
    for i in range(11):
        for j in range(11):  # windows start at 2i, 2j and the padding only adds -inf at the end
            expected[i, j] = xn[2 * i : 2 * i + 2, 2 * j : 2 * j + 2].max()
    np.testing.assert_allclose(pooled.numpy()[0, 0], expected)
    assert (pooled < 0).all()

    # Through a whole block: GELU(LN) outputs are negative when LN's bias is -1 and scale 0.
    block = pqn.HadamaxBlock(1, 4, 3, pool=3, pool_stride=1, hadamard=False)
    with torch.no_grad():
        block.norms[0].weight.zero_()
        block.norms[0].bias.fill_(-1.0)
    out = block(torch.randn(1, 1, 11, 11))
    gelu_minus_one = 0.5 * -1.0 * (1 + math.tanh(math.sqrt(2 / math.pi) * (-1.0 - 0.044715)))
    np.testing.assert_allclose(out.detach().numpy(), gelu_minus_one, rtol=1e-6)


def test_layernorm_normalizes_channels_at_each_pixel():
    torch.manual_seed(0)
    norm = pqn.ChannelLayerNorm(8)
    with torch.no_grad():
        norm.weight.copy_(torch.linspace(0.5, 2.0, 8))
        norm.bias.copy_(torch.linspace(-1.0, 1.0, 8))
    # Pixels with very different scales and offsets, so normalizing over (C, H, W) gives another answer.
    x = torch.randn(3, 8, 5, 6, dtype=torch.float64) * torch.rand(3, 1, 5, 6) * 10 + torch.randn(3, 1, 5, 6) * 5
    got = norm.double()(x).detach().numpy()
    xn = x.numpy()
    expected = np.empty_like(xn)
    for b in range(3):
        for i in range(5):
            for j in range(6):
                v = xn[b, :, i, j]
                expected[b, :, i, j] = (v - v.mean()) / np.sqrt(v.var() + 1e-6) * np.linspace(
                    0.5, 2.0, 8
                ) + np.linspace(-1, 1, 8)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    per_sample = F.layer_norm(x, x.shape[1:], eps=1e-6).numpy()  # the authors' PyTorch port's deviation
    assert not np.allclose(got, per_sample, atol=1e-3)
    assert norm.eps == 1e-6


def test_layernorm_inside_the_encoder_spans_channels(monkeypatch):
    """Every LayerNorm the encoder applies to a conv map normalizes a length-C axis with a learned affine."""
    seen = []
    real = F.layer_norm

    def spy(x, shape, weight=None, bias=None, eps=1e-5):
        seen.append((tuple(shape), weight is not None and bias is not None, eps))
        return real(x, shape, weight, bias, eps)

    monkeypatch.setattr(F, "layer_norm", spy)
    pqn.make_encoder((4, 84, 84))(torch.zeros(1, 4, 84, 84, dtype=torch.uint8))
    assert seen[:6] == [((32,), True, 1e-6)] * 2 + [((64,), True, 1e-6)] * 4
    assert seen[-1] == ((512,), True, 1e-6)


def test_gelu_is_the_tanh_approximation():
    encoder = pqn.make_encoder((4, 84, 84))
    x = torch.linspace(-4, 4, 1001, dtype=torch.float64)
    tanh_gelu = 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))
    erf_gelu = 0.5 * x * (1 + torch.erf(x / math.sqrt(2)))
    assert (tanh_gelu - erf_gelu).abs().max() > 1e-4  # the two are distinguishable on this grid
    for act in [encoder.blocks[0].act, encoder.blocks[1].act, encoder.blocks[2].act, encoder.act]:
        torch.testing.assert_close(act(x), tanh_gelu, atol=1e-12, rtol=0)


def test_hadamard_product_of_two_branches():
    torch.manual_seed(0)
    block = pqn.HadamaxBlock(2, 4, 3, pool=0)
    x = torch.randn(1, 2, 7, 7)
    xp = F.pad(x, (1, 1, 1, 1))
    branches = [
        F.gelu(F.layer_norm(conv(xp).permute(0, 2, 3, 1), (4,), norm.weight, norm.bias, 1e-6), approximate="tanh")
        for conv, norm in zip(block.convs, block.norms)
    ]
    torch.testing.assert_close(block(x), (branches[0] * branches[1]).permute(0, 3, 1, 2))


def test_initialization():
    torch.manual_seed(0)
    model = pqn.QNetwork(pqn.make_encoder((4, 84, 84)), 6)
    enc = model.encoder

    def check(weight, std):
        w = weight.detach().flatten().double()
        assert abs(w.std().item() / std - 1) < 0.05, (w.std().item(), std)
        assert w.abs().max().item() <= 2 * std / 0.87962566103423978 + 1e-6  # truncated at two stddevs

    for block in enc.blocks[:-1]:
        for conv in block.convs:
            fan_in = conv.in_channels * conv.kernel_size[0] ** 2
            fan_out = conv.out_channels * conv.kernel_size[0] ** 2
            check(conv.weight, math.sqrt(2 / (fan_in + fan_out)))  # glorot normal
            assert (conv.bias == 0).all()
        for norm in block.norms:
            assert (norm.weight == 1).all() and (norm.bias == 0).all()
    check(enc.fc.weight, math.sqrt(2 / 7744))  # he normal
    check(model.q.weight, math.sqrt(1 / 512))  # lecun normal
    assert (enc.fc.bias == 0).all() and (model.q.bias == 0).all()


def test_impala_initialization_is_flax_s_default():
    """The authors' flax ResNet-15 sets no kernel_init: every conv and the Linear 256 get flax's lecun_normal,
    variance_scaling(1, fan_in, truncated_normal): a unit normal cut at +-2, rescaled to variance 1/fan_in
    (flax's fan_in of a 3x3 conv is 9 x in_channels). Biases are zero. Checked per layer (std, mean, the
    cut) and pooled against the truncated normal by a Kolmogorov-Smirnov test; He init (scale 2) would be 41%
    too wide."""
    torch.manual_seed(0)
    enc = pqn.make_encoder((4, 84, 84), encoder="impala")
    layers = [m for m in enc.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert len(layers) == 5 * 5 + 1  # per stage one conv and two residual blocks of two convs; the Linear 256
    cut_std = 0.87962566103423978  # the std of a unit normal truncated to [-2, 2]
    standardized = []
    for layer in layers:
        fan_in = layer.in_features if isinstance(layer, torch.nn.Linear) else layer.in_channels * 9
        std = math.sqrt(1 / fan_in)
        w = layer.weight.detach().flatten().double()
        n = w.numel()
        assert abs(w.std().item() / std - 1) < max(0.03, 4 * 0.6 / math.sqrt(n)), (layer, w.std().item(), std)
        assert abs(w.mean().item()) < 4 * std / math.sqrt(n), layer
        bound = 2 * std / cut_std
        assert w.abs().max().item() <= bound + 1e-7 and w.abs().max().item() > 0.9 * bound, layer
        assert (layer.bias == 0).all()
        standardized.append(w / (std / cut_std))
    pooled = torch.cat(standardized).double().sort().values

    def normal_cdf(x):
        return 0.5 * (1 + torch.erf(x / math.sqrt(2)))

    truncated_cdf = (normal_cdf(pooled) - normal_cdf(torch.tensor(-2.0))) / (1 - 2 * normal_cdf(torch.tensor(-2.0)))
    assert ks_pvalue(pooled, truncated_cdf) > 0.01
    assert ks_pvalue(pooled, normal_cdf(pooled / cut_std)) < 1e-6  # the test can tell an uncut normal


def ks_pvalue(sorted_sample: torch.Tensor, cdf: torch.Tensor) -> float:
    """The one-sample Kolmogorov-Smirnov test of a sorted sample against its model CDF at each point: the
    statistic D = sup |F_n - F|, and its p-value from Kolmogorov's distribution with Stephens' small-sample
    correction, at x = (sqrt n + 0.12 + 0.11 / sqrt n) D."""
    n = sorted_sample.numel()
    ranks = torch.arange(1, n + 1, dtype=torch.float64)
    d = max((ranks / n - cdf).max().item(), (cdf - (ranks - 1) / n).max().item())
    return kolmogorov_sf((math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d)


def kolmogorov_sf(x: float) -> float:
    """P(K > x) = 2 sum_k (-1)^(k-1) exp(-2 k^2 x^2), Kolmogorov's limit distribution of sqrt(n) D."""
    return min(1.0, max(0.0, 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * x * x) for k in range(1, 101))))


def test_ks_test_against_known_values():
    """Kolmogorov's distribution at its textbook critical values; the statistic against a brute-force sup over a
    fine grid; a uniform sample passes against its own CDF and fails against a slightly wrong one."""
    for x, p in ((1.224, 0.10), (1.358, 0.05), (1.628, 0.01), (1.949, 0.001)):
        assert abs(kolmogorov_sf(x) - p) < 0.001 * max(1, 10 * p), (x, p)
    torch.manual_seed(0)
    sample = torch.rand(400, dtype=torch.float64).sort().values
    grid = torch.linspace(0, 1, 200_001, dtype=torch.float64)
    empirical = torch.searchsorted(sample, grid, right=True) / sample.numel()
    brute = (empirical - grid).abs().max().item()
    n = sample.numel()
    corrected = math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)
    assert abs(ks_pvalue(sample, sample) - kolmogorov_sf(corrected * brute)) < 1e-3
    uniform = torch.rand(5000, dtype=torch.float64).sort().values
    assert ks_pvalue(uniform, uniform) > 0.01 and ks_pvalue(uniform, uniform**1.1) < 1e-6


def test_uint8_input_is_scaled_by_255():
    torch.manual_seed(0)
    encoder = pqn.make_encoder((4, 84, 84))
    x = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    scaled = x.float() / 255.0
    torch.testing.assert_close(encoder(x), encoder.act(encoder.norm(encoder.fc(encoder.blocks(scaled)))))


@pytest.mark.parametrize(
    "kwargs, params",
    [
        (dict(encoder="nature"), None),
        (dict(encoder="impala"), None),
        (dict(maxpool=False), 4_126_150),
        # one branch fewer per block: its conv weights and bias, and its LayerNorm's scale and bias
        (
            dict(hadamard=False),
            4_126_150 - (4 * 64 * 32 + 32 + 64) - (32 * 16 * 64 + 64 + 128) - (64 * 9 * 64 + 64 + 128),
        ),
        (dict(activation="relu"), 4_126_150),
        (dict(depth=5), None),
        (dict(depth=7), None),
    ],
)
def test_baselines_and_ablations_build(kwargs, params):
    model = pqn.QNetwork(pqn.make_encoder((4, 84, 84), **kwargs), 6)
    assert model(torch.zeros(3, 4, 84, 84, dtype=torch.uint8)).shape == (3, 6)
    if params is not None:
        assert count(model) == params


def test_ablation_structure():
    no_pool = pqn.make_encoder((4, 84, 84), maxpool=False)
    assert [b.stride for b in no_pool.blocks[:-1]] == [4, 2, 1] and not any(b.pool for b in no_pool.blocks[:-1])
    one_branch = pqn.make_encoder((4, 84, 84), hadamard=False)
    assert all(len(b.convs) == 1 for b in one_branch.blocks[:-1])
    relu = pqn.make_encoder((4, 84, 84), activation="relu")
    assert all(isinstance(b.act, torch.nn.ReLU) for b in relu.blocks[:-1])
    deep = pqn.make_encoder((4, 84, 84), depth=7)
    assert [b.kernel for b in deep.blocks[:-1]] == [8, 4, 4, 4, 3, 3, 3]
    assert [b.pool for b in deep.blocks[:-1]] == [4, 2, 0, 0, 3, 0, 0]
    nature = pqn.make_encoder((4, 84, 84), encoder="nature")
    assert nature.head[0].in_features == 3136
    impala = pqn.make_encoder((4, 84, 84), encoder="impala")
    assert impala.fc.in_features == 64 * 3 * 3 and impala.out_features == 256


def test_vector_observations_get_the_hadamard_mlp():
    torch.manual_seed(0)
    mlp = pqn.make_encoder((4,))
    assert isinstance(mlp, pqn.MLPEncoder) and all(len(layer) == 2 for layer in mlp.layers)
    x = torch.randn(5, 4)
    h = x
    for layer in mlp.layers:
        a, b = (F.gelu(branch(h), approximate="tanh") for branch in layer)
        h = a * b
    torch.testing.assert_close(mlp(x), h)
    assert all(len(layer) == 1 for layer in pqn.make_encoder((4,), encoder="nature").layers)
    with pytest.raises(SystemExit, match="impala needs image"):
        pqn.make_encoder((4,), encoder="impala")
