"""The baselines each script compares Hadamax against are its reference's own networks: CleanRL's plain
Nature CNN for DQN and C51 (no LayerNorm, PyTorch's default init), PQN's LayerNorm Nature CNN for PQN."""

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import c51_hadamax as c51
import dqn_hadamax as dqn
import pqn_hadamax as pqn


def count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def cleanrl_network(module, num_actions: int, **head) -> nn.Module:
    encoder = module.make_encoder((4, 84, 84), "nature", nature_layer_norm=False)
    return module.QNetwork(encoder, num_actions, **head)


def brute_force_cleanrl(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """CleanRL's QNetwork written out: conv 8/4, conv 4/2, conv 3/1 (VALID, each ReLU), Linear 512, ReLU, Linear."""
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    assert [tuple(c.weight.shape) for c in convs] == [(32, 4, 8, 8), (64, 32, 4, 4), (64, 64, 3, 3)]
    assert [c.padding for c in convs] == [(0, 0)] * 3 and len(linears) == 2 and linears[0].weight.shape == (512, 3136)
    h = x.float() / 255.0
    for conv, stride in zip(convs, (4, 2, 1)):
        h = F.relu(F.conv2d(h, conv.weight, conv.bias, stride=stride))
    h = F.relu(F.linear(h.reshape(h.shape[0], -1), linears[0].weight, linears[0].bias))
    return F.linear(h, linears[1].weight, linears[1].bias)


@pytest.mark.parametrize("module, expected", [(dqn, 1_686_180), (c51, 1_788_780)])
def test_parameter_counts_equal_cleanrl_s_on_breakout(module, expected):
    assert count(cleanrl_network(module, 4)) == expected


def test_dqn_baseline_equals_cleanrl_s_network_written_out():
    torch.manual_seed(0)
    net = cleanrl_network(dqn, 6)
    x = torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8)
    torch.testing.assert_close(net(x), brute_force_cleanrl(net, x))
    assert not any(isinstance(m, (nn.LayerNorm, pqn.ChannelLayerNorm)) for m in net.modules())


def test_c51_baseline_equals_cleanrl_s_network_written_out():
    torch.manual_seed(0)
    net = cleanrl_network(c51, 6)
    x = torch.randint(0, 256, (5, 4, 84, 84), dtype=torch.uint8)
    torch.testing.assert_close(net.logits(x), brute_force_cleanrl(net, x).view(5, 6, 51))
    assert not any(isinstance(m, (nn.LayerNorm, c51.ChannelLayerNorm)) for m in net.modules())


@pytest.mark.parametrize("module", [dqn, c51])
def test_cleanrl_baselines_keep_pytorch_s_default_init(module):
    """nn.Conv2d / nn.Linear defaults: weights and biases uniform in +-1/sqrt(fan_in) (std bound/sqrt(3)),
    output layer included; the LayerNorm baseline's he-normal init would break both bounds."""
    torch.manual_seed(0)
    for layer in (m for m in cleanrl_network(module, 4).modules() if isinstance(m, (nn.Conv2d, nn.Linear))):
        bound = 1.0 / math.sqrt(layer.weight[0].numel())
        assert layer.weight.abs().max() <= bound and layer.bias.abs().max() <= bound
        assert abs(layer.weight.std().item() - bound / math.sqrt(3)) < 0.06 * bound
        assert layer.bias.abs().max() > 0


def test_pqn_keeps_its_layernorm_nature_cnn():
    net = pqn.QNetwork(pqn.make_encoder((4, 84, 84), "nature"), 4)
    norms = [m for m in net.modules() if isinstance(m, (nn.LayerNorm, pqn.ChannelLayerNorm))]
    assert len(norms) == 4 and count(net) == 1_686_180 + 2 * (32 + 64 + 64 + 512)
    assert all(torch.count_nonzero(m.bias) == 0 for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Linear)))


def test_each_script_builds_its_reference_s_nature_cnn():
    """The scripts' own calls: the DQN family asks for CleanRL's form, PQN for its LayerNorm form."""
    import ast
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent
    for script, layer_norm in (
        ("pqn_hadamax.py", True),
        ("dqn_hadamax.py", False),
        ("c51_hadamax.py", False),
        ("rainbow_hadamax.py", False),
    ):
        calls = [
            node
            for node in ast.walk(ast.parse((root / script).read_text()))
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "make_encoder"
        ]
        assert calls, script
        for call in calls:
            given = {k.arg: k.value.value for k in call.keywords if k.arg == "nature_layer_norm"}
            assert given.get("nature_layer_norm", True) is layer_norm, script
