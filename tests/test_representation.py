"""The paper's representation metrics: srank against a direct SVD on matrices of known spectrum, dead units."""

import numpy as np
import pytest
import torch

import pqn_hadamax as pqn


def matrix_with_singular_values(sigmas, rows=40, cols=30, seed=0):
    rng = np.random.default_rng(seed)
    u, _ = np.linalg.qr(rng.normal(size=(rows, rows)))
    v, _ = np.linalg.qr(rng.normal(size=(cols, cols)))
    s = np.zeros((rows, cols))
    s[np.arange(len(sigmas)), np.arange(len(sigmas))] = sigmas
    return torch.tensor(u @ s @ v.T)


def srank_by_definition(matrix, delta):
    sigmas = np.linalg.svd(matrix.numpy(), compute_uv=False)
    total = sigmas.sum()
    for k in range(1, len(sigmas) + 1):
        if sigmas[:k].sum() / total >= 1 - delta:
            return k


@pytest.mark.parametrize("rank", [1, 5, 17, 30])
def test_srank_of_exact_low_rank_matrices(rank):
    matrix = matrix_with_singular_values(np.ones(rank))
    assert pqn.srank(matrix) == rank


def test_srank_threshold_on_a_known_spectrum():
    # 9 units of singular value 1 and one of 0.05: the first 9 hold 9 / 9.05 = 99.45% >= 99%.
    matrix = matrix_with_singular_values(np.r_[np.ones(9), 0.05])
    assert pqn.srank(matrix, 0.01) == 9
    assert pqn.srank(matrix, 0.001) == 10
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = matrix_with_singular_values(np.sort(rng.exponential(size=25))[::-1], seed=int(rng.integers(1000)))
        for delta in (0.01, 0.1, 0.3):
            assert pqn.srank(m, delta) == srank_by_definition(m, delta)


class Fixed(torch.nn.Module):
    out_features = 4

    def forward(self, x):
        return x


def test_dead_fraction_counts_units_without_variance():
    obs = torch.randn(64, 4)
    obs[:, 1] = 3.0  # constant: dead
    obs[:, 3] = 1e-3 * torch.randn(64)  # variance 1e-6 < 1e-4: dead
    metrics = pqn.representation_metrics(Fixed(), obs)
    assert metrics["representation/dead_fraction"] == 0.5
    assert metrics["representation/srank_penultimate"] == srank_by_definition(obs.double(), 0.01)


def test_metrics_cover_every_hadamax_block():
    encoder = pqn.make_encoder((4, 84, 84))
    obs = torch.randint(0, 256, (48, 4, 84, 84), dtype=torch.uint8)
    metrics = pqn.representation_metrics(encoder, obs)
    assert set(metrics) == {
        "representation/srank_layer1",
        "representation/srank_layer2",
        "representation/srank_layer3",
        "representation/srank_penultimate",
        "representation/dead_fraction",
    }
    assert all(1 <= metrics[f"representation/srank_layer{i}"] <= 48 for i in (1, 2, 3))
    nature = pqn.representation_metrics(pqn.make_encoder((4, 84, 84), encoder="nature"), obs)
    assert "representation/srank_layer3" in nature
