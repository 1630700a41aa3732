"""rainbow_hadamax.py: each Rainbow component against an independent reference, then whole runs."""

import copy
import math
import re
import shutil
import subprocess
import sys
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import rainbow_hadamax as rb
from conftest import ROOT, cartpole_returns, kill_after_first_checkpoint, read_run, run_script


def chi_square_pvalue(counts, expected) -> float:
    """Pearson's chi-square test of counts against expected counts; the p-value by Wilson and Hilferty's
    cube-root normal approximation (good for the tens of degrees of freedom here, and no scipy needed)."""
    counts, expected = np.asarray(counts, dtype=float), np.asarray(expected, dtype=float)
    expected = expected * counts.sum() / expected.sum()
    stat, dof = ((counts - expected) ** 2 / expected).sum(), counts.size - 1
    z = ((stat / dof) ** (1 / 3) - (1 - 2 / (9 * dof))) / math.sqrt(2 / (9 * dof))
    return 0.5 * math.erfc(z / math.sqrt(2))


def normal_ks_pvalue(samples) -> float:
    """Kolmogorov-Smirnov test of samples against the unit normal, with the asymptotic p-value."""
    x = np.sort(np.asarray(samples, dtype=float).ravel())
    n = x.size
    cdf = 0.5 * (1 + np.vectorize(math.erf)(x / math.sqrt(2)))
    d = max((np.arange(1, n + 1) / n - cdf).max(), (cdf - np.arange(n) / n).max())
    t = math.sqrt(n) * d
    return float(min(1.0, 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * t * t) for k in range(1, 101))))


def test_the_statistical_helpers_accept_right_and_reject_wrong_distributions():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(40))
    assert chi_square_pvalue(rng.multinomial(20000, p), p) > 1e-3
    assert chi_square_pvalue(rng.multinomial(20000, p), p**0.8) < 1e-6
    assert normal_ks_pvalue(rng.normal(size=5000)) > 1e-3
    assert normal_ks_pvalue(rng.normal(size=5000) * 1.1) < 1e-3


# --------------------------------------------------------------------------------------------------
# 1. Noisy nets
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("noise", ["independent", "factorised"])
def test_noisy_linear_mean_path_is_a_plain_linear_layer(noise):
    torch.manual_seed(0)
    fan_in, fan_out = 300, 40
    layer = rb.NoisyLinear(fan_in, fan_out, sigma0=0.5, noise=noise)
    bound = 1 / math.sqrt(fan_in)
    for mu in (layer.weight_mu, layer.bias_mu):  # U(-1/sqrt(in), 1/sqrt(in))
        assert mu.abs().max() <= bound and mu.abs().max() > 0.9 * bound
    assert abs(layer.weight_mu.std().item() - bound / math.sqrt(3)) < 0.02 * bound
    torch.testing.assert_close(layer.weight_sigma, torch.full((fan_out, fan_in), 0.5 * bound))
    # The bias sigma: sigma0 / sqrt(out) in CleanRL's independent noise, sigma0 / sqrt(in) in the factorised one.
    bias_sigma = 0.5 / math.sqrt(fan_out if noise == "independent" else fan_in)
    torch.testing.assert_close(layer.bias_sigma, torch.full((fan_out,), bias_sigma))
    plain = torch.nn.Linear(fan_in, fan_out)
    with torch.no_grad():
        plain.weight.copy_(layer.weight_mu)
        plain.bias.copy_(layer.bias_mu)
    x = torch.randn(16, fan_in)
    layer.eval()  # evaluation turns the noise off
    torch.testing.assert_close(layer(x), plain(x), rtol=0, atol=0)
    layer.reset_noise()
    torch.testing.assert_close(layer(x), plain(x), rtol=0, atol=0)
    layer.train()  # in training mode the noise is on, unless turned off per call
    assert not torch.allclose(layer(x), plain(x))
    torch.testing.assert_close(layer(x, noise=False), plain(x), rtol=0, atol=0)
    # gradients reach the means and the noise scales
    layer(x).sum().backward()
    assert layer.weight_sigma.grad.abs().sum() > 0 and layer.bias_sigma.grad.abs().sum() > 0
    assert layer.bias_mu.grad.abs().sum() > 0


def test_the_default_noise_is_cleanrls():
    assert rb.Args().noise == "independent"
    assert rb.NoisyLinear(8, 4).noise == "independent"
    net = rb.make_network((4,), 2, rb.Args(env_id="CartPole-v1"))
    assert {m.noise for m in net.modules() if isinstance(m, rb.NoisyLinear)} == {"independent"}
    net = rb.make_network((4,), 2, rb.Args(env_id="CartPole-v1", noise="factorised"))
    assert {m.noise for m in net.modules() if isinstance(m, rb.NoisyLinear)} == {"factorised"}


def draw_noise(layer, draws, x):
    """(weight noise (draws, out, in), bias noise (draws, out), outputs (draws, out)) over draws reset_noise calls."""
    weight_noise, bias_noise, outputs = [], [], []
    for _ in range(draws):
        layer.reset_noise()
        weight, bias = layer.noisy_weight()
        weight_noise.append((weight - layer.weight_mu) / layer.weight_sigma)
        bias_noise.append((bias - layer.bias_mu) / layer.bias_sigma)
        outputs.append(layer(x[None])[0])
    return (torch.stack(weight_noise), torch.stack(bias_noise).double().numpy(), torch.stack(outputs).double().numpy())


def noise_draws(noise: str, fan_in: int, fan_out: int, draws: int):
    """A seeded NoisyLinear with larger, unequal noise scales (so the output statistics are informative), an
    input x, and draw_noise's (weight noise, bias noise, outputs) over `draws` reset_noise calls."""
    torch.manual_seed(1)
    layer = rb.NoisyLinear(fan_in, fan_out, sigma0=0.5, noise=noise)
    with torch.no_grad():
        layer.weight_sigma.uniform_(0.05, 0.3)
        layer.bias_sigma.uniform_(0.05, 0.3)
    layer.requires_grad_(False)
    x = torch.randn(fan_in)
    return layer, x, *draw_noise(layer, draws, x)


def test_independent_noise_draws_a_unit_normal_per_weight_and_bias():
    """CleanRL's NoisyLinear: weight_epsilon (out, in) and bias_epsilon (out,) are fresh unit normals, one per entry."""
    fan_in, fan_out, draws = 24, 16, 4000
    layer, x, weight_noise, bias_noise, outputs = noise_draws("independent", fan_in, fan_out, draws)
    # Every draw is a full-rank matrix (a factorised draw has rank 1).
    assert all(torch.linalg.matrix_rank(w).item() == min(fan_out, fan_in) for w in weight_noise[:100])
    weight_noise = weight_noise.double().numpy()
    # Each entry is a unit normal (a factorised entry f(e_i) f(e_j) is not) ...
    assert normal_ks_pvalue(weight_noise[:, :4, :4]) > 1e-3 and normal_ks_pvalue(bias_noise) > 1e-3
    # ... independent of every other entry: neither the entries nor their squares correlate (in a factorised
    # draw the squares of entries that share a row or column do, with correlation ~0.39, and so do they with
    # the bias noise of their row). Two rows, two columns and the bias: same-row, same-column and other pairs.
    entries = np.concatenate(
        [weight_noise[:, :2, :].reshape(draws, -1), weight_noise[:, 2:, :2].reshape(draws, -1), bias_noise], axis=1
    )
    for values in (entries, entries**2):
        corr = np.corrcoef(values.T)
        off_diagonal = corr[~np.eye(len(corr), dtype=bool)]
        assert np.abs(off_diagonal).max() < 5 / math.sqrt(draws)
    # Successive draws are independent too.
    lag = np.corrcoef(weight_noise[1:, 0, 0], weight_noise[:-1, 0, 0])[0, 1]
    assert abs(lag) < 5 / math.sqrt(draws)
    # Outputs: mean = the mean path; Var y_i = sum_j sigma_ij^2 x_j^2 + sigma_b_i^2.
    mean_path = layer(x[None], noise=False)[0].double().numpy()
    expected_var = (layer.weight_sigma.double().numpy() ** 2 * x.double().numpy() ** 2).sum(
        1
    ) + layer.bias_sigma.double().numpy() ** 2
    assert np.all(np.abs(outputs.mean(0) - mean_path) < 5 * np.sqrt(expected_var / draws))
    np.testing.assert_allclose(outputs.var(0), expected_var, rtol=0.2)
    assert abs(np.mean(outputs.var(0) / expected_var) - 1) < 0.05


def test_factorised_noise_has_rank_one_and_the_papers_statistics():
    fan_in, fan_out, draws = 64, 48, 3000
    layer, x, weight_noise, bias_noise, outputs = noise_draws("factorised", fan_in, fan_out, draws)
    eps_in = []
    for w, b in zip(weight_noise, torch.tensor(bias_noise, dtype=torch.float32)):
        # W noise = f(eps_out) f(eps_in)^T, b noise = f(eps_out): rank 1, with the bias noise as its column factor
        assert torch.linalg.matrix_rank(w).item() == 1
        row = int(b.abs().argmax())
        f_in = w[row] / b[row]
        torch.testing.assert_close(w, torch.outer(b, f_in), rtol=1e-4, atol=1e-4)
        eps_in.append(f_in)
    eps_in, eps_out = torch.stack(eps_in).double().numpy(), bias_noise
    # f(e) = sign(e) sqrt(|e|) of a unit normal e: sign(f) f^2 is a unit normal again.
    for eps in (eps_in, eps_out):
        assert normal_ks_pvalue(np.sign(eps) * eps**2) > 1e-3
    # E f = 0, E f^2 = E|e| = sqrt(2/pi); a weight entry f_i f_j has variance 2/pi.
    weight_noise = weight_noise[:, :4, :4].reshape(draws, -1).double().numpy()
    assert abs(weight_noise.mean()) < 0.02 and abs(weight_noise.var() - 2 / np.pi) < 0.03
    assert abs(bias_noise.mean()) < 0.02 and abs(bias_noise.var() - np.sqrt(2 / np.pi)) < 0.03
    # Outputs: mean = the mean path; Var y_i = sqrt(2/pi) (sqrt(2/pi) sum_j sigma_ij^2 x_j^2 + sigma_b_i^2).
    mean_path = layer(x[None], noise=False)[0].double().numpy()
    c = np.sqrt(2 / np.pi)
    expected_var = c * (
        c * (layer.weight_sigma.double().numpy() ** 2 * x.double().numpy() ** 2).sum(1)
        + layer.bias_sigma.double().numpy() ** 2
    )
    stderr = np.sqrt(expected_var / draws)
    assert np.all(np.abs(outputs.mean(0) - mean_path) < 5 * stderr)
    np.testing.assert_allclose(outputs.var(0), expected_var, rtol=0.25)
    assert abs(np.mean(outputs.var(0) / expected_var) - 1) < 0.05


def test_acting_uses_noise_for_training_rows_and_mean_weights_for_eval_rows():
    torch.manual_seed(2)
    net = rb.RainbowNetwork(rb.MLPEncoder(4), num_actions=3, n_atoms=11, v_min=-5, v_max=5)
    x = torch.randn(6, 4)
    with torch.no_grad():
        q = net.act(x, 4)
        torch.testing.assert_close(q[:4], net.q_values(x[:4], noise=True))
        torch.testing.assert_close(q[4:], net.q_values(x[4:], noise=False))
        net.eval()
        torch.testing.assert_close(net.q_values(x), net.q_values(x, noise=False))
        before = net.q_values(x, noise=True)
        layers = [m for m in net.modules() if isinstance(m, rb.NoisyLinear)]
        noise_before = [m.weight_epsilon.clone() for m in layers]
        net.reset_noise()
        assert not torch.allclose(before, net.q_values(x, noise=True))
    # reset_noise draws new noise in all four noisy layers (both streams' hidden and output layers)
    assert len(layers) == 4 and all(not torch.equal(m.weight_epsilon, old) for m, old in zip(layers, noise_before))


@pytest.mark.parametrize("noise", ["independent", "factorised"])
def test_the_loops_noise_draw_gives_each_network_its_own_stream(noise):
    """rb.reset_noise, the loop's draw before every gradient step, draws the target network's noise on a worker
    thread from a generator of its own while the online network draws from torch's global one. The reference:
    the same two draws one after the other on one thread, which must give the same noise bit for bit."""
    torch.manual_seed(3)
    args = rb.Args(env_id="CartPole-v1", noise=noise)
    online, target = rb.make_network((4,), 2, args), rb.make_network((4,), 2, args)

    def epsilons(net):
        return [buffer.clone() for name, buffer in net.named_buffers() if name.endswith("epsilon")]

    worker = ThreadPoolExecutor(1)
    target_rng, serial_target_rng = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    drawn = []
    for step in range(3):  # the streams go on from step to step, as in a run
        torch.manual_seed(10 + step)
        rb.reset_noise(online, target, target_rng, worker)
        threaded = epsilons(online) + epsilons(target)
        torch.manual_seed(10 + step)
        online.reset_noise()
        target.reset_noise(serial_target_rng)
        serial = epsilons(online) + epsilons(target)
        assert len(threaded) == 16  # weight and bias noise of the 4 noisy layers of each network
        assert all(torch.equal(a, b) for a, b in zip(threaded, serial))
        drawn.append(threaded)
    # each network's noise is its own (two streams), and each step's is new
    assert not any(torch.equal(a, b) for a, b in zip(drawn[0][:8], drawn[0][8:]))
    assert not any(torch.equal(a, b) for a, b in zip(drawn[1][8:], drawn[2][8:]))


def test_the_noise_benchmark_runs_and_writes_its_table(tmp_path):
    """benchmarks/rainbow_noise.py, which measured reset_noise's gain, still runs (one turn, the Nature CNN)."""
    out = tmp_path / "noise.md"
    subprocess.run(
        [
            sys.executable,
            ROOT / "benchmarks" / "rainbow_noise.py",
            "--encoders",
            "nature",
            "--repeats",
            "1",
            "--out",
            out,
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    rows = [line for line in out.read_text().splitlines() if line.startswith("| nature |")]
    assert len(rows) == 6  # the draw, a gradient step and a cycle, under each spin count
    assert "(300000)" in rows[0] and "(10000)" in rows[1]  # each process ran under its own GOMP_SPINCOUNT
    assert all(re.search(r"\*\*\d+\.\d+x\*\*", row) for row in rows)


def test_the_learner_benchmark_runs_against_an_earlier_revision_and_writes_its_table(tmp_path):
    """benchmarks/rainbow_learner.py, which measures the shared noisy-weight build against the script before it
    and Rainbow's learner against DQN's (two cycles each, the Nature CNN)."""
    out = tmp_path / "learner.md"
    cmd = [sys.executable, ROOT / "benchmarks" / "rainbow_learner.py", "--steps", "2", "--compare-with", "HEAD"]
    subprocess.run([*cmd, "--out", out], check=True, capture_output=True, text=True, timeout=600, cwd=ROOT)
    text = out.read_text()
    header = next(line for line in text.splitlines() if line.startswith("| section |"))
    assert header.count("ms | share") == 3 and "Rainbow at HEAD ms" in header and "DQN ms" in header
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    for section in ("noise draw", "target pass (next obs)", "online q-values (next obs)", "backward", "Adam step"):
        assert re.search(r"\| \d+\.\d \| \d+% \|", rows[section]), section
    assert re.search(r"Rainbow's learner against its own at HEAD: \d+\.\d\dx faster", text)


def test_acting_reuses_the_noisy_weights_until_mu_sigma_or_the_noise_change():
    """The acting pass (no_grad, as the loop acts; inference mode, as the evaluation plays) keeps its noisy weights
    between env steps. The reference is the same pass of a copy of the network, which builds them afresh: they
    must agree bit for bit after every way the main loop (or a resume) changes mu, sigma or the noise, and the
    kept weights must be reused when nothing changed."""
    torch.manual_seed(4)
    make = lambda: rb.RainbowNetwork(rb.MLPEncoder(4), num_actions=3, n_atoms=11, v_min=-5, v_max=5)
    net, target = make(), make()
    optimizer = rb.make_optimizer(net, 1e-2)  # the script's fused Adam, with its version hook
    layers = [m for m in net.modules() if isinstance(m, rb.NoisyLinear)]
    x = torch.randn(5, 4)

    def acting(network, x=x):
        with torch.no_grad():
            kept = network.act(x, 3)
        with torch.inference_mode():
            evaluated = network.act(x, 3)
        fresh = copy.deepcopy(network).act(x, 3)  # new tensors: their noisy weights built afresh
        assert torch.equal(kept, fresh) and torch.equal(evaluated, fresh)
        return kept

    def gradient_step():
        optimizer.zero_grad()
        net(torch.randn(8, 4))[:, 0, 0].sum().backward()
        optimizer.step()

    @torch.no_grad()
    def target_update():  # the main loop's hard copy, and the same noise, so that the target acts as net does
        for t, p in zip(target.parameters(), net.parameters()):
            t.copy_(p)
        for t, m in zip([m for m in target.modules() if isinstance(m, rb.NoisyLinear)], layers):
            t.weight_epsilon.copy_(m.weight_epsilon)
            t.bias_epsilon.copy_(m.bias_epsilon)

    q = acting(net)
    kept = [m.acting_weights for m in layers]
    assert torch.equal(acting(net), q) and all(m.acting_weights is w for m, w in zip(layers, kept))  # reused
    for name, change in [
        ("a gradient step", gradient_step),
        ("a noise reset", net.reset_noise),
        ("a load", lambda: net.load_state_dict(make().state_dict())),
        ("one layer's noise", layers[-1].reset_noise),
    ]:
        change()
        new_q = acting(net)
        assert not torch.equal(new_q, q), name  # the change reached the acting pass
        q = new_q
    assert not torch.equal(acting(target), q)  # the target keeps weights of its own ...
    target_update()
    assert torch.equal(acting(target), q)  # ... until the in-place copy
    layer, h = layers[0].double(), torch.randn(2, layers[0].in_features, dtype=torch.float64)
    with torch.inference_mode():  # a conversion gives the tensors new storage
        kept = layer(h, noise=True)
    assert kept.dtype == torch.float64 and torch.equal(kept, noisy_linear_by_hand(layer, h, True))


def test_a_gradient_step_builds_the_online_noisy_weights_once_with_the_sum_s_gradients():
    """The loop's gradient step: the online q-values of the next observations (no_grad), then the training pass.
    Both use one build of each layer's noisy weights (NoisySum), and the losses, the gradients of mu and sigma
    and the Adam step equal bit for bit those of the reference, which builds mu + sigma * eps in each pass and
    leaves the gradients to autograd."""
    torch.manual_seed(2)
    net = rb.RainbowNetwork(rb.MLPEncoder(4), num_actions=3, n_atoms=11, v_min=-5, v_max=5)
    reference = copy.deepcopy(net)
    for layer in [m for m in reference.modules() if isinstance(m, rb.NoisyLinear)]:
        layer.forward = (lambda m: lambda x, noise=None: F.linear(x, *m.noisy_weight()))(layer)
    layers = [m for m in net.modules() if isinstance(m, rb.NoisyLinear)]
    builds = []
    for layer in layers:
        layer.noisy_weight = (lambda f: lambda: builds.append(1) or f())(layer.noisy_weight)
    optimizers = [rb.make_optimizer(n, 1e-2) for n in (net, reference)]
    obs, next_obs, actions = torch.randn(8, 4), torch.randn(8, 4), torch.randint(0, 3, (8,))
    for step in range(3):
        losses = []
        for network, optimizer in zip((net, reference), optimizers):
            torch.manual_seed(step)
            network.reset_noise()
            with torch.no_grad():
                next_q = network.q_values(next_obs)
            log_probs = network(obs)[torch.arange(8), actions]
            loss = -(log_probs * F.softmax(next_q[:, :1].expand(-1, 11), 1)).sum(1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append((loss.detach(), [p.grad.clone() for p in network.parameters()]))
        (loss, grads), (ref_loss, ref_grads) = losses
        assert torch.equal(loss, ref_loss) and all(torch.equal(g, r) for g, r in zip(grads, ref_grads)), step
        assert all(torch.equal(p, r) for p, r in zip(net.parameters(), reference.parameters())), step
        assert len(builds) == (step + 1) * len(layers)  # one build a layer a step, for both online passes


# --------------------------------------------------------------------------------------------------
# 2. Dueling streams over the atoms: CleanRL's network with --encoder nature, the torso swapped otherwise
# --------------------------------------------------------------------------------------------------
def noisy_linear_by_hand(layer, x, noise):
    """y = x (mu_W + sigma_W eps_W)^T + mu_b + sigma_b eps_b with the layer's current noise, or the mean weights."""
    weight, bias = layer.weight_mu, layer.bias_mu
    if noise:
        weight, bias = weight + layer.weight_sigma * layer.weight_epsilon, bias + layer.bias_sigma * layer.bias_epsilon
    return x @ weight.T + bias


def stream_hidden_by_hand(stream, features, noise, layer_norm, activation):
    h = noisy_linear_by_hand(stream.hidden, features, noise)
    if layer_norm:
        h = (h - h.mean(1, keepdim=True)) / torch.sqrt(h.var(1, unbiased=False, keepdim=True) + 1e-6)
        h = h * stream.norm.weight + stream.norm.bias
    return {"relu": torch.relu, "gelu": lambda v: F.gelu(v, approximate="tanh")}[activation](h)


def dueling_by_hand(net, features, actions, atoms, noise, layer_norm, activation):
    """The log-probabilities from torso features: per stream NoisyLinear, [LayerNorm eps 1e-6], activation,
    NoisyLinear; logits V + A - mean_a A per atom; log-softmax over the atoms."""
    value, advantage = (
        noisy_linear_by_hand(s.out, stream_hidden_by_hand(s, features, noise, layer_norm, activation), noise)
        for s in (net.value, net.advantage)
    )
    value, advantage = value.view(-1, 1, atoms), advantage.view(-1, actions, atoms)
    return torch.log_softmax(value + advantage - advantage.mean(1, keepdim=True), 2)


def shapes(module):
    return Counter(tuple(p.shape) for p in module.parameters())


def stream_shapes(features, hidden, out, layer_norm):
    return Counter({(hidden, features): 2, (hidden,): 2 + 2 * layer_norm, (out, hidden): 2, (out,): 2})


def test_dueling_combination_and_distribution():
    torch.manual_seed(3)
    actions, atoms = 5, 51
    net = rb.RainbowNetwork(rb.MLPEncoder(8), num_actions=actions, n_atoms=atoms, v_min=-10, v_max=10)
    x = torch.randn(7, 8)
    with torch.no_grad():
        features = net.torso(x)
        v = net.value(features).view(7, 1, atoms)
        a = net.advantage(features).view(7, actions, atoms)
        expected = v + a - a.mean(1, keepdim=True)
        torch.testing.assert_close(net.head(features), expected)
        log_probs = net(x)
        torch.testing.assert_close(log_probs, torch.log_softmax(expected, 2))
        torch.testing.assert_close(
            log_probs, dueling_by_hand(net, features, actions, atoms, True, True, "gelu"), rtol=1e-4, atol=1e-5
        )
        torch.testing.assert_close(log_probs.exp().sum(2), torch.ones(7, actions))
        support = torch.linspace(-10, 10, atoms)
        torch.testing.assert_close(net.q_values(x), (log_probs.exp() * support).sum(2))
        # The advantage is identified only up to a per-atom shift shared by all actions: adding one changes nothing.
        shift = torch.randn(atoms)
        net.advantage.out.bias_mu += shift.repeat(actions)
        torch.testing.assert_close(net(x), log_probs, rtol=1e-5, atol=1e-5)
    assert net.value.out.out_features == atoms and net.advantage.out.out_features == actions * atoms


def test_the_nature_network_is_cleanrls_noisy_dueling_distributional_network():
    """CleanRL's rainbow_atari.py: 6,868,842 parameters for 6 actions and 51 atoms, PyTorch's default conv init,
    and a forward pass equal to one written from its description with plain F.conv2d and matrix products."""
    torch.manual_seed(4)
    actions, atoms = 6, 51
    net = rb.make_network((4, 84, 84), actions, rb.Args(encoder="nature"))
    assert sum(p.numel() for p in net.parameters()) == 6_868_842
    convs = Counter({(32, 4, 8, 8): 1, (32,): 1, (64, 32, 4, 4): 1, (64,): 2, (64, 64, 3, 3): 1})
    assert shapes(net) == convs + stream_shapes(3136, 512, atoms, False) + stream_shapes(
        3136, 512, actions * atoms, False
    )
    assert not any(isinstance(m, (torch.nn.LayerNorm, rb.ChannelLayerNorm)) for m in net.modules())
    conv_layers = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    for conv in conv_layers:  # PyTorch's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases
        bound = 1 / math.sqrt(conv.weight[0].numel())
        assert conv.weight.abs().max() <= bound and conv.bias.abs().max() <= bound
        assert abs(conv.weight.std().item() * math.sqrt(3) / bound - 1) < 0.05
    obs = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    net.reset_noise()
    with torch.no_grad():
        h = obs.float() / 255.0
        for conv, stride in zip(conv_layers, (4, 2, 1)):
            h = torch.relu(F.conv2d(h, conv.weight, conv.bias, stride=stride))
        features = h.reshape(3, -1)
        assert features.shape == (3, 3136)
        noisy, mean = (dueling_by_hand(net, features, actions, atoms, noise, False, "relu") for noise in (True, False))
        assert (noisy - mean).abs().max() > 1e-3  # the noise matters
        close = dict(rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(net(obs), noisy, **close)  # training mode: the noise is on
        torch.testing.assert_close(net(obs, noise=False), mean, **close)
        support = torch.linspace(-10, 10, atoms)
        torch.testing.assert_close(net.act(obs, 2), torch.cat([noisy[:2], mean[2:]]).exp() @ support, **close)
        net.eval()
        torch.testing.assert_close(net(obs), mean, **close)


@pytest.mark.parametrize("activation", ["gelu", "relu"])
def test_the_hadamax_variant_swaps_only_the_torso(activation):
    """The Hadamax blocks (7744 features) replace the convs; each stream is NoisyLinear(7744, 512), LayerNorm,
    GELU (or --activation relu), NoisyLinear. Hadamax's own deterministic 512 layer is not built."""
    torch.manual_seed(5)
    actions, atoms = 6, 51
    net = rb.make_network((4, 84, 84), actions, rb.Args(activation=activation))
    blocks = rb.Hadamax((4, 84, 84)).blocks
    assert shapes(net.torso) == shapes(blocks)  # the blocks alone: 156,608 parameters
    streams = stream_shapes(7744, 512, atoms, True) + stream_shapes(7744, 512, actions * atoms, True)
    assert shapes(net) == shapes(blocks) + streams
    assert sum(p.numel() for p in net.parameters()) == 16_386_698
    obs = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        features = net.torso.blocks(obs.float() / 255.0)
        assert features.shape == (2, 7744)
        torch.testing.assert_close(net.torso(obs), features)
        for noise in (True, False):
            torch.testing.assert_close(
                net(obs, noise=noise),
                dueling_by_hand(net, features, actions, atoms, noise, True, activation),
                rtol=1e-4,
                atol=1e-5,
            )


def test_impala_and_mlp_variants_put_the_streams_on_the_torso():
    torch.manual_seed(6)
    # Impala: its residual stages (576 features at 84x84), then streams as wide as its 256 layer, with its ReLU.
    net = rb.make_network((4, 84, 84), 4, rb.Args(encoder="impala", n_atoms=11))
    assert net.torso.out_features == 576 and net.value.hidden.out_features == 256
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in net.modules())
    obs = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        features = net.torso._torso(obs.float() / 255.0)
        torch.testing.assert_close(
            net(obs), dueling_by_hand(net, features, 4, 11, True, False, "relu"), rtol=1e-4, atol=1e-5
        )
    # Vector observations: the whole MLP is the torso (256), then streams with LayerNorm and the MLP's activation.
    for encoder, activation in (("hadamax", "gelu"), ("nature", "relu")):
        net = rb.make_network((4,), 2, rb.Args(env_id="CartPole-v1", encoder=encoder, n_atoms=11))
        assert isinstance(net.torso, rb.MLPEncoder) and net.value.hidden.in_features == 256
        obs = torch.randn(5, 4)
        with torch.no_grad():
            torch.testing.assert_close(
                net(obs), dueling_by_hand(net, net.torso(obs), 2, 11, True, True, activation), rtol=1e-4, atol=1e-5
            )


@pytest.mark.parametrize("encoder", ["nature", "hadamax"])
def test_representation_metrics_cover_the_torso_and_both_streams(encoder):
    torch.manual_seed(7)
    net = rb.make_network((4, 84, 84), 6, rb.Args(encoder=encoder))
    obs = torch.randint(0, 256, (40, 4, 84, 84), dtype=torch.uint8)
    metrics = net.representation(obs)
    assert set(metrics) == {
        "representation/srank_layer1",
        "representation/srank_layer2",
        "representation/srank_layer3",
        "representation/srank_penultimate",
        "representation/dead_fraction",
    }
    with torch.no_grad():  # the penultimate features: both streams' hidden layers (mean weights), 2 x 512 units
        features = net.torso(obs)
        activation = "gelu" if encoder == "hadamax" else "relu"
        hidden = torch.cat(
            [
                stream_hidden_by_hand(s, features, False, encoder == "hadamax", activation)
                for s in (net.value, net.advantage)
            ],
            1,
        )
    assert hidden.shape == (40, 1024)
    assert metrics["representation/srank_penultimate"] == rb.srank(hidden)
    assert metrics["representation/dead_fraction"] == pytest.approx((hidden.var(0) < 1e-4).float().mean().item())
    assert all(1 <= metrics[f"representation/srank_layer{i}"] <= 40 for i in (1, 2, 3))


# --------------------------------------------------------------------------------------------------
# 3. The distributional double-Q target
# --------------------------------------------------------------------------------------------------
def brute_force_target(next_q_online, next_probs_target, rewards, discounts, v_min, v_max):
    """Bellemare et al. (2017), Algorithm 1, one sample and one atom at a time, in float64."""
    B, _, atoms = next_probs_target.shape
    z = np.linspace(v_min, v_max, atoms)
    dz = (v_max - v_min) / (atoms - 1)
    out = np.zeros((B, atoms))
    for i in range(B):
        best = int(np.argmax(next_q_online[i]))
        for j in range(atoms):
            tz = min(max(rewards[i] + discounts[i] * z[j], v_min), v_max)
            b = (tz - v_min) / dz
            b = round(b) if abs(b - round(b)) < 1e-9 else b  # lands on an atom
            lo, hi = math.floor(b), math.ceil(b)
            p = next_probs_target[i, best, j]
            if lo == hi:
                out[i, lo] += p
            else:
                out[i, lo] += p * (hi - b)
                out[i, hi] += p * (b - lo)
    return out


@pytest.mark.parametrize("v_min, v_max, atoms", [(-10.0, 10.0, 51), (0.0, 100.0, 51), (-1.0, 2.0, 7)])
def test_double_q_target_matches_brute_force(v_min, v_max, atoms):
    rng = np.random.default_rng(4)
    B, A = 96, 4
    dz = (v_max - v_min) / (atoms - 1)
    rewards = rng.normal(0, (v_max - v_min) / 4, B)
    discounts = np.full(B, 0.99**3)
    rewards[:12], discounts[:12] = 0.0, 1.0  # every atom lands exactly on the support
    rewards[12:24], discounts[12:24] = dz * rng.integers(-3, 4, 12), 1.0  # exact, shifted, edge atoms clipped
    rewards[24:32] = v_max + (v_max - v_min) * (1 + rng.random(8))  # every atom clipped at v_max
    rewards[32:40] = v_min - (v_max - v_min) * (1 + rng.random(8))  # every atom clipped at v_min
    discounts[40:52] = 0.0  # terminal: all mass at r
    rewards[44:48] = v_min + dz * rng.integers(0, atoms, 4)  # terminal and exactly on an atom
    next_q_online = rng.normal(size=(B, A))
    next_probs = rng.dirichlet(np.ones(atoms), size=(B, A))
    got = rb.double_q_target(
        *(torch.tensor(a, dtype=torch.float64) for a in (next_q_online, next_probs, rewards, discounts)), v_min, v_max
    ).numpy()
    expected = brute_force_target(next_q_online, next_probs, rewards, discounts, v_min, v_max)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-12)  # mass is conserved
    assert np.allclose(got[24:32, -1], 1.0) and np.allclose(got[32:40, 0], 1.0)
    # float32, as in training
    got32 = rb.double_q_target(
        *(torch.tensor(a, dtype=torch.float32) for a in (next_q_online, next_probs, rewards, discounts)), v_min, v_max
    ).numpy()
    np.testing.assert_allclose(got32, expected, atol=2e-5)


def test_double_q_selects_with_the_online_network_and_evaluates_with_the_target():
    atoms = 11
    next_probs = torch.zeros(1, 2, atoms, dtype=torch.float64)
    next_probs[0, 0, 0] = 1.0  # target network: action 0 returns v_min, action 1 returns v_max
    next_probs[0, 1, -1] = 1.0
    online_prefers_0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    target = rb.double_q_target(
        online_prefers_0, next_probs, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64), -5.0, 5.0
    )
    assert target[0, 0] == 1.0  # the online argmax (action 0), not the target argmax (action 1)


# --------------------------------------------------------------------------------------------------
# 4. n-step returns, 5. prioritized replay: the replay memory
# --------------------------------------------------------------------------------------------------
def make_memory(num_envs, ring, n_step=3, gamma=0.9, stack=1, frame_shape=(4,), dtype=np.float32, alpha=0.5, seed=0):
    return rb.PrioritizedReplay(num_envs, num_envs * ring, frame_shape, dtype, stack, n_step, gamma, alpha, 1e-6, seed)


def sampleable(memory):
    """(envs, slots) of every transition the sum tree can draw."""
    leaves = memory.tree.get(np.arange(memory.tree.size))
    return np.divmod(np.flatnonzero(leaves > 0), memory.ring)


def simulate(num_envs, steps, rng, reset_on_termination, log):
    """Random episodes of random lengths (1 to ~25 steps), ending by termination or truncation; observations
    name their transition (env, global step). With reset_on_termination False a termination is a life
    loss: play goes on, so the next observation is the real one (ale-py); otherwise every end resets."""
    log.extend(
        [] for _ in range(num_envs)
    )  # per env: (obs, action, reward, terminated, truncated, real_next_obs, reset)
    obs = np.zeros((num_envs, 4), dtype=np.float32)
    obs[:, 0] = np.arange(num_envs)
    for t in range(steps):
        actions = rng.integers(0, 5, num_envs)
        rewards = rng.normal(size=num_envs).astype(np.float32)
        ends = rng.random(num_envs) < rng.choice([0.04, 0.15, 0.5], num_envs)
        truncated = ends & (rng.random(num_envs) < 0.4)
        terminated = ends & ~truncated
        reset = truncated | (terminated if reset_on_termination else terminated & (rng.random(num_envs) < 0.3))
        nxt = np.zeros((num_envs, 4), dtype=np.float32)
        nxt[:, 0], nxt[:, 1] = np.arange(num_envs), t + 1
        final = nxt.copy()
        final[:, 2] = -1  # the real last observation of a reset env is not the next one
        final[~reset] = nxt[~reset]
        real_next = np.where(reset[:, None], final, nxt)
        for e in range(num_envs):
            log[e].append(
                (obs[e].copy(), actions[e], rewards[e], terminated[e], truncated[e], real_next[e].copy(), reset[e])
            )
        yield obs, actions, rewards, terminated, truncated, final, reset
        obs = nxt


def reference_n_step(steps, t, n, gamma):
    """Brute force: (return, discount, bootstrap observation) of transition t of one env's log, or None
    while its window is incomplete."""
    ret = 0.0
    for k in range(n):
        if t + k >= len(steps):
            return None
        _, _, reward, terminated, truncated, real_next, _ = steps[t + k]
        ret += gamma**k * reward
        if terminated:
            return ret, 0.0, None
        if truncated:
            return ret, gamma ** (k + 1), real_next
    if t + n >= len(steps):  # o_{t+n} is not written yet
        return None
    return ret, gamma**n, steps[t + n - 1][5]


@pytest.mark.parametrize("reset_on_termination", [True, False])
@pytest.mark.parametrize("n_step", [1, 3, 5])
def test_n_step_returns_match_brute_force_over_random_episodes(n_step, reset_on_termination):
    rng = np.random.default_rng(n_step)
    num_envs, ring, steps, gamma = 5, 57, 400, 0.9
    memory = make_memory(num_envs, ring, n_step=n_step, gamma=gamma)
    log = []
    for k, step in enumerate(simulate(num_envs, steps, rng, reset_on_termination, log)):
        memory.add(*step)
        if k % 37 == 36 or k == steps - 1:  # check at many points, before and after the ring wraps
            check_memory_against_log(memory, log, n_step, gamma, ring)
    # the episodes' last n-1 transitions are in (CleanRL's Rainbow drops them)
    envs, slots = sampleable(memory)
    discounts = memory.discounts[envs, slots]
    assert (discounts == 0).any()
    assert n_step == 1 or ((discounts > 0) & (discounts > gamma**n_step * 1.001)).any()  # truncated, shorter windows


def check_memory_against_log(memory, log, n_step, gamma, ring):
    envs, slots = sampleable(memory)
    obs = memory.stacks(envs, slots)
    got = {}
    for i, (e, step) in enumerate(zip(envs, obs[:, 1].astype(int))):
        assert obs[i, 0] == e
        got[(int(e), int(step))] = i
    next_obs = memory.stacks(envs, (slots + memory.horizon[envs, slots]) % ring)
    expected = set()
    for e, steps in enumerate(log):
        # Slots written in order: one per transition, one more for each reset (the real last observation).
        entries = []
        for t, s in enumerate(steps):
            entries.append(t)
            if s[6]:
                entries.append(None)
        for t in entries[-ring:]:  # still in the ring (with stack 1 nothing else is lost)
            if t is not None and reference_n_step(steps, t, n_step, gamma) is not None:
                expected.add((e, t))
    assert set(got) == expected
    for (e, t), i in got.items():
        ret, discount, boot = reference_n_step(log[e], t, n_step, gamma)
        assert memory.actions[envs[i], slots[i]] == log[e][t][1]
        assert memory.returns[envs[i], slots[i]] == pytest.approx(ret, abs=1e-5)
        assert memory.discounts[envs[i], slots[i]] == pytest.approx(discount, abs=1e-7)
        if discount > 0:
            np.testing.assert_array_equal(next_obs[i], boot)


def test_sum_tree_matches_brute_force_sums_and_minima():
    rng = np.random.default_rng(5)
    for size in (1, 2, 3, 100, 1000):
        tree = rb.SumTree(size)
        values = np.zeros(size)
        for _ in range(30):
            idx = rng.integers(0, size, rng.integers(1, 40))
            new = np.where(rng.random(idx.size) < 0.2, 0.0, rng.random(idx.size))
            tree.update(idx, new)
            for i, v in zip(idx, new):  # duplicates: the last value wins
                values[i] = v
            assert tree.total() == pytest.approx(values.sum(), rel=1e-12, abs=1e-12)
            positive = values[values > 0]
            assert tree.min_positive() == (positive.min() if positive.size else np.inf)
            np.testing.assert_array_equal(tree.get(np.arange(size)), values)


@pytest.mark.parametrize("size", [37, 256])
def test_sum_tree_sampling_frequencies_match_priorities(size):
    rng = np.random.default_rng(6)
    priorities = rng.uniform(0.05, 1.0, size) ** 2
    priorities[rng.random(size) < 0.25] = 0.0  # empty slots are never drawn
    priorities[0] = priorities[-1] = 0.0
    tree = rb.SumTree(size)
    tree.update(np.arange(size), priorities)
    batches, batch_size = 6000, 32
    counts = np.zeros(size)
    for _ in range(batches):
        np.add.at(counts, tree.stratified(batch_size, rng), 1)
    assert counts[priorities == 0].sum() == 0
    positive = priorities > 0
    expected = batches * batch_size * priorities[positive] / priorities.sum()
    assert chi_square_pvalue(counts[positive], expected) > 1e-3
    large = expected > 1000
    np.testing.assert_allclose(counts[positive][large] / expected[large], 1.0, atol=0.12)


def test_descent_never_lands_on_an_empty_leaf():
    tree = rb.SumTree(8)
    tree.update(np.arange(8), [0.1, 0, 0, 0.3, 0, 0, 0, 1e-9])
    mass = np.concatenate([np.linspace(0, tree.total(), 1001), [tree.total() * (1 + 1e-12), 0.1, 0.4, 0.4 + 1e-9]])
    found = tree.find(mass)
    assert set(found) <= {0, 3, 7}
    assert found[0] == 0 and found[-4] == 7


def fill_memory(num_envs=2, ring=50, steps=60, seed=7, alpha=0.5):
    memory = make_memory(num_envs, ring, alpha=alpha, seed=seed)
    for step in simulate(num_envs, steps, np.random.default_rng(seed), True, []):
        memory.add(*step)
    return memory


def test_new_transitions_enter_at_the_maximum_priority_and_updates_take_effect():
    memory = fill_memory()
    envs, slots = sampleable(memory)
    indices = envs * memory.ring + slots
    assert np.all(memory.tree.get(indices) == 1.0)  # the initial maximum priority
    # Per-sample losses become priorities (|loss| + eps)^alpha, and the largest becomes the new transitions' one.
    losses = np.linspace(0.0, 3.0, indices.size)
    memory.update_priorities(indices, torch.tensor(losses, dtype=torch.float32))
    memory.flush()
    np.testing.assert_allclose(memory.tree.get(indices), (losses + 1e-6) ** 0.5, rtol=1e-6)
    assert memory.max_priority == pytest.approx(3.0 + 1e-6)
    # Sampling now follows the new priorities: the top-loss transition is drawn far more often than a low one.
    counts = np.zeros(memory.tree.size)
    for _ in range(3000):
        np.add.at(counts, memory.sample(8, 0.4)["indices"], 1)
    expected = 3000 * 8 * memory.tree.get(np.arange(memory.tree.size)) / memory.tree.total()
    positive = expected > 0
    assert counts[~positive].sum() == 0
    assert chi_square_pvalue(counts[positive], expected[positive]) > 1e-3
    # New transitions enter at the new maximum.
    before = set(np.flatnonzero(memory.tree.get(np.arange(memory.tree.size))))
    rng = np.random.default_rng(8)
    for step in simulate(2, 5, rng, True, []):
        memory.add(*step)
    new = np.array(sorted(set(np.flatnonzero(memory.tree.get(np.arange(memory.tree.size)))) - before))
    assert new.size and np.allclose(memory.tree.get(new), (3.0 + 1e-6) ** 0.5)


def prioritised_memory():
    """A memory whose priorities come from random losses, with its sampleable indices and their P(i)."""
    memory = fill_memory(ring=80, steps=120)
    envs, slots = sampleable(memory)
    indices = envs * memory.ring + slots
    rng = np.random.default_rng(9)
    losses = rng.uniform(0.1, 5.0, indices.size)
    memory.update_priorities(indices, losses)
    memory.flush()
    p = (losses + 1e-6) ** 0.5
    return memory, indices, p, p / p.sum()


def test_importance_weights_are_normalised_by_the_largest_weight_in_the_batch():
    """CleanRL's (the default): w_i = (N P(i))^-beta / max over the batch of (N P(j))^-beta."""
    memory, indices, p, probs = prioritised_memory()
    N = indices.size
    for beta in (0.4, 0.7, 1.0):
        for _ in range(20):
            state = memory.rng.bit_generator.state
            batch = memory.sample(16, beta)  # the default is "batch"
            memory.rng.bit_generator.state = state
            np.testing.assert_array_equal(memory.sample(16, beta, "batch")["weights"], batch["weights"])
            where = np.searchsorted(indices, batch["indices"])
            weights = (N * probs[where]) ** -beta
            np.testing.assert_allclose(batch["weights"], weights / weights.max(), rtol=1e-5)
            assert batch["weights"].max() == 1.0  # exactly, that of the batch's smallest priority
    # Also in a batch that misses the memory's smallest priority.
    smallest = indices[np.argmin(p)]
    batch = next(b for b in (memory.sample(4, 1.0) for _ in range(1000)) if smallest not in b["indices"])
    assert batch["weights"].max() == 1.0
    with pytest.raises(ValueError):
        memory.sample(4, 1.0, "max")


def test_importance_weights_in_buffer_mode_are_normalised_by_the_largest_possible_weight():
    """--importance-weight-norm buffer (openai-baselines'): divided by the weight of the memory's smallest priority."""
    memory, indices, p, probs = prioritised_memory()
    N = indices.size
    for beta in (0.4, 0.7, 1.0):
        max_weight = ((N * probs) ** -beta).max()  # of the smallest priority, over the whole memory
        batch = memory.sample(16, beta, "buffer")
        where = np.searchsorted(indices, batch["indices"])
        np.testing.assert_allclose(batch["weights"], (N * probs[where]) ** -beta / max_weight, rtol=1e-5)
        assert batch["weights"].max() <= 1.0
    # A batch that misses the smallest priority has no weight of 1 (not normalised by the batch maximum).
    smallest = indices[np.argmin(p)]
    batch = next(b for b in (memory.sample(4, 1.0, "buffer") for _ in range(1000)) if smallest not in b["indices"])
    assert batch["weights"].max() < 1.0


def test_sample_returns_the_stored_fields():
    memory = fill_memory()
    batch = memory.sample(32, 0.5)
    envs, slots = np.divmod(batch["indices"], memory.ring)
    np.testing.assert_array_equal(batch["obs"], memory.frames[envs, slots])
    np.testing.assert_array_equal(batch["actions"], memory.actions[envs, slots])
    np.testing.assert_array_equal(batch["returns"], memory.returns[envs, slots])
    np.testing.assert_array_equal(batch["discounts"], memory.discounts[envs, slots])
    assert batch["obs"].dtype == np.float32 and batch["weights"].dtype == np.float32


# --------------------------------------------------------------------------------------------------
# Frame stacks rebuilt from single frames equal ale-py's stacks
# --------------------------------------------------------------------------------------------------
def test_ale_py_stacks_start_with_zero_frames_after_a_reset():
    envs = rb.VecEnv("Breakout-v5", 1, seed=3)
    obs = envs.reset()
    assert (obs[0, :3] == 0).all() and obs[0, 3].any()
    envs.close()


@pytest.mark.parametrize("n_step", [3])
def test_frame_stacks_equal_the_env_stacks_across_episode_ends_and_wrap_around(n_step):
    """Breakout with life losses (terminations that don't reset, the stack goes on) and game overs (resets,
    the stack restarts from zeros); a ring small enough to wrap several times."""
    num_envs, ring, steps = 2, 211, 700
    envs = rb.VecEnv("Breakout-v5", num_envs, seed=11)
    memory = make_memory(num_envs, ring, n_step=n_step, gamma=0.99, stack=4, frame_shape=(84, 84), dtype=np.uint8)
    rng = np.random.default_rng(11)
    obs = envs.reset()
    stacks = [dict() for _ in range(num_envs)]  # slot -> the env's real stack of the observation written there
    lives_lost, games = 0, 0
    for t in range(steps):
        actions = rng.integers(0, envs.num_actions, num_envs)
        next_obs, reward, terminated, truncated, final_obs, (ended, _, _), _ = envs.step(actions)
        reset = np.zeros(num_envs, dtype=bool)
        reset[ended] = True
        for e in range(num_envs):
            stacks[e][memory.pos[e]] = obs[e]
            if reset[e]:  # the real last observation goes in the next slot
                stacks[e][(memory.pos[e] + 1) % ring] = final_obs[e]
        memory.add(obs, actions, np.sign(reward), terminated, truncated, final_obs, reset)
        lives_lost += int((terminated & ~reset).sum())
        games += int(reset.sum())
        obs = next_obs
        if t % 50 == 49 or t == steps - 1:
            envs_idx, slots = sampleable(memory)
            got = memory.stacks(envs_idx, slots)
            for i, (e, s) in enumerate(zip(envs_idx, slots)):
                np.testing.assert_array_equal(got[i], stacks[e][s])
            # The bootstrap observation (o_{t+m}, or the real last one of a reset game) is the env's one too,
            # once it is written (after a life loss it is the next step's observation).
            next_slots = (slots + memory.horizon[envs_idx, slots]) % ring
            got_next = memory.stacks(envs_idx, next_slots)
            for i, (e, s) in enumerate(zip(envs_idx, next_slots)):
                if s != memory.pos[e]:
                    np.testing.assert_array_equal(got_next[i], stacks[e][s])
    assert games >= 2 and lives_lost >= 8 and steps > 2 * ring  # resets, life losses, and wrap-around
    envs.close()


def test_batches_from_replay_are_what_the_network_takes():
    memory = make_memory(2, 50, stack=4, frame_shape=(84, 84), dtype=np.uint8)
    envs = rb.VecEnv("Pong-v5", 2, seed=0)
    obs = envs.reset()
    for _ in range(12):
        next_obs, reward, terminated, truncated, final_obs, (ended, _, _), _ = envs.step(np.zeros(2, dtype=np.int64))
        reset = np.isin(np.arange(2), ended)
        memory.add(obs, np.zeros(2, dtype=np.int64), np.sign(reward), terminated, truncated, final_obs, reset)
        obs = next_obs
    batch = memory.sample(4, 0.4)
    assert batch["obs"].shape == batch["next_obs"].shape == (4, 4, 84, 84) and batch["obs"].dtype == np.uint8
    envs.close()


def test_replay_refuses_what_does_not_fit_in_memory():
    with pytest.raises(SystemExit, match=r"needs .* GiB plus 1 GiB to spare, but only .* GiB is available"):
        rb.check_replay_fits(10**12, (84, 84), np.uint8)


# --------------------------------------------------------------------------------------------------
# The script
# --------------------------------------------------------------------------------------------------
def test_defaults_are_cleanrl_rainbow():
    a = rb.Args()
    assert (a.total_timesteps, a.buffer_size, a.batch_size, a.gamma, a.learning_starts, a.train_frequency) == (
        10_000_000,
        1_000_000,
        32,
        0.99,
        80_000,
        4,
    )
    assert (a.n_step, a.prioritized_replay_alpha, a.prioritized_replay_beta, a.prioritized_replay_eps) == (
        3,
        0.5,
        0.4,
        1e-6,
    )
    assert (a.learning_rate, a.adam_eps, a.target_network_frequency, a.tau) == (6.25e-5, 1.5e-4, 8000, 1.0)
    assert (a.n_atoms, a.v_min, a.v_max, a.noisy_sigma0, a.env_id) == (51, -10, 10, 0.5, "Breakout-v5")
    assert (a.noise, a.importance_weight_norm) == ("independent", "batch")  # CleanRL's code


BAD_INPUT = [
    (["--env-id", "Pongg-v5"], "Pong-v5"),
    (["--env-id", "Pendulum-v1"], "Discrete"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--batch-size", "-1"], "--batch-size must be positive"),
    (["--learning-starts", "16", "--batch-size", "32"], "less than --batch-size"),
    (["--v-min", "5", "--v-max", "-5"], "must be less than --v-max"),
    (["--n-atoms", "1"], "--n-atoms must be at least 2"),
    (["--buffer-size", "8", "--num-envs", "4"], "slots"),
    (["--buffer-size", "1000000000"], "GiB to spare, but only"),
    (["--prioritized-replay-beta", "1.5"], "--prioritized-replay-beta"),
    (["--checkpoint-every", "-1"], "--checkpoint-every must be 0 or more"),
    (["--representation-every", "0"], "--representation-every must be positive"),
    (["--resume", "missing.pt"], "no such file"),
]


def test_help_documents_every_flag(tmp_path):
    proc = run_script("rainbow_hadamax.py", "--help", cwd=tmp_path, timeout=120)
    for field in rb.Args.__dataclass_fields__:
        assert f"--{field.replace('_', '-')}" in proc.stdout
    for flag in (
        "--env-id --seed --total-timesteps --learning-rate --num-envs --buffer-size"
        " --gamma --tau --target-network-frequency --batch-size --learning-starts"
        " --train-frequency --n-step --prioritized-replay-alpha --prioritized-replay-beta"
        " --prioritized-replay-eps --n-atoms --v-min --v-max"
    ).split():
        assert flag in proc.stdout


TRAIN_TAGS = {"charts/SPS", "charts/beta", "losses/loss", "losses/q_values"}
SMOKE = (
    "--env-id Pong-v5 --no-cuda --num-envs 2 --num-eval-envs 1 --total-timesteps 64"
    " --learning-starts 32 --buffer-size 1000 --batch-size 4"
).split()


def test_atari_smoke_run_logs_the_tags(tmp_path):
    proc = run_script("rainbow_hadamax.py", *SMOKE, cwd=tmp_path)
    assert (
        "16,386,698 parameters" in proc.stdout
    )  # Hadamax blocks + two noisy 7744-512 streams over 51 atoms, 6 actions
    run_dir, scalars = read_run(tmp_path)
    assert run_dir.name.startswith("Pong-v5__rainbow_hadamax__1__")
    assert TRAIN_TAGS <= set(scalars)
    # 2 envs x 32 vector steps; learning after step 32, one gradient step per 4 agent steps: (64 - 32) / 4
    assert re.search(r"gradient steps 8\b", proc.stdout), proc.stdout
    # the first gradient step once a whole one is due (agent step 36), beta annealed linearly from 0.4 to 1
    (step, beta), *_ = scalars["charts/beta"]
    assert step == 36 and beta == pytest.approx(0.4 + 36 * 0.6 / 64)


@pytest.mark.parametrize("num_envs, train_frequency, expected", [(4, 2, 150), (3, 4, 75), (1, 1, 300)])
def test_gradient_steps_keep_the_update_to_data_ratio(tmp_path, num_envs, train_frequency, expected):
    proc = run_script(
        "rainbow_hadamax.py",
        "--env-id",
        "CartPole-v1",
        "--no-cuda",
        "--num-envs",
        str(num_envs),
        "--num-eval-envs",
        "0",
        "--train-frequency",
        str(train_frequency),
        "--total-timesteps",
        "400",
        "--learning-starts",
        "100",
        "--buffer-size",
        "1000",
        "--batch-size",
        "8",
        cwd=tmp_path,
    )
    steps = int(re.findall(r"gradient steps ([\d,]+)", proc.stdout)[-1].replace(",", ""))
    # Training starts after agent step 100: (400 - 100) / train_frequency gradient steps, within one vector step.
    assert abs(steps - expected) <= num_envs / train_frequency


@pytest.mark.parametrize(
    "flags, rank", [([], 256), (["--noise", "factorised", "--importance-weight-norm", "buffer"], 1)]
)
def test_the_noise_flag_reaches_the_networks(tmp_path, flags, rank):
    run_script(
        "rainbow_hadamax.py",
        "--env-id",
        "CartPole-v1",
        "--no-cuda",
        "--num-eval-envs",
        "0",
        "--total-timesteps",
        "300",
        "--learning-starts",
        "100",
        "--buffer-size",
        "1000",
        "--batch-size",
        "8",
        "--checkpoint-every",
        "300",
        *flags,
        cwd=tmp_path,
    )
    run_dir, _ = read_run(tmp_path)
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    for part in ("model", "target_network"):  # the hidden layers' noise: independent (full rank) or factorised (rank 1)
        for stream in ("value", "advantage"):
            assert torch.linalg.matrix_rank(checkpoint[part][f"{stream}.hidden.weight_epsilon"]) == rank


@pytest.mark.slow
def test_script_runs_alone_in_an_empty_folder(tmp_path):
    shutil.copy(rb.__file__, tmp_path / "rainbow_hadamax.py")
    # The Nature encoder keeps the greedy game cheap: an untrained greedy agent plays a whole Pong game
    # (800+ steps), minutes for Hadamax at batch 1 on 2 busy cores; the smoke test above runs Hadamax.
    proc = run_script(
        "rainbow_hadamax.py",
        *SMOKE,
        "--encoder",
        "nature",
        "--save-model",
        "--eval-episodes",
        "1",
        cwd=tmp_path,
        timeout=900,
    )
    run_dir, scalars = read_run(tmp_path)
    assert TRAIN_TAGS <= set(scalars) and "eval/final_episodic_return" in scalars
    assert (run_dir / "rainbow_hadamax.pt").exists() and (run_dir / "eval.json").exists()
    checkpoint = torch.load(run_dir / "rainbow_hadamax.pt", weights_only=False)
    assert checkpoint["args"]["env_id"] == "Pong-v5" and checkpoint["num_actions"] == 6
    assert "evaluation over 1 games at epsilon" in proc.stdout


# CartPole-v1 on the Hadamard MLP. Discounted returns reach 1 / (1 - 0.99) = 100, hence the support [0, 100];
# the rest is scaled down from Atari's defaults to a 30k-step task.
CARTPOLE_FLAGS = (
    "--env-id CartPole-v1 --seed 1 --no-cuda --total-timesteps 20000"
    " --learning-starts 1000 --train-frequency 2 --target-network-frequency 500"
    " --learning-rate 1e-3 --v-min 0 --v-max 100 --buffer-size 20000 --num-eval-envs"
    " 4 --eval-epsilon 0"
).split()  # greedy eval envs beside training


@pytest.mark.slow
def test_rainbow_learns_cartpole(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # small batches gain nothing from a second thread (as DQN, C51)
    train, greedy = cartpole_returns("rainbow_hadamax.py", CARTPOLE_FLAGS, tmp_path)
    print(
        f"Rainbow CartPole: mean of the last 20 training games {np.mean(train[-20:]):.1f}, "
        f"last 10 greedy games {np.mean(greedy[-10:]):.1f}"
    )
    # The same seed learns differently on different CPUs (their float kernels differ), so the thresholds come
    # from seeds 1-6 on one machine (Zen 2, 12-22): last 20 training games 198-461 (seed 1: 261, as in CI,
    # where 300 had failed), last 10 greedy games 256-478. Random play: 22; an untrained greedy agent: about 9.
    assert np.mean(train[-20:]) >= 150
    assert np.mean(greedy[-10:]) >= 200


# --------------------------------------------------------------------------------------------------
# Checkpoints, resume, divergence, determinism, representation tracking (as the other scripts)
# --------------------------------------------------------------------------------------------------
RESUMABLE = (
    "--env-id CartPole-v1 --num-envs 2 --num-eval-envs 1 --total-timesteps 2000"
    " --learning-starts 200 --buffer-size 1000 --batch-size 16 --n-atoms 11 --v-min 0"
    " --v-max 100 --target-network-frequency 100 --checkpoint-every 500 --no-cuda"
    " --torch-deterministic"
).split()


def test_a_killed_run_resumes_to_the_same_weights_and_replay_memory(tmp_path):
    flags = RESUMABLE + ["--seed", "3"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir(), killed.mkdir()
    run_script("rainbow_hadamax.py", *flags, cwd=whole)
    checkpoint = kill_after_first_checkpoint("rainbow_hadamax.py", flags, killed)
    first = torch.load(checkpoint, weights_only=False)
    run_script("rainbow_hadamax.py", "--resume", str(checkpoint.relative_to(killed)), cwd=killed)
    (whole_dir,) = (whole / "runs").iterdir()
    a = torch.load(whole_dir / "checkpoint.pt", weights_only=False)
    b = torch.load(checkpoint, weights_only=False)
    assert b["global_step"] == a["global_step"] == 2000 > first["global_step"]
    for part in ("model", "target_network"):  # noise buffers included
        assert a[part].keys() == b[part].keys()
        for name in a[part]:
            assert torch.equal(a[part][name], b[part][name]), (part, name)
    for name, value in a["replay"].items():  # frames, returns, priorities, ...
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, b["replay"][name], err_msg=name)
    assert a["replay"]["max_priority"] == b["replay"]["max_priority"] and a["gradient_steps"] == b["gradient_steps"]
    run_dir, scalars = read_run(killed)
    assert run_dir == checkpoint.parent
    steps = [step for step, _ in scalars["charts/SPS"]]
    assert steps == sorted(set(steps)) and steps[-1] == 2000


def test_a_fresh_atari_game_after_a_resume_starts_new_episodes_in_the_memory():
    memory = make_memory(2, 50, stack=4, frame_shape=(84, 84), dtype=np.uint8)
    rng, no = np.random.default_rng(0), np.zeros(2, bool)

    def step():
        memory.add(rng.integers(0, 255, (2, 4, 84, 84), dtype=np.uint8), np.zeros(2), np.ones(2), no, no, None, no)

    for _ in range(10):
        step()
    before = set(memory.sampleable())
    memory.start_new_episodes()  # the last n transitions per env can no longer complete: they stay out
    step()
    assert set(memory.sampleable()) == before and (memory.history[:, 10] == 0).all()
