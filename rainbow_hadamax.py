"""Hadamax-Rainbow: Rainbow DQN (Hessel et al., 2018) with the Hadamax encoder, in one file.

All six Rainbow components as CleanRL's rainbow_atari.py has them (SPEC 3): Gaussian noisy linear layers
(the only exploration; independent noise per weight as in CleanRL's code, or --noise factorised), dueling
value/advantage streams over a 51-atom distribution on [-10, 10] (C51), double-Q action selection for the
distributional target, 3-step returns, prioritized replay (sum tree, alpha 0.5, beta 0.4 -> 1.0, weights
divided by the batch's largest), and a target network. --encoder nature is CleanRL's network: the plain
Nature convs, then per stream NoisyLinear(3136, 512), ReLU, NoisyLinear. Hadamax swaps only the torso:
its blocks (7744 features), then per stream NoisyLinear(7744, 512), LayerNorm, GELU, NoisyLinear.

The replay memory stores one frame per transition (uint8 84x84 on Atari) and rebuilds the 4-frame
stacks at sample time exactly as ale-py's vector env builds them; n-step returns never cross an
episode end and the last transitions of an episode are kept with their shorter returns.

    python rainbow_hadamax.py --env-id Breakout-v5
    python rainbow_hadamax.py --env-id CartPole-v1 --total-timesteps 30000 --learning-starts 1000 \
        --train-frequency 2 --target-network-frequency 500 --learning-rate 1e-3 --v-min 0 --v-max 100 \
        --buffer-size 30000
"""

# Map of this file, top to bottom:
#   Args                 the flags; `--help` prints each one's line
#   Rainbow              NoisyLinear, NoisyStream, RainbowNetwork, rainbow_torso, make_network, reset_noise,
#                        project_distribution, double_q_target, make_optimizer (the update is in main)
#   the Hadamax encoder  variance_scaling_, same_padding, pad_same, ChannelLayerNorm, HadamaxBlock, Hadamax
#   main()               the training loop
#   machinery            the replay memory (SumTree, PrioritizedReplay), environments (VecEnv), the baseline
#                        encoders and make_encoder, run setup and logs, checkpoints and saved models, evaluation
#                        and video, representation metrics, --compile
#
# What a copier may delete with each optional feature (by name, so this survives edits), with the lines of
# main() that carry the feature's name in a comment:
#   --compile (the fast path)   compile_networks, GELU_SIGMOID_SCALE, FUSED_INDUCTOR_OPTIONS, _pool_tiles,
#                               _layer_norm, hadamax_pool_forward, hadamax_pool_backward, HadamaxPool,
#                               FusedHadamaxBlock, fuse_hadamax_blocks; the flag compile
#   representation metrics      srank, representation_metrics and RainbowNetwork.representation; the flags
#                               track_representation and representation_every; lines marked `representation`
#   --eval-model                EVAL_FLAGS, load_saved_model, evaluate_saved_model; the flag eval_model; lines
#                               marked `--eval-model`
#   video                       GameRecorder and evaluate's `record`; the flag capture_video
#   checkpointing               load_checkpoint, rng_states, set_rng_states; PrioritizedReplay.state, load_state and
#                               start_new_episodes; the flags checkpoint_every and resume; lines marked `checkpointing`
#   other encoders              NatureEncoder, ImpalaEncoder and make_encoder's branches for them (MLPEncoder
#                               serves vector observations such as CartPole)

import ctypes
import difflib
import json
import math
import os
import pickle
import random
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, fields
from typing import Literal

# torch's OpenMP threads spin after each parallel region before they sleep, and on a few cores that spinning takes
# the core that draws the target network's noise (reset_noise; docs/speed.md). Read only if set before torch loads.
os.environ.setdefault("GOMP_SPINCOUNT", "10000")

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run folder's name)"""
    seed: int = 1
    """seed of the experiment (envs, exploration and weights)"""
    torch_deterministic: bool = True
    """if toggled, cuDNN's deterministic convs, not autotuned ones (a seed repeats a run exactly on the CPU only)"""
    cuda: bool = True
    """if toggled, use the GPU when one is visible (a warning, then the CPU, when none is)"""
    track: bool = False
    """if toggled, log the run to Weights and Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "hadamax"
    """the Weights and Biases project name"""
    wandb_entity: str | None = None
    """the Weights and Biases entity (team)"""
    capture_video: bool = False
    """if toggled, save the first game of the final evaluation to `videos/{run_name}` (Atari; needs moviepy)"""
    save_model: bool = False
    """if toggled, save the weights and args to `runs/{run_name}` and evaluate them (at --eval-epsilon)"""
    eval_model: str | None = None
    """only evaluate this --save-model file or checkpoint (its game, network and seed unless --seed); no training"""
    eval_episodes: int = 10
    """number of games played by the evaluation after `--save-model` and by `--eval-model`"""
    eval_epsilon: float = 0.01
    """the epsilon of the eval envs and of the final evaluation (CleanRL evaluates at its end-e, 0.01)"""

    # Environment
    env_id: str = "Breakout-v5"
    """the environment id: an Atari game as `Pong-v5` or `ALE/Pong-v5`, or any gymnasium id with discrete actions"""
    total_timesteps: int = 10_000_000
    """total agent steps over all training envs (Atari frames = 4 x agent steps)"""
    num_envs: int = 1
    """the number of parallel training environments (each vector step adds num_envs transitions)"""
    num_eval_envs: int = 0
    """extra envs played at --eval-epsilon beside training (eval/episodic_return; CleanRL runs none)"""
    repeat_action_probability: float = 0.0
    """sticky actions: the chance an Atari env repeats its last action (0: the paper's; ALE v5's is 0.25)"""
    full_action_space: bool = False
    """if toggled, Atari games take all 18 actions, not their minimal set (the paper's)"""
    env_threads: int = 0
    """threads of ale-py's vector env (0: one per CPU this process may use, at most one per env)"""

    # Encoder
    encoder: Literal["hadamax", "nature", "impala"] = "hadamax"
    """the encoder: Hadamax, the Nature CNN baseline, or Impala ResNet-15 (MLP counterparts on vector observations)"""
    hadamard: bool = True
    """ablation switch: with --no-hadamard every Hadamax block keeps one branch (no Hadamard product)"""
    maxpool: bool = True
    """ablation switch: with --no-maxpool the Hadamax blocks drop max-pooling and take the Nature strides back"""
    activation: Literal["gelu", "relu"] = "gelu"
    """ablation switch: the Hadamax activation (tanh-approximated GELU, or ReLU)"""
    depth: Literal[3, 5, 7] = 3
    """Hadamax conv layers: 5 or 7 duplicate blocks 2 and 3 (without pooling the duplicates)"""
    precision: Literal["tf32", "fp32", "bf16"] = "tf32"
    """tf32: TF32 matmuls and convs on a GPU (JAX's default); fp32: strict IEEE; bf16: autocast (CPU: tf32 = fp32)"""
    checkpoint_every: int = 0
    """agent steps between checkpoints to runs/{run_name}/checkpoint.pt, written atomically (0: none)"""
    resume: str | None = None
    """continue the run of this checkpoint (its args, run folder and step count; other flags are ignored)"""
    track_representation: bool = False
    """if toggled, log the srank of each hidden layer and the dead-unit fraction (representation/*)"""
    representation_every: int = 100_000
    """agent steps between two representation measurements of --track-representation"""

    # Rainbow (CleanRL's rainbow_atari.py defaults)
    learning_rate: float = 6.25e-5
    """the learning rate of the Adam optimizer"""
    adam_eps: float = 1.5e-4
    """the epsilon of the Adam optimizer"""
    buffer_size: int = 1_000_000
    """the replay memory size in frames (one per transition, plus one per game end for its real last frame)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 1.0
    """the target network update rate (1: a hard copy)"""
    target_network_frequency: int = 8000
    """the agent steps between target network updates"""
    batch_size: int = 32
    """the batch size of samples from the replay memory"""
    learning_starts: int = 80_000
    """the agent step at which learning starts"""
    train_frequency: int = 4
    """agent steps per gradient step (with N envs, N / train-frequency gradient steps per vector step)"""
    n_step: int = 3
    """the number of steps of the n-step returns"""
    prioritized_replay_alpha: float = 0.5
    """the prioritization exponent alpha of the prioritized replay"""
    prioritized_replay_beta: float = 0.4
    """the initial importance-sampling exponent beta, annealed linearly to 1 over training"""
    prioritized_replay_eps: float = 1e-6
    """added to the per-sample losses to make the priorities"""
    importance_weight_norm: Literal["batch", "buffer"] = "batch"
    """importance weights divided by the batch's largest (CleanRL) or the memory's largest (openai-baselines)"""
    n_atoms: int = 51
    """the number of atoms of the return distribution"""
    v_min: float = -10
    """the return lower bound (the first atom)"""
    v_max: float = 10
    """the return upper bound (the last atom)"""
    noisy_sigma0: float = 0.5
    """the initial noise scale sigma0 of the noisy layers (weight sigma sigma0 / sqrt(fan-in))"""
    noise: Literal["independent", "factorised"] = "independent"
    """the noisy layers' noise: a Gaussian per weight and bias (CleanRL), or factorised (Fortunato et al.)"""
    compile: bool = False
    """if toggled, the fast path: fused Hadamax blocks on the CPU, CUDA graphs on a GPU (slower to start)"""


# ==================================================================================================
# Rainbow: noisy linear layers, the dueling distributional network over the encoder's torso, the
# projection onto the atoms and the double-Q target; the update is in main().
# ==================================================================================================

RELAUNCH = "cleanrl"  # play after a life loss goes on as with CleanRL's wrappers: NOOP, FIRE, 2 (see VecEnv)


class NoisyLinear(nn.Module):
    """Gaussian noisy linear layer (Fortunato et al., 2018): W = mu_W + sigma_W * eps_W, b = mu_b + sigma_b * eps_b.

    mu ~ U(-1/sqrt(in), 1/sqrt(in)) and sigma_W = sigma0 / sqrt(in). noise="independent" is CleanRL's
    rainbow_atari.py (its comment says factorised; its code is not): every weight and every bias entry
    draws a unit normal of its own, and sigma_b = sigma0 / sqrt(out). noise="factorised" is the paper's:
    eps_W = f(eps_out) f(eps_in)^T and eps_b = f(eps_out), f(x) = sign(x) sqrt(|x|) of unit normals, and
    sigma_b = sigma0 / sqrt(in). The noise is used in training mode (or with noise=True); without it the
    layer is the plain linear layer of the mean weights. `reset_noise` draws new noise.

    Every pass reuses the noisy weight and bias until mu, sigma or the noise change: acting runs at every env
    step, they change only at a gradient step, a noise reset or a load, and at batch 1 building the weight costs
    more than using it; a gradient step's online passes (the next observations', then the training pass) share
    one build. A change shows as a new version (every in-place op bumps it; make_optimizer's hook does for
    fused Adam, which does not) or storage (a move) of those tensors.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        sigma0: float = 0.5,
        noise: Literal["independent", "factorised"] = "independent",
    ):
        super().__init__()
        if noise not in ("independent", "factorised"):
            raise ValueError(f"noise must be 'independent' or 'factorised', got {noise!r}")
        self.in_features, self.out_features, self.noise = in_features, out_features, noise
        bound = 1.0 / math.sqrt(in_features)
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((out_features, in_features), sigma0 * bound))
        self.bias_mu = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        bias_fan = out_features if noise == "independent" else in_features
        self.bias_sigma = nn.Parameter(torch.full((out_features,), sigma0 / math.sqrt(bias_fan)))
        self.register_buffer("weight_epsilon", torch.zeros(out_features, in_features))
        self.register_buffer("bias_epsilon", torch.zeros(out_features))
        self.acting_key, self.acting_weights = None, None
        self.reset_noise()

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None):
        """New noise, drawn from `generator` (torch's global generator if None)."""
        if self.noise == "independent":
            self.weight_epsilon.normal_(generator=generator)
            self.bias_epsilon.normal_(generator=generator)
            return
        eps_in, eps_out = (
            torch.randn(size, device=self.weight_epsilon.device, generator=generator)
            for size in (self.in_features, self.out_features)
        )
        eps_in, eps_out = (eps.sign() * eps.abs().sqrt() for eps in (eps_in, eps_out))
        self.weight_epsilon.copy_(torch.outer(eps_out, eps_in))
        self.bias_epsilon.copy_(eps_out)

    def noisy_weight(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The weight and bias with the current noise."""
        return (
            self.weight_mu + self.weight_sigma * self.weight_epsilon,
            self.bias_mu + self.bias_sigma * self.bias_epsilon,
        )

    def acting_weight(self) -> tuple[torch.Tensor, torch.Tensor]:
        """noisy_weight() without gradients, built again only when a tensor it is made of changed."""
        key = [
            (t.data_ptr(), t._version)
            for t in (
                self.weight_mu,
                self.weight_sigma,
                self.weight_epsilon,
                self.bias_mu,
                self.bias_sigma,
                self.bias_epsilon,
            )
        ]
        if key != self.acting_key:
            with torch.no_grad():
                self.acting_key, self.acting_weights = key, self.noisy_weight()
        return self.acting_weights

    def forward(self, x: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        if noise is None:
            noise = self.training
        if not noise:
            return F.linear(x, self.weight_mu, self.bias_mu)
        if torch.compiler.is_compiling():  # compiled graphs fuse the sum into their kernels
            return F.linear(x, *self.noisy_weight())
        # The noisy weights are built once for all the passes between two changes: acting, the targets and,
        # in a gradient step, the online pass on the next observations and the training pass, whose
        # gradients NoisySum gives as autograd gives those of the sum.
        weight, bias = self.acting_weight()
        if torch.is_grad_enabled():
            weight = NoisySum.apply(self.weight_mu, self.weight_sigma, self.weight_epsilon, weight)
            bias = NoisySum.apply(self.bias_mu, self.bias_sigma, self.bias_epsilon, bias)
        return F.linear(x, weight, bias)


class NoisySum(torch.autograd.Function):
    """mu + sigma * epsilon, already computed (`built`), with the gradients autograd gives the sum: the
    incoming gradient for mu, times epsilon for sigma, bit for bit."""

    @staticmethod
    def forward(ctx, mu, sigma, epsilon, built):
        ctx.save_for_backward(epsilon)
        return built.view_as(built)

    @staticmethod
    def backward(ctx, grad):
        (epsilon,) = ctx.saved_tensors
        return grad, grad * epsilon, None, None


class NoisyStream(nn.Module):
    """One dueling stream: NoisyLinear(features, hidden), LayerNorm (or none), activation, NoisyLinear(hidden, out)."""

    def __init__(
        self,
        in_features: int,
        hidden: int,
        out_features: int,
        sigma0: float = 0.5,
        noise: Literal["independent", "factorised"] = "independent",
        layer_norm: bool = True,
        activation: Literal["gelu", "relu"] = "gelu",
    ):
        super().__init__()
        self.hidden = NoisyLinear(in_features, hidden, sigma0, noise)
        self.norm = nn.LayerNorm(hidden, eps=1e-6) if layer_norm else nn.Identity()
        self.act = nn.GELU(approximate="tanh") if activation == "gelu" else nn.ReLU()
        self.out = NoisyLinear(hidden, out_features, sigma0, noise)

    def features(self, x: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        """The stream's hidden features (after the activation)."""
        return self.act(self.norm(self.hidden(x, noise)))

    def forward(self, x: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        return self.out(self.features(x, noise), noise)


class RainbowNetwork(nn.Module):
    """Torso features -> noisy dueling streams -> log-probabilities (B, actions, atoms) of the returns.

    Each stream has a noisy hidden layer of its own (NoisyStream). The value stream gives V (B, 1, atoms),
    the advantage stream A (B, actions, atoms); the logits are V + A - mean_a A (Wang et al., 2016, per atom,
    as in Rainbow), soft-maxed over the atoms. With the Nature CNN's convs as the torso, hidden 512, no
    LayerNorm and ReLU, this is CleanRL's NoisyDuelingDistributionalNetwork; make_network builds the variants.
    The torso takes the raw observations and gives flat features of width torso.out_features.
    """

    def __init__(
        self,
        torso: nn.Module,
        num_actions: int,
        n_atoms: int = 51,
        v_min: float = -10.0,
        v_max: float = 10.0,
        sigma0: float = 0.5,
        hidden: int = 512,
        layer_norm: bool = True,
        activation: Literal["gelu", "relu"] = "gelu",
        noise: Literal["independent", "factorised"] = "independent",
    ):
        super().__init__()
        self.torso = torso
        self.num_actions, self.n_atoms, self.v_min, self.v_max = num_actions, n_atoms, float(v_min), float(v_max)
        stream = dict(sigma0=sigma0, noise=noise, layer_norm=layer_norm, activation=activation)
        self.value = NoisyStream(torso.out_features, hidden, n_atoms, **stream)
        self.advantage = NoisyStream(torso.out_features, hidden, num_actions * n_atoms, **stream)
        self.register_buffer("support", torch.linspace(v_min, v_max, n_atoms))

    def head(self, features: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        """The dueling logits (B, actions, atoms) of the torso features."""
        value = self.value(features, noise).view(-1, 1, self.n_atoms)
        advantage = self.advantage(features, noise).view(-1, self.num_actions, self.n_atoms)
        return value + advantage - advantage.mean(dim=1, keepdim=True)

    def forward(self, x: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        """Log-probabilities (B, actions, atoms); noise follows the training mode unless given."""
        return F.log_softmax(self.head(self.torso(x), noise).float(), dim=2)

    def q_values(self, x: torch.Tensor, noise: bool | None = None) -> torch.Tensor:
        return (self.forward(x, noise).exp() * self.support).sum(2)

    def act(self, x: torch.Tensor, num_noisy: int) -> torch.Tensor:
        """Q-values of one batch in which the first num_noisy rows use the noise and the rest the mean weights."""
        features = self.torso(x)
        logits = torch.cat([self.head(features[:num_noisy], True), self.head(features[num_noisy:], False)])
        return (F.softmax(logits.float(), dim=2) * self.support).sum(2)

    def reset_noise(self, generator: torch.Generator | None = None):
        for module in self.modules():
            if isinstance(module, NoisyLinear):
                module.reset_noise(generator)

    def representation(self, obs: torch.Tensor) -> dict[str, float]:
        """representation_metrics of the torso's layers (its Hadamax blocks or Nature conv layers), with the
        penultimate features those before the output layers: both streams' hidden features side by side
        (mean weights), 2 x 512 units."""
        metrics = representation_metrics(self.torso, obs)
        with torch.no_grad():
            features = self.torso(obs)
            hidden = torch.cat([self.value.features(features, False), self.advantage.features(features, False)], 1)
        metrics["representation/srank_penultimate"] = srank(hidden.float())
        metrics["representation/dead_fraction"] = (hidden.float().var(0) < 1e-4).float().mean().item()
        return metrics


def rainbow_torso(encoder: nn.Module) -> tuple[nn.Module, int]:
    """The encoder without its own deterministic head, and that head's width (the streams' hidden width).

    The head's layers become Identity, so no unused parameters are built into the network: Hadamax keeps
    its blocks (7744 features at 84x84), the Nature CNN its convs (3136), Impala its residual stages (576);
    the MLP of vector observations is the torso whole (256). The encoder keeps its own forward (the uint8
    scaling and channels_last), so representation_metrics still hooks its Hadamax blocks or Nature ReLUs;
    its out_features becomes the torso's width.
    """
    if isinstance(encoder, Hadamax):
        features, hidden = encoder.fc.in_features, encoder.fc.out_features
        encoder.fc, encoder.norm, encoder.act = nn.Identity(), nn.Identity(), nn.Identity()
    elif isinstance(encoder, NatureEncoder):
        features, hidden = encoder.head[0].in_features, encoder.head[0].out_features
        encoder.head = nn.Identity()
    elif isinstance(encoder, ImpalaEncoder):  # its forward's last ReLU repeats the torso's own: a no-op
        features, hidden = encoder.fc.in_features, encoder.fc.out_features
        encoder.fc = nn.Identity()
    else:
        features = hidden = encoder.out_features
    encoder.out_features = features
    return encoder, hidden


def make_network(obs_shape, num_actions: int, args: Args) -> RainbowNetwork:
    """CleanRL's NoisyDuelingDistributionalNetwork with --encoder nature (its plain Nature convs, then per
    stream NoisyLinear(3136, 512), ReLU, NoisyLinear); the other encoders swap only the torso (rainbow_torso).
    Hadamax's streams give their hidden layer the LayerNorm and activation of its own 512 layer (LayerNorm,
    GELU or --activation relu), Impala's ReLU as its 256 layer, and the MLPs' LayerNorm and their activation."""
    encoder = make_encoder(
        obs_shape, args.encoder, args.hadamard, args.maxpool, args.activation, args.depth, nature_layer_norm=False
    )
    torso, hidden = rainbow_torso(encoder)
    cnn_baseline = len(obs_shape) == 3 and args.encoder in ("nature", "impala")
    return RainbowNetwork(
        torso,
        num_actions,
        args.n_atoms,
        args.v_min,
        args.v_max,
        args.noisy_sigma0,
        hidden,
        layer_norm=not cnn_baseline,
        activation=args.activation if args.encoder == "hadamax" else "relu",
        noise=args.noise,
    )


def reset_noise(
    q_network: RainbowNetwork,
    target_network: RainbowNetwork,
    target_generator: torch.Generator,
    worker: ThreadPoolExecutor,
):
    """New noise for both networks before a gradient step: the online network's from torch's global generator,
    the target network's from target_generator on the worker thread, at the same time. torch's CPU normal_ is
    serial (one mt19937 per generator), and the draw, a unit normal for every noisy weight of both networks
    (6.7M with the Nature CNN), is a large share of a gradient step (docs/speed.md)."""
    drawing = worker.submit(target_network.reset_noise, target_generator)
    q_network.reset_noise()
    drawing.result()


def project_distribution(
    probs: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor, v_min: float, v_max: float
) -> torch.Tensor:
    """C51's projection (Bellemare et al., 2017, Algorithm 1): the distribution `probs` (B, atoms) on the
    support z moved to r + discount * z, clipped to [v_min, v_max], and split between the two nearest
    atoms of z (all of an atom's mass to one atom when it lands exactly on it)."""
    n_atoms = probs.shape[1]
    support = torch.linspace(v_min, v_max, n_atoms, device=probs.device, dtype=probs.dtype)
    delta = (v_max - v_min) / (n_atoms - 1)
    tz = (rewards[:, None] + discounts[:, None] * support[None]).clamp(v_min, v_max)
    b = ((tz - v_min) / delta).clamp(0, n_atoms - 1)
    lower, upper = b.floor(), b.ceil()
    target = torch.zeros_like(probs)
    target.scatter_add_(1, lower.long(), probs * (upper - b + (lower == upper).to(probs.dtype)))
    target.scatter_add_(1, upper.long(), probs * (b - lower))
    return target


def double_q_target(
    next_q_online: torch.Tensor,
    next_probs_target: torch.Tensor,
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    v_min: float,
    v_max: float,
) -> torch.Tensor:
    """The distributional double-Q target: the online network picks a* = argmax_a Q_online(s', a), the
    target network's distribution of a* is projected onto the support after r + discount * z.

    next_q_online (B, actions), next_probs_target (B, actions, atoms), rewards and discounts (B,) (the
    n-step return and gamma^n, or 0 after a termination). Returns the target probabilities (B, atoms).
    """
    best = next_q_online.argmax(1)
    probs = next_probs_target[torch.arange(best.shape[0], device=best.device), best]
    return project_distribution(probs, rewards, discounts, v_min, v_max)


def make_optimizer(q_network: nn.Module, learning_rate: float, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam with the fused update: the same rule as the default per-tensor loop in one pass over each
    tensor's memory instead of several; it differs from that loop only by rounding. The fused
    update does not bump the parameters' version counters (torch 2.13), so a hook does: the acting pass's
    noisy weights (NoisyLinear.acting_weight) see the step by them."""
    params = list(q_network.parameters())
    optimizer = torch.optim.Adam(params, lr=learning_rate, eps=eps, fused=True)
    optimizer.register_step_post_hook(lambda *_: torch.autograd.graph.increment_version(params))
    return optimizer


# ==================================================================================================
# The Hadamax encoder, as the authors' JAX reference builds it: SAME padding with the odd row and column
# at the end, LayerNorm over the channels at every pixel, the tanh GELU, -inf padding for the pools, JAX's
# truncated-normal inits. make_encoder (machinery) picks it or a baseline.
# ==================================================================================================


def variance_scaling_(weight: torch.Tensor, scale: float, mode: str) -> torch.Tensor:
    """JAX variance_scaling(scale, mode, "truncated_normal"): glorot (1, fan_avg), he (2, fan_in), lecun (1, fan_in)"""
    receptive = weight[0][0].numel() if weight.dim() > 2 else 1
    fan_in, fan_out = weight.shape[1] * receptive, weight.shape[0] * receptive
    fan = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": (fan_in + fan_out) / 2}[mode]
    std = math.sqrt(scale / fan) / 0.87962566103423978  # the std of a unit normal truncated to [-2, 2]
    with torch.no_grad():
        return nn.init.trunc_normal_(weight, std=std, a=-2 * std, b=2 * std)


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow/JAX SAME padding of one axis: output ceil(size / stride), the odd pixel padded at the end."""
    total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def pad_same(x: torch.Tensor, kernel: int, stride: int, value: float = 0.0) -> torch.Tensor:
    """Pads an NCHW map for a SAME conv (value 0) or a SAME max-pool (value -inf)."""
    top, bottom = same_padding(x.shape[2], kernel, stride)
    left, right = same_padding(x.shape[3], kernel, stride)
    return F.pad(x, (left, right, top, bottom), value=value)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channels of an NCHW map, separately at every pixel (flax LayerNorm on NHWC)."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # In channels_last memory both permutes are free views.
        return F.layer_norm(x.permute(0, 2, 3, 1), self.weight.shape, self.weight, self.bias, self.eps).permute(
            0, 3, 1, 2
        )


class HadamaxBlock(nn.Module):
    """MaxPool(act(LN(conv1(x))) * act(LN(conv2(x)))): two SAME conv branches multiplied element-wise."""

    def __init__(
        self,
        in_channels,
        out_channels,
        kernel,
        stride=1,
        pool=0,
        pool_stride=1,
        pool_same=True,
        hadamard=True,
        activation="gelu",
    ):
        super().__init__()
        self.kernel, self.stride = kernel, stride
        self.pool, self.pool_stride, self.pool_same = pool, pool_stride, pool_same
        self.convs = nn.ModuleList(
            nn.Conv2d(in_channels, out_channels, kernel, stride) for _ in range(2 if hadamard else 1)
        )
        self.norms = nn.ModuleList(ChannelLayerNorm(out_channels) for _ in self.convs)
        self.act = nn.GELU(approximate="tanh") if activation == "gelu" else nn.ReLU()
        for conv in self.convs:
            variance_scaling_(conv.weight, 1.0, "fan_avg")
            nn.init.zeros_(conv.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = pad_same(x, self.kernel, self.stride)
        out = None
        for conv, norm in zip(self.convs, self.norms):
            branch = self.act(norm(conv(x)))
            out = branch if out is None else out * branch
        if self.pool:
            if self.pool_same:
                out = pad_same(out, self.pool, self.pool_stride, float("-inf"))
            out = F.max_pool2d(out, self.pool, self.pool_stride)
        return out


class Hadamax(nn.Module):
    """The Hadamax encoder: uint8 (B, 4, 84, 84) -> 512 features (3 Hadamax blocks, Linear 512, LN, GELU)."""

    def __init__(self, obs_shape, hadamard=True, maxpool=True, activation="gelu", depth=3):
        super().__init__()
        common = dict(hadamard=hadamard, activation=activation)
        if maxpool:
            first, second, third = (
                dict(stride=1, pool=4, pool_stride=4, pool_same=False),
                dict(stride=1, pool=2, pool_stride=2),
                dict(stride=1, pool=3, pool_stride=1),
            )
        else:  # the Nature strides do the down-sampling
            first, second, third = dict(stride=4), dict(stride=2), dict(stride=1)
        repeats = (depth - 3) // 2
        blocks = [HadamaxBlock(obs_shape[0], 32, 8, **first, **common), HadamaxBlock(32, 64, 4, **second, **common)]
        blocks += [HadamaxBlock(64, 64, 4, **common) for _ in range(repeats)]
        blocks += [HadamaxBlock(64, 64, 3, **third, **common)]
        blocks += [HadamaxBlock(64, 64, 3, **common) for _ in range(repeats)]
        self.blocks = nn.Sequential(*blocks, nn.Flatten())
        with torch.no_grad():
            flat = self.blocks(torch.zeros(1, *obs_shape)).shape[1]
        self.fc = nn.Linear(flat, 512)
        variance_scaling_(self.fc.weight, 2.0, "fan_in")
        nn.init.zeros_(self.fc.bias)
        self.norm = nn.LayerNorm(512, eps=1e-6)
        self.act = nn.GELU(approximate="tanh") if activation == "gelu" else nn.ReLU()
        self.out_features = 512

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x.float() / 255.0).contiguous(memory_format=torch.channels_last)
        return self.act(self.norm(self.fc(self.blocks(x))))


# ==================================================================================================
# main(): the flags, the envs and the network, the Rainbow loop, then the saved model and its evaluation.
# The lines of an optional feature carry its name in a comment (see the map at the top).
# ==================================================================================================


def main():
    args = tyro.cli(Args)
    checkpoint = saved = None
    if args.eval_model:  # --eval-model
        args, saved = load_saved_model(args, sys.argv[1:], os.path.basename(__file__))
    elif args.resume:  # checkpointing
        checkpoint = load_checkpoint(args.resume, os.path.basename(__file__))
        args = Args(**(checkpoint["args"] | {"resume": args.resume}))
    check_args(args)
    print(set_threads(args), flush=True)
    device = pick_device(args.cuda)
    precision_note = set_precision(args.precision, device, args.torch_deterministic)
    run_name = (
        checkpoint["run_name"]
        if checkpoint
        else f"{args.env_id.replace('ALE/', '')}__{args.exp_name}__{args.seed}__{int(time.time())}"
    )
    checkpoint_path = f"runs/{run_name}/checkpoint.pt"

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if saved:  # --eval-model
        return evaluate_saved_model(args, saved, device, precision_note)

    # Training and greedy (noise-off) eval envs share one vector (the eval ones are the last num_eval_envs).
    n = args.num_envs
    envs = VecEnv(args.env_id, n + args.num_eval_envs, args.seed, relaunch=RELAUNCH, **env_options(args))
    obs_shape = envs.single_observation_space.shape
    if device.type == "cpu" and len(obs_shape) == 1:
        # The MLP's layers at batch 32 are too small to split across threads: one thread is several times
        # faster (10x on a busy 2-core machine), and leaves the other cores to the envs.
        torch.set_num_threads(1)
    # The replay memory first: it checks that it fits, and its large arrays are mapped lazily before
    # tune_malloc stops glibc from using mmap.
    stacked = envs.is_atari and len(obs_shape) == 3
    memory = PrioritizedReplay(
        n,
        args.buffer_size,
        obs_shape[1:] if stacked else obs_shape,
        np.uint8 if envs.is_atari else np.float32,
        obs_shape[0] if stacked else 1,
        args.n_step,
        args.gamma,
        args.prioritized_replay_alpha,
        args.prioritized_replay_eps,
        args.seed,
    )
    tune_malloc()
    q_network = make_network(obs_shape, envs.num_actions, args).to(device, memory_format=torch.channels_last)
    target_network = make_network(obs_shape, envs.num_actions, args).to(device, memory_format=torch.channels_last)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = make_optimizer(q_network, args.learning_rate, args.adam_eps)
    if checkpoint:  # checkpointing
        q_network.load_state_dict(checkpoint["model"])
        target_network.load_state_dict(checkpoint["target_network"])
        optimizer.load_state_dict(checkpoint["optimizer"])
    # --compile: the networks' passes, compiled ones sharing the eager networks' parameters (and state_dict keys).
    acting_pass, training_network, target_pass, online_q_values, compile_note = (
        compile_networks(q_network, target_network, device)
        if args.compile
        else (q_network.act, q_network, target_network, q_network.q_values, "")
    )
    num_params = sum(p.numel() for p in q_network.parameters())
    print(
        f"{run_name}: {args.encoder} encoder, {num_params:,} parameters, {envs.num_actions} actions, replay memory "
        f"{replay_bytes(n * memory.ring, memory.frame_shape, memory.frames.dtype) / 1e9:.2f} GB, "
        f"{args.total_timesteps:,} agent steps on {device}, {precision_note}"
        + (f", {compile_note}" if compile_note else "")
    )

    # --track: a resumed run continues its W&B run (the id in its checkpoint); os.urandom draws from no seeded stream
    wandb_id = checkpoint.get("wandb_id") if checkpoint else None
    wandb_id = wandb_id or os.urandom(8).hex()
    writer = open_run_logs(args, run_name, checkpoint["global_step"] if checkpoint else None, wandb_id)

    use_bf16 = args.precision == "bf16"
    batch_rows = torch.arange(args.batch_size, device=device)
    # --track-representation samples with a generator of its own, so that turning it on draws nothing
    # from the streams training uses (the replay memory's, numpy's, torch's).
    representation_rng = np.random.default_rng([args.seed, 1])
    # The target network's noise has a stream of its own, so that a second thread can draw it (reset_noise).
    target_noise_rng = torch.Generator(device).manual_seed(args.seed + 1)
    noise_worker = ThreadPoolExecutor(1, thread_name_prefix="target-noise")
    # The first non-finite loss, kept on the device (no host sync per step); checked at the logging
    # sync every 100 gradient steps and before every checkpoint, so none is written after a NaN.
    nonfinite_loss = torch.zeros((), device=device)

    def stop_if_diverged():
        value = nonfinite_loss.item()
        if not math.isfinite(value):
            kept = (
                f"the last good checkpoint, {checkpoint_path}, is intact"
                if os.path.exists(checkpoint_path)
                else "no checkpoint was written (see --checkpoint-every)"
            )
            raise SystemExit(f"error: the loss became {value} at step {global_step:,}: training diverged; {kept}.")

    global_step, iteration, gradient_steps, target_updates, train_credit = 0, 0, 0, 0, 0.0
    recent_returns, beta = [], args.prioritized_replay_beta
    if checkpoint:  # checkpointing
        global_step, iteration = checkpoint["global_step"], checkpoint["iteration"]
        gradient_steps, target_updates, train_credit = (
            checkpoint["gradient_steps"],
            checkpoint["target_updates"],
            checkpoint["train_credit"],
        )
        recent_returns = checkpoint["recent_returns"]
        set_rng_states(checkpoint["rng"])
        representation_rng.bit_generator.state = checkpoint["representation_rng"]
        if "target_noise_rng" in checkpoint:  # older checkpoints drew all the noise from torch's generator
            target_noise_rng.set_state(checkpoint["target_noise_rng"])
        memory.load_state(checkpoint["replay"])
    if checkpoint and checkpoint["envs"] is not None:  # checkpointing
        # gymnasium envs were saved mid-game and continue exactly; ale-py's cannot be, so Atari
        # resumes with fresh games (seeded by the step), losing only the games in flight.
        envs.set_state(checkpoint["envs"])
        obs = checkpoint["next_obs"]
    else:
        envs.seed = args.seed + global_step
        obs = envs.reset()
        if checkpoint:
            memory.start_new_episodes()
    start_step, start_time, last_print = global_step, time.time(), 0.0
    eta_since = (start_step, start_time)  # then where learning starts: the steps before it are far faster
    while global_step < args.total_timesteps:
        iteration += 1
        # ALGO LOGIC: one step of every env, greedy on the noisy network, stored in the replay memory
        # no_grad, not inference_mode: a compiled network run under inference_mode, then for training with
        # CUDA graphs, fails (pytorch/pytorch#135892)
        with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
            actions = acting_pass(torch.as_tensor(obs, device=device), n).argmax(1).cpu().numpy()
        if args.num_eval_envs and args.eval_epsilon:  # the noise explores for the training envs; epsilon for eval ones
            explore = np.random.random(args.num_eval_envs) < args.eval_epsilon
            actions[n:] = np.where(explore, np.random.randint(0, envs.num_actions, args.num_eval_envs), actions[n:])
        next_obs, reward, terminated, truncated, final_obs, (ended, scores, lengths), actions = envs.step(actions)
        reset = np.zeros(n, dtype=bool)
        reset[ended[ended < n]] = True  # the envs that began a new game (final_obs holds their real last obs)
        train_reward = np.sign(reward[:n]) if envs.is_atari else reward[:n]
        memory.add(obs[:n], actions[:n], train_reward, terminated[:n], truncated[:n], final_obs[:n], reset)
        obs = next_obs
        global_step += n
        last_iteration = global_step >= args.total_timesteps
        for env_index, score, length in zip(ended, scores, lengths):
            tag = "charts" if env_index < n else "eval"
            writer.add_scalar(f"{tag}/episodic_return", score, global_step)
            writer.add_scalar(f"{tag}/episodic_length", length, global_step)
            if env_index < n:
                recent_returns = (recent_returns + [score])[-100:]

        # ALGO LOGIC: prioritized n-step updates on the double-Q distributional target
        if global_step > args.learning_starts and memory.tree.total() > 0:
            beta = min(
                1.0,
                args.prioritized_replay_beta
                + global_step * (1.0 - args.prioritized_replay_beta) / args.total_timesteps,
            )
            # num_envs / train_frequency gradient steps per vector step (the fraction carried over), so the
            # update-to-data ratio does not depend on num_envs (with 1 env: CleanRL's every 4th step).
            train_credit += n / args.train_frequency
            while train_credit >= 1.0:
                train_credit -= 1.0
                reset_noise(q_network, target_network, target_noise_rng, noise_worker)  # for every gradient step
                batch = memory.sample(args.batch_size, beta, args.importance_weight_norm)
                b_obs, b_next_obs, b_actions, b_returns, b_discounts, b_weights = (
                    torch.as_tensor(batch[k], device=device)
                    for k in ("obs", "next_obs", "actions", "returns", "discounts", "weights")
                )
                with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
                    next_probs = target_pass(b_next_obs).exp()
                    next_q_online = online_q_values(b_next_obs)
                    target = double_q_target(next_q_online, next_probs, b_returns, b_discounts, args.v_min, args.v_max)
                with torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
                    log_probs = training_network(b_obs)[batch_rows, b_actions]  # (B, atoms)
                loss_per_sample = -(target * log_probs).sum(1)  # cross-entropy to the projected target
                loss = (loss_per_sample * b_weights).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                memory.update_priorities(batch["indices"], loss_per_sample)
                nonfinite_loss = torch.where(torch.isfinite(loss.detach()), nonfinite_loss, loss.detach())
                if gradient_steps % 100 == 0:  # the only host syncs of the update
                    stop_if_diverged()
                    q_taken = (log_probs.detach().exp() * q_network.support).sum(1).mean()
                    writer.add_scalar("losses/loss", loss.item(), global_step)
                    writer.add_scalar("losses/q_values", q_taken.item(), global_step)
                    writer.add_scalar("charts/beta", beta, global_step)
                gradient_steps += 1
            # Target updates by agent steps: every time global_step passes a multiple of the frequency.
            if crossed(global_step, n, args.target_network_frequency):
                with torch.no_grad():
                    for target_param, param in zip(target_network.parameters(), q_network.parameters()):
                        target_param.copy_(param) if args.tau == 1.0 else target_param.lerp_(param, args.tau)
                target_updates += 1

        if args.track_representation and crossed(global_step, n, args.representation_every):  # representation
            indices = memory.sampleable()
            if indices.size:
                env_index, slot = np.divmod(representation_rng.choice(indices, 256), memory.ring)
                sample = torch.as_tensor(memory.stacks(env_index, slot), device=device)
                for tag, value in q_network.representation(sample).items():
                    writer.add_scalar(tag, value, global_step)
        if iteration % 100 == 0 or last_iteration:
            sps = int((global_step - start_step) / (time.time() - start_time))
            if global_step <= args.learning_starts:
                eta_since = (global_step, time.time())
            writer.add_scalar("charts/SPS", sps, global_step)
            if time.time() - last_print > 10 or last_iteration:
                last_print = time.time()
                print_progress(
                    global_step,
                    args.total_timesteps,
                    sps,
                    recent_returns,
                    f"beta {beta:.3f}  gradient steps {gradient_steps:,}",
                    eta_since,
                )

        if args.checkpoint_every and (crossed(global_step, n, args.checkpoint_every) or last_iteration):
            stop_if_diverged()
            # The replay memory goes in whole, for an exact resume: on Atari that is about 7.1 KB per
            # frame, so ~7 GB per checkpoint with the default 1M-frame memory.
            writer.flush()  # every event up to this step goes to disk with the checkpoint
            save_atomically(
                {
                    "script": os.path.basename(__file__),
                    "args": asdict(args),
                    "run_name": run_name,
                    "wandb_id": wandb_id,
                    "global_step": global_step,
                    "iteration": iteration,
                    "model": q_network.state_dict(),
                    "target_network": target_network.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "rng": rng_states(),
                    "representation_rng": representation_rng.bit_generator.state,
                    "target_noise_rng": target_noise_rng.get_state(),
                    "envs": envs.get_state(),
                    "next_obs": obs,
                    "replay": memory.state(),
                    "gradient_steps": gradient_steps,
                    "target_updates": target_updates,
                    "train_credit": train_credit,
                    "recent_returns": recent_returns,
                },
                checkpoint_path,
            )
            print(f"checkpoint saved to {checkpoint_path} at step {global_step:,}", flush=True)

    stop_if_diverged()
    memory.flush()
    envs.close()
    print(
        f"{global_step:,} agent steps, {gradient_steps:,} gradient steps, {target_updates:,} target updates "
        f"in {time.time() - start_time:.0f} s"
    )
    if args.save_model:
        save_model(q_network, args, run_name, envs.num_actions)
        final_evaluation(
            lambda x: q_network.q_values(x, noise=False), args, run_name, writer, device, RELAUNCH, note=" (noise off)"
        )
    writer.close()


# ==================================================================================================
# Machinery from here on: what the algorithm needs to run, not to be understood. First the replay memory.
# ==================================================================================================


def available_memory() -> int | None:
    """Bytes this process may still allocate: MemAvailable, lowered to a cgroup limit; None when unknown."""
    try:
        with open("/proc/meminfo") as f:
            available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError):
        return None
    for limit_file, usage_file in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            with open(limit_file) as f, open(usage_file) as g:
                limit, usage = f.read().strip(), int(g.read())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 1 << 60:
            available = min(available, int(limit) - usage)
        break
    return available


def replay_bytes(capacity: int, frame_shape, frame_dtype) -> int:
    """The memory a PrioritizedReplay of `capacity` frames allocates (frames, per-slot arrays, two trees)."""
    per_slot = int(np.prod(frame_shape)) * np.dtype(frame_dtype).itemsize + 8 + 4 + 3 + 4 + 4 + 1
    return capacity * per_slot + 2 * 2 * SumTree.leaves_for(capacity) * 8


def check_replay_fits(capacity: int, frame_shape, frame_dtype, reserve: int = 1 << 30):
    """Exit with needed vs available memory when the replay memory (plus `reserve` for the rest) does not fit."""
    needed, available = replay_bytes(capacity, frame_shape, frame_dtype), available_memory()
    if available is not None and needed + reserve > available:
        raise SystemExit(
            f"error: a replay memory of {capacity:,} frames of shape {tuple(frame_shape)} needs "
            f"{needed / 2**30:.1f} GiB plus {reserve / 2**30:.0f} GiB to spare, but only "
            f"{available / 2**30:.1f} GiB is available; lower --buffer-size."
        )


class SumTree:
    """Sums and minima of non-negative priorities over `size` leaves, in numpy.

    A binary heap in arrays (root at 1, leaves at [leaves, 2 * leaves)); batched updates and descents
    loop over the tree's depth only, never over the items. The minimum skips zero priorities (empty slots).
    """

    @staticmethod
    def leaves_for(size: int) -> int:
        return 1 << max(size - 1, 1).bit_length()

    def __init__(self, size: int):
        self.size = size
        self.leaves = self.leaves_for(size)
        self.depth = self.leaves.bit_length() - 1
        self.sum = np.zeros(2 * self.leaves)
        self.min = np.full(2 * self.leaves, np.inf)

    def total(self) -> float:
        return float(self.sum[1])

    def min_positive(self) -> float:
        return float(self.min[1])

    def get(self, indices: np.ndarray) -> np.ndarray:
        return self.sum[self.leaves + np.asarray(indices)]

    def update(self, indices: np.ndarray, values: np.ndarray):
        nodes = np.asarray(indices, dtype=np.int64) + self.leaves
        values = np.broadcast_to(np.asarray(values, dtype=np.float64), nodes.shape)
        self.sum[nodes] = values
        self.min[nodes] = np.where(values > 0, values, np.inf)
        nodes = np.unique(nodes >> 1)
        for _ in range(self.depth):
            self.sum[nodes] = self.sum[2 * nodes] + self.sum[2 * nodes + 1]
            self.min[nodes] = np.minimum(self.min[2 * nodes], self.min[2 * nodes + 1])
            nodes = np.unique(nodes >> 1)

    def stratified(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """batch_size leaves drawn in proportion to their priorities, one in each of batch_size equal slices
        of the total (stratified sampling, as in Schaul et al., 2016), in one vectorised descent."""
        total = self.total()
        mass = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        return self.find(np.minimum(mass, total))

    def find(self, mass: np.ndarray) -> np.ndarray:
        """The leaves at which the cumulative sums reach `mass` (values in [0, total]), all in one descent;
        a child of zero sum is never entered, so rounding cannot land on an empty leaf."""
        mass = np.array(mass, dtype=np.float64)
        nodes = np.ones(mass.shape, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * nodes
            left_sum, right_sum = self.sum[left], self.sum[left + 1]
            right = np.where(left_sum > 0, (mass > left_sum) & (right_sum > 0), True)
            mass = np.where(right, mass - left_sum, mass)
            nodes = left + right
        return nodes - self.leaves


class PrioritizedReplay:
    """Prioritized n-step replay of single frames, one ring per env.

    Every slot of env e's ring holds the newest frame of one observation (the whole observation for
    vector envs). A transition's slot t holds the observation o_t at which action a_t was taken, a_t, the
    reward r_t and whether the step ended the episode. When an env is reset (a game over or a truncation,
    not a life loss: ale-py keeps playing after a life loss, so the next observation is the real one),
    the real last observation of the game no longer follows in the ring, so its newest frame gets a slot of
    its own right after the last transition: the bootstrap observation of a truncated episode's last
    transitions. Those slots are never sampled.

    Stacks are rebuilt from the ring: frame k of the stack of slot t is slot t - 3 + k, or zeros where that
    is before the game's first observation. That is what ale-py's AtariVectorEnv stacks hold after a reset
    (three zero frames and the first frame); it does not clear them at a life loss, so neither does this.

    n-step returns stop at the first episode end (life loss, game over or truncation), so none crosses an
    episode boundary: G = sum_{k<m} gamma^k r_{t+k}, m = min(n, steps to the end), bootstrapped with
    gamma^m from o_{t+m} unless the episode terminated within the window (discount 0). A transition enters
    the sum tree (at the maximum priority so far) once its window is complete: n steps later, or at its
    episode's end, so the last n - 1 transitions of every episode are kept with their shorter returns.
    Writing a slot removes the transition it held and the stack - 1 after it (their stacks read it).
    """

    def __init__(
        self,
        num_envs: int,
        capacity: int,
        frame_shape,
        frame_dtype,
        stack: int,
        n_step: int,
        gamma: float,
        alpha: float,
        eps: float,
        seed: int = 0,
    ):
        self.num_envs, self.ring = num_envs, capacity // num_envs
        self.frame_shape, self.stack, self.n_step = tuple(frame_shape), stack, n_step
        self.alpha, self.eps = alpha, eps
        if self.ring < n_step + stack + 2:
            raise SystemExit(
                f"error: --buffer-size {capacity} gives each of the {num_envs} envs {self.ring} slots; "
                f"at least {n_step + stack + 2} are needed."
            )
        check_replay_fits(num_envs * self.ring, frame_shape, frame_dtype)
        shape = (num_envs, self.ring)
        self.frames = np.zeros(shape + self.frame_shape, dtype=frame_dtype)
        self.actions = np.zeros(shape, dtype=np.int64)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=bool)
        self.done = np.zeros(shape, dtype=bool)
        self.history = np.zeros(shape, dtype=np.uint8)  # earlier frames of the same game in the stack (< stack)
        self.returns = np.zeros(shape, dtype=np.float32)
        self.discounts = np.zeros(shape, dtype=np.float32)
        self.horizon = np.zeros(shape, dtype=np.uint8)  # m: the bootstrap observation is in slot t + m
        self.tree = SumTree(num_envs * self.ring)
        self.max_priority = 1.0
        self.gamma_powers = gamma ** np.arange(n_step + 1)
        self.pos = np.zeros(num_envs, dtype=np.int64)
        self.next_history = np.zeros(num_envs, dtype=np.int64)
        self.pending = np.zeros(num_envs, dtype=np.int64)  # transitions of the running episode not yet sampleable
        self.rng = np.random.default_rng(seed)
        self._envs = np.arange(num_envs)
        self._pending_update = None

    # Everything a checkpoint needs for an exact resume (with the trees' arrays, max_priority and rng).
    STATE = (
        "frames",
        "actions",
        "rewards",
        "terminated",
        "done",
        "history",
        "returns",
        "discounts",
        "horizon",
        "pos",
        "next_history",
        "pending",
    )

    def state(self) -> dict:
        """What a checkpoint keeps: the arrays as tensors sharing their memory (torch.save writes them without a
        copy, and --eval-model maps them instead of reading them), the tree and the sampler's state."""
        self.flush()
        return {name: torch.from_numpy(getattr(self, name)) for name in self.STATE} | {
            "tree_sum": torch.from_numpy(self.tree.sum),
            "tree_min": torch.from_numpy(self.tree.min),
            "max_priority": self.max_priority,
            "rng": self.rng.bit_generator.state,
        }

    def load_state(self, state: dict):
        for name in self.STATE:  # numpy arrays in checkpoints written before 2026-12-24, tensors since
            getattr(self, name)[...] = np.asarray(state[name])
        self.tree.sum[...], self.tree.min[...] = np.asarray(state["tree_sum"]), np.asarray(state["tree_min"])
        self.max_priority = state["max_priority"]
        self.rng.bit_generator.state = state["rng"]

    def start_new_episodes(self):
        """Every env starts a new game (fresh Atari games after a resume): the running episodes' last
        transitions, whose windows can no longer complete, stay out of the tree."""
        self.pending[:] = 0
        self.next_history[:] = 0

    def sampleable(self) -> np.ndarray:
        """The tree indices (env * ring + slot) of every transition a sample can draw."""
        return np.flatnonzero(self.tree.get(np.arange(self.tree.size)) > 0)

    def __len__(self) -> int:
        """The number of sampleable transitions."""
        return int(np.count_nonzero(self.tree.sum[self.tree.leaves : self.tree.leaves + self.tree.size]))

    def _newest(self, obs: np.ndarray) -> np.ndarray:
        return obs[:, -1] if self.stack > 1 else obs

    def _write(self, envs: np.ndarray, slots: np.ndarray, frames: np.ndarray):
        self.frames[envs, slots] = frames
        self.history[envs, slots] = self.next_history[envs]
        self.next_history[envs] = np.minimum(self.next_history[envs] + 1, self.stack - 1)

    def add(self, obs, actions, rewards, terminated, truncated, final_obs, reset):
        """One vector step of every env: the observations the actions were taken at, the rewards, the end
        flags, the real next observations (read only where `reset`) and which envs were reset."""
        self.flush()
        envs, ring, reset = self._envs, self.ring, np.asarray(reset, dtype=bool)
        slots = self.pos
        self._write(envs, slots, self._newest(obs))
        self.actions[envs, slots] = actions
        self.rewards[envs, slots] = rewards
        self.terminated[envs, slots] = terminated
        done = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        self.done[envs, slots] = done
        written_envs, written_slots = [envs], [slots]
        resets = np.flatnonzero(reset)
        if resets.size:  # the real last frame of each ended game, in the slot after its last transition
            final_slots = (slots[resets] + 1) % ring
            self._write(resets, final_slots, self._newest(final_obs[resets]))
            self.done[resets, final_slots] = True
            self.next_history[resets] = 0
            written_envs.append(resets)
            written_slots.append(final_slots)
        self.pos = (slots + 1 + reset) % ring

        # Transitions whose window is complete: the one n steps back, or the whole rest of an ended episode.
        self.pending += 1
        counts = np.where(done, self.pending, self.pending > self.n_step)
        first = np.where(done, slots - self.pending + 1, slots - self.n_step)
        self.pending = np.where(done, 0, np.minimum(self.pending, self.n_step))
        ready_envs = np.repeat(envs, counts)
        ready_slots = (np.repeat(first - np.cumsum(counts) + counts, counts) + np.arange(ready_envs.size)) % ring
        self._complete(ready_envs, ready_slots)

        written_envs, written_slots = np.concatenate(written_envs), np.concatenate(written_slots)
        removed = (written_envs[:, None] * ring + (written_slots[:, None] + np.arange(self.stack)) % ring).ravel()
        ready = ready_envs * ring + ready_slots
        removed = np.setdiff1d(removed, ready)
        self.tree.update(
            np.concatenate([removed, ready]),
            np.concatenate([np.zeros(removed.size), np.full(ready.size, self.max_priority**self.alpha)]),
        )

    def _complete(self, envs: np.ndarray, slots: np.ndarray):
        """n-step return, discount and horizon of the transitions at (envs, slots)."""
        ret = np.zeros(envs.size)
        alive = np.ones(envs.size, dtype=bool)
        terminated = np.zeros(envs.size, dtype=bool)
        horizon = np.zeros(envs.size, dtype=np.int64)
        for k in range(self.n_step):
            s = (slots + k) % self.ring
            ret += np.where(alive, self.gamma_powers[k] * self.rewards[envs, s], 0.0)
            horizon += alive
            terminated |= alive & self.terminated[envs, s]
            alive &= ~self.done[envs, s]
        self.returns[envs, slots] = ret
        self.discounts[envs, slots] = np.where(terminated, 0.0, self.gamma_powers[horizon])
        self.horizon[envs, slots] = horizon

    def stacks(self, envs: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """The observations of slots (envs, slots): stacks rebuilt from the ring (zeros before a game's start)."""
        if self.stack == 1:
            return self.frames[envs, slots]
        back = np.arange(self.stack - 1, -1, -1)
        out = self.frames[envs[:, None], (slots[:, None] - back) % self.ring]
        out[back > self.history[envs, slots][:, None]] = 0
        return out

    def sample(self, batch_size: int, beta: float, weight_norm: Literal["batch", "buffer"] = "batch") -> dict:
        """A batch drawn with probability proportional to the priorities, one draw in each of batch_size
        equal slices of the total (stratified), and importance weights (N P(i))^-beta normalised by the
        largest weight in the batch (weight_norm "batch", CleanRL's: (p_min_batch / p_i)^beta, the largest is 1)
        or by the largest possible one, that of the smallest priority in the memory ("buffer", openai-baselines':
        (p_min / p_i)^beta)."""
        if weight_norm not in ("batch", "buffer"):
            raise ValueError(f"weight_norm must be 'batch' or 'buffer', got {weight_norm!r}")
        self.flush()
        indices = self.tree.stratified(batch_size, self.rng)
        priorities = self.tree.get(indices)
        smallest = priorities.min() if weight_norm == "batch" else self.tree.min_positive()
        envs, slots = np.divmod(indices, self.ring)
        next_slots = (slots + self.horizon[envs, slots]) % self.ring
        return dict(
            obs=self.stacks(envs, slots),
            actions=self.actions[envs, slots],
            returns=self.returns[envs, slots],
            discounts=self.discounts[envs, slots],
            next_obs=self.stacks(envs, next_slots),
            weights=((smallest / priorities) ** beta).astype(np.float32),
            indices=indices,
        )

    def update_priorities(self, indices: np.ndarray, losses: torch.Tensor | np.ndarray):
        """New priorities (|loss| + eps)^alpha. A GPU tensor is copied without waiting; the update is applied
        before the next add or sample (by then acting has usually synchronised anyway)."""
        event = None
        if isinstance(losses, torch.Tensor):
            losses = losses.detach()
            if losses.is_cuda:
                losses = losses.to("cpu", non_blocking=True)
                event = torch.cuda.Event()
                event.record()
        self.flush()
        self._pending_update = (indices, losses, event)

    def flush(self):
        if self._pending_update is None:
            return
        indices, losses, event = self._pending_update
        self._pending_update = None
        if event is not None:
            event.synchronize()
        losses = losses.numpy() if isinstance(losses, torch.Tensor) else np.asarray(losses)
        priorities = np.abs(losses.astype(np.float64)) + self.eps
        finite = np.isfinite(priorities)  # a diverged loss must not break the tree before the run stops
        if finite.any():
            self.max_priority = max(self.max_priority, float(priorities[finite].max()))
            self.tree.update(np.asarray(indices)[finite], priorities[finite] ** self.alpha)


# ==================================================================================================
# Environments: ale-py's C++ vector env for Atari, gymnasium's vector API for everything else.
# ==================================================================================================

ATARI_SETTINGS = dict(
    frameskip=4,
    maxpool=True,  # max over the last two frames of each skip
    grayscale=True,
    img_height=84,
    img_width=84,
    stack_num=4,
    noop_max=30,
    use_fire_reset=True,
    repeat_action_probability=0.0,
    full_action_space=False,
    max_num_frames_per_episode=108_000,  # 27,000 agent steps
    reward_clipping=False,  # raw rewards, so whole-game scores can be logged; training clips them
    episodic_life=False,  # ale-py's episodic_life restarts the whole game at a life loss
)


def atari_rom(env_id: str) -> str | None:
    """The ale-py ROM name for `Pong-v5` / `ALE/Pong-v5` (`pong`), or None when env_id names no Atari game."""
    from ale_py import roms

    match = re.fullmatch(r"(?:ALE/)?([A-Za-z]+)-v5", env_id)
    if match is None:
        return None
    rom = re.sub(r"(?<!^)(?=[A-Z])", "_", match.group(1)).lower()
    return rom if rom in roms.get_all_rom_ids() else None


def check_env_id(env_id: str) -> str | None:
    """Returns the Atari ROM name (None for a gymnasium id); exits with close matches for an unknown id."""
    rom = atari_rom(env_id)
    if rom is not None or env_id in gym.registry:
        return rom
    from ale_py import roms

    atari_ids = ["".join(part.title() for part in r.split("_")) + "-v5" for r in roms.get_all_rom_ids()]
    close = difflib.get_close_matches(env_id.removeprefix("ALE/"), atari_ids + list(gym.registry), n=3, cutoff=0.6)
    hint = f" Did you mean {', '.join(close)}?" if close else " Use an Atari game as `Pong-v5` or a gymnasium id."
    raise SystemExit(f"error: unknown env id {env_id!r}.{hint}")


# ale-py 0.11.0's vector env has no autoreset_mode (and ignores seed 0), 0.12.0 was withdrawn (no ROMs in
# its wheels), and before 0.12.1 partial resets can hang; 0.12.1 is the release these scripts are tested with.
ALE_PY_TESTED = ((0, 12, 1), (0, 13))


def check_ale_py(version: str):
    """Refuses, in one line, an ale-py older than the tested release; a newer one gets a warning."""
    numbers = tuple(int(part) for part in re.findall(r"\d+", version)[:3])
    low, high = ALE_PY_TESTED
    if numbers < low:
        raise SystemExit(
            f"error: ale-py {version} is older than {'.'.join(map(str, low))}, the release these scripts are tested "
            "with (0.11.0 lacks autoreset_mode, 0.12.0 has no ROMs): pip install -r requirements.txt"
        )
    if numbers >= high:
        print(
            f"warning: ale-py {version} is newer than the 0.12 releases these scripts are tested with", file=sys.stderr
        )


def env_options(args) -> dict:
    """The flags of a run's args that VecEnv takes: sticky actions, the action set, ale-py's threads."""
    return dict(
        repeat_action_probability=args.repeat_action_probability,
        full_action_space=args.full_action_space,
        num_threads=args.env_threads,
    )


class VecEnv:
    """Vectorised envs with one interface over ale-py's AtariVectorEnv and gymnasium's vector envs.

    Envs reset in the same step in which they end (so `obs` after a done is the first of the next
    episode, and the real last observation is returned separately). On Atari, a life loss ends the
    training episode when `life_loss` is set, while scores and lengths are counted over whole games.
    After a life loss the env plays the steps the reference plays inside its reset: its next actions
    are replaced by those presses, whatever the agent chose, and step returns the actions executed (so
    transitions record them). `relaunch="envpool"` presses FIRE in games with FIRE and NOOP in the
    others (envpool's per-life reset); "cleanrl" presses NOOP, then FIRE and action 2 where the game
    has FIRE (CleanRL's EpisodicLifeEnv + FireResetEnv). A life lost during these presses is absorbed
    as the references' resets absorb it: no done, and for CleanRL one more NOOP after a lost FIRE or 2.
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        seed: int,
        life_loss: bool = True,
        relaunch: Literal["envpool", "cleanrl"] = "envpool",
        repeat_action_probability: float = 0.0,
        full_action_space: bool = False,
        num_threads: int = 0,
    ):
        rom = check_env_id(env_id)
        self.is_atari = rom is not None
        self.seed = seed
        self.relaunch_actions = np.zeros(0, dtype=np.int64)
        self.relaunch = relaunch
        self.settings = ATARI_SETTINGS | dict(
            repeat_action_probability=repeat_action_probability, full_action_space=full_action_space
        )
        if self.is_atari:
            import ale_py
            from ale_py import Action, ALEInterface, LoggerMode
            from ale_py.vector_env import AtariVectorEnv

            check_ale_py(ale_py.__version__)
            ALEInterface.setLoggerMode(LoggerMode.Error)
            self.envs = AtariVectorEnv(
                rom,
                num_envs,
                life_loss_info=life_loss,
                autoreset_mode="SameStep",
                num_threads=min(num_threads or usable_cpus(), num_envs),  # ale-py's 0 means one per core of the node
                **self.settings,
            )
            minimal_actions = list(self.envs.ale.get_action_set())  # the game's action set (all 18 if full)
            # envpool's Reset after a life loss (atari_env.h:168-199) acts 1-30 NOOP frames, or 0-29 and one FIRE
            # frame, in one step; one 4-frame step of NOOP or FIRE is the nearest a frameskip-4 vector env
            # can play. CleanRL's EpisodicLifeEnv.reset steps NOOP once; FireResetEnv.reset then steps FIRE, 2.
            if Action.FIRE in minimal_actions:
                fire = minimal_actions.index(Action.FIRE)
                self.relaunch_actions = np.array([fire] if relaunch == "envpool" else [0, fire, 2])
            else:
                self.relaunch_actions = np.array([0])
        else:
            self.envs = gym.make_vec(
                env_id,
                num_envs,
                vectorization_mode="sync",
                vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
            )
        if not isinstance(self.envs.single_action_space, gym.spaces.Discrete):
            space = self.envs.single_action_space
            self.envs.close()
            raise SystemExit(
                f"error: {env_id} has a {type(space).__name__} action space; Q-learning needs Discrete actions."
            )
        self.num_envs = num_envs
        self.single_observation_space = self.envs.single_observation_space
        self.num_actions = int(self.envs.single_action_space.n)
        self.game_return = np.zeros(num_envs, dtype=np.float64)
        self.game_length = np.zeros(num_envs, dtype=np.int64)
        # each env's relaunch presses still to play, the next in column 0 (-1: none; gymnasium envs have none)
        self.presses = np.full((num_envs, max(len(self.relaunch_actions), 1)), -1)

    def reset(self) -> np.ndarray:
        obs, info = self.envs.reset(seed=self.seed)
        self.lives, self.episode_frame = info.get("lives"), info.get("episode_frame_number")
        self.game_return[:] = 0
        self.game_length[:] = 0
        self.presses[:] = -1
        return obs

    def step(self, actions: np.ndarray):
        """Returns obs, raw reward, terminated, truncated, final_obs, the games that ended and the actions executed.

        final_obs is the real observation after this step (obs, with the last observations of the envs
        whose game ended put back in place of their reset frames), for algorithms that bootstrap from it;
        `ended` is (env indices, scores, lengths); the actions executed are `actions` with the relaunch
        actions in place of the choices of the envs relaunching after a life loss.
        """
        relaunching = self.presses[:, 0] >= 0
        if relaunching.any():
            actions = actions.copy()
            actions[relaunching] = self.presses[relaunching, 0]
        obs, reward, terminated, truncated, info = self.envs.step(actions)
        self.game_return += reward
        self.game_length += 1
        if self.is_atari:
            # A step plays `frameskip` frames of a game, so an episode frame count that moved by anything
            # else belongs to a new game (the lives counter cannot tell: bonus lives can mask a game over).
            frame = info["episode_frame_number"]
            game_over = (terminated | truncated) & (frame != self.episode_frame + ATARI_SETTINGS["frameskip"])
            # A counter that drops to 0 leaves the last life in play (BankHeist, Atlantis): the references count a
            # lost life only while lives stay above 0 (EpisodicLifeEnv.step, atari_env.h:228), as ale-py does.
            life_lost = (info["lives"] < self.lives) & (info["lives"] > 0) & ~game_over
            # The references play the presses inside their reset, which no lost life ends: envpool's Reset
            # checks no lives (atari_env.h:168-199), CleanRL's NOOP steps past EpisodicLifeEnv, and a life lost
            # on its FIRE or 2 makes FireResetEnv call EpisodicLifeEnv.reset, one more NOOP (stable-baselines3
            # atari_wrappers.py:87-95, 142-153). A game that ends during the presses still ends here.
            absorbed = life_lost & relaunching
            terminated = terminated & ~absorbed
            once_more = absorbed & (self.presses[:, 0] > 0) & (self.relaunch == "cleanrl")
            advance = relaunching & ~once_more
            self.presses[advance] = np.roll(self.presses[advance], -1, axis=1)
            self.presses[advance, -1] = -1
            self.presses[once_more, 0] = 0
            self.presses[game_over] = -1
            self.presses[life_lost & ~relaunching] = self.relaunch_actions
            self.lives, self.episode_frame = info["lives"], frame
        else:
            game_over = terminated | truncated
        final_obs = obs
        if game_over.any():
            # Only envs that reset hold their last observation apart: after a life loss the game goes on
            # in obs (and ale-py's final_obs for such an env is stale).
            final_obs = obs.copy()
            if self.is_atari:
                final_obs[game_over] = info["final_obs"][game_over]
            else:
                final_obs[game_over] = np.stack(info["final_obs"][game_over])
        ended = np.flatnonzero(game_over)
        scores, lengths = self.game_return[ended].copy(), self.game_length[ended].copy()
        self.game_return[ended] = 0
        self.game_length[ended] = 0
        return obs, reward, terminated, truncated, final_obs, (ended, scores, lengths), actions

    def get_state(self) -> bytes | None:
        """The envs mid-game, for checkpoints; None where they cannot be saved (ale-py's C++ envs)."""
        if self.is_atari:
            return None
        try:
            return pickle.dumps((self.envs.envs, self.game_return, self.game_length))
        except Exception:
            return None

    def set_state(self, state: bytes):
        self.envs.envs, self.game_return, self.game_length = pickle.loads(state)

    def close(self):
        self.envs.close()


# ==================================================================================================
# The baseline encoders (--encoder nature, impala; MLPs on vector observations) and the encoder switch.
# ==================================================================================================


class NatureEncoder(nn.Module):
    """The Nature CNN: 3 VALID convs (8/4, 4/2, 3/1) with ReLU, flatten, Linear 512, ReLU.

    With layer_norm (PQN's baseline) every conv and the 512 layer get a LayerNorm (over channels at each
    pixel, and over the 512 features) and he-normal init; without it, it is CleanRL's DQN-family network
    as it is: no normalization, PyTorch's default init.
    """

    def __init__(self, obs_shape, layer_norm: bool = True):
        super().__init__()
        self.layer_norm = layer_norm
        layers = []
        for in_channels, out_channels, kernel, stride in ((obs_shape[0], 32, 8, 4), (32, 64, 4, 2), (64, 64, 3, 1)):
            layers += [nn.Conv2d(in_channels, out_channels, kernel, stride)]
            layers += [ChannelLayerNorm(out_channels), nn.ReLU()] if layer_norm else [nn.ReLU()]
        self.convs = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, *obs_shape)).shape[1]
        self.head = nn.Sequential(
            nn.Linear(flat, 512), *([nn.LayerNorm(512, eps=1e-6)] if layer_norm else []), nn.ReLU()
        )
        if layer_norm:
            for module in self.modules():
                if isinstance(module, (nn.Conv2d, nn.Linear)):
                    variance_scaling_(module.weight, 2.0, "fan_in")
                    nn.init.zeros_(module.bias)
        self.out_features = 512

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x.float() / 255.0).contiguous(memory_format=torch.channels_last)
        return self.head(self.convs(x))


class ImpalaEncoder(nn.Module):
    """Impala ResNet-15: 5 stages of conv 3x3, max-pool 3x3/2 SAME and two residual blocks; Linear 256, ReLU."""

    def __init__(self, obs_shape, channels=(16, 32, 32, 64, 64)):
        super().__init__()
        self.stages = nn.ModuleList()
        in_channels = obs_shape[0]
        for out_channels in channels:
            self.stages.append(
                nn.ModuleDict(
                    dict(
                        conv=nn.Conv2d(in_channels, out_channels, 3, padding=1),
                        res=nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in range(4)),
                    )
                )
            )
            in_channels = out_channels
        with torch.no_grad():
            flat = self._torso(torch.zeros(1, *obs_shape)).shape[1]
        self.fc = nn.Linear(flat, 256)
        # The authors' flax ResNet-15 (purejaxql networks.py, ConvSequence/ResidualBlock/QNetwork_Impala) sets no
        # kernel_init, so flax's defaults apply: truncated lecun normal kernels and zero biases.
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                variance_scaling_(module.weight, 1.0, "fan_in")
                nn.init.zeros_(module.bias)
        self.out_features = 256

    def _torso(self, x: torch.Tensor) -> torch.Tensor:
        for stage in self.stages:
            x = stage["conv"](x)
            x = F.max_pool2d(pad_same(x, 3, 2, float("-inf")), 3, 2)
            for first, second in zip(stage["res"][0::2], stage["res"][1::2]):
                x = x + second(F.relu(first(F.relu(x))))
        return torch.flatten(F.relu(x), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x.float() / 255.0).contiguous(memory_format=torch.channels_last)
        return F.relu(self.fc(self._torso(x)))


class MLPEncoder(nn.Module):
    """For vector observations: 2 x 256 layers, each GELU(LN(x W1)) * GELU(LN(x W2)) (a Hadamax block
    without conv and pooling) or, with hadamard=False, act(LN(x W)) as in PQN's MLP."""

    def __init__(self, obs_dim, hadamard=True, activation="gelu", hidden=256, layers=2):
        super().__init__()
        branches = 2 if hadamard else 1
        self.layers = nn.ModuleList()
        for i in range(layers):
            self.layers.append(
                nn.ModuleList(
                    nn.Sequential(nn.Linear(obs_dim if i == 0 else hidden, hidden), nn.LayerNorm(hidden, eps=1e-6))
                    for _ in range(branches)
                )
            )
        for module in self.modules():
            if isinstance(module, nn.Linear):
                variance_scaling_(module.weight, 2.0, "fan_in")
                nn.init.zeros_(module.bias)
        self.act = nn.GELU(approximate="tanh") if activation == "gelu" else nn.ReLU()
        self.out_features = hidden

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float()
        for branches in self.layers:
            out = None
            for branch in branches:
                h = self.act(branch(x))
                out = h if out is None else out * h
            x = out
        return x


def make_encoder(
    obs_shape, encoder="hadamax", hadamard=True, maxpool=True, activation="gelu", depth=3, nature_layer_norm=True
) -> nn.Module:
    """The encoder named by the args: images (C, H, W) get a CNN, flat vectors the MLP counterpart.
    nature_layer_norm picks the Nature CNN of the script's reference: PQN's (True) or CleanRL's (False)."""
    if len(obs_shape) == 3:
        if encoder == "hadamax":
            return Hadamax(obs_shape, hadamard=hadamard, maxpool=maxpool, activation=activation, depth=depth)
        return NatureEncoder(obs_shape, nature_layer_norm) if encoder == "nature" else ImpalaEncoder(obs_shape)
    if len(obs_shape) != 1:
        raise SystemExit(f"error: observations of shape {tuple(obs_shape)} are neither images (C, H, W) nor vectors.")
    if encoder == "impala":
        raise SystemExit("error: --encoder impala needs image observations; use hadamax or nature.")
    if encoder == "nature":  # PQN's LayerNorm + ReLU MLP
        return MLPEncoder(obs_shape[0], hadamard=False, activation="relu")
    return MLPEncoder(obs_shape[0], hadamard=hadamard, activation=activation)


# ==================================================================================================
# Run setup: refusals of bad flags, threads and memory, device and precision, the run's logs.
# ==================================================================================================


def check_args(args: Args):
    """Refuse settings that cannot work before any env or network is built."""
    check_shared_args(args)
    for name in (
        "total_timesteps",
        "num_envs",
        "buffer_size",
        "batch_size",
        "learning_starts",
        "train_frequency",
        "target_network_frequency",
        "n_step",
        "eval_episodes",
    ):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}.")
    if args.num_eval_envs < 0 or args.checkpoint_every < 0:
        raise SystemExit("error: --num-eval-envs and --checkpoint-every must be 0 or more.")
    if args.representation_every <= 0:
        raise SystemExit(f"error: --representation-every must be positive, got {args.representation_every}.")
    if args.n_atoms < 2:
        raise SystemExit(f"error: --n-atoms must be at least 2, got {args.n_atoms}.")
    if not args.v_min < args.v_max:
        raise SystemExit(f"error: --v-min {args.v_min} must be less than --v-max {args.v_max}.")
    if args.learning_starts < args.batch_size:
        raise SystemExit(
            f"error: --learning-starts {args.learning_starts} is less than --batch-size {args.batch_size}."
        )
    if args.n_step > 255:
        raise SystemExit(f"error: --n-step must be at most 255, got {args.n_step}.")
    if not 0.0 <= args.gamma <= 1.0 or not 0.0 < args.tau <= 1.0:
        raise SystemExit("error: --gamma must lie in [0, 1] and --tau in (0, 1].")
    if args.prioritized_replay_alpha < 0 or not 0.0 <= args.prioritized_replay_beta <= 1.0:
        raise SystemExit("error: --prioritized-replay-alpha must be 0 or more and --prioritized-replay-beta in [0, 1].")
    if args.prioritized_replay_eps <= 0:
        raise SystemExit(f"error: --prioritized-replay-eps must be positive, got {args.prioritized_replay_eps}.")
    if args.learning_rate <= 0 or args.adam_eps <= 0 or args.noisy_sigma0 < 0:
        raise SystemExit("error: --learning-rate and --adam-eps must be positive and --noisy-sigma0 0 or more.")
    ring = args.buffer_size // args.num_envs
    if ring < args.n_step + 6:
        raise SystemExit(
            f"error: --buffer-size {args.buffer_size} gives each of the {args.num_envs} envs {ring} slots; "
            f"at least {args.n_step + 6} are needed."
        )
    if check_env_id(args.env_id) is not None:  # Atari frames: uint8 84x84 (other envs are checked once built)
        check_replay_fits(args.num_envs * ring, (84, 84), np.uint8)


def check_shared_args(args) -> None:
    """Refuse, in one line, flags that every script shares and that cannot work together."""
    # The ablation switches shape Hadamax alone: refused with another encoder instead of being ignored.
    changed = [
        flag
        for flag, is_default in (
            ("--no-hadamard", args.hadamard),
            ("--no-maxpool", args.maxpool),
            (f"--activation {args.activation}", args.activation == "gelu"),
            (f"--depth {args.depth}", args.depth == 3),
        )
        if not is_default
    ]
    if args.encoder != "hadamax" and changed:
        raise SystemExit(
            f"error: {', '.join(changed)} changes the Hadamax encoder only; drop it or use --encoder hadamax."
        )
    if not 0.0 <= args.eval_epsilon <= 1.0:
        raise SystemExit(f"error: --eval-epsilon must lie in [0, 1], got {args.eval_epsilon}.")
    if not 0.0 <= args.repeat_action_probability <= 1.0:
        raise SystemExit(
            f"error: --repeat-action-probability must lie in [0, 1], got {args.repeat_action_probability}."
        )
    if (args.repeat_action_probability or args.full_action_space) and atari_rom(args.env_id) is None:
        raise SystemExit(
            f"error: --repeat-action-probability and --full-action-space set ale-py's Atari envs; {args.env_id} "
            "is not an Atari game."
        )
    if args.env_threads < 0:
        raise SystemExit(f"error: --env-threads must be 0 (one per CPU) or more, got {args.env_threads}.")
    if args.capture_video and args.repeat_action_probability:
        raise SystemExit(
            "error: --capture-video replays the scored game in a second emulator, which cannot repeat the sticky "
            "actions' random draws; record with --repeat-action-probability 0."
        )
    if args.capture_video and not (args.save_model or args.eval_model):
        raise SystemExit(
            "error: --capture-video records the final evaluation, which --save-model runs; add --save-model "
            "(or evaluate a saved model with --eval-model)."
        )
    if args.capture_video:
        try:
            import moviepy  # noqa: F401
        except ImportError:
            raise SystemExit("error: --capture-video needs moviepy: pip install moviepy")


def tune_malloc():
    """Stop glibc from returning large blocks to the OS: the eager network allocates and frees
    tens of MB per layer, and page faults on fresh memory dominate the CPU profile otherwise."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL("libc.so.6")
        except OSError:
            return
        M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
        libc.mallopt(M_MMAP_MAX, 0)
        libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)


def pick_device(cuda: bool) -> torch.device:
    if cuda and not torch.cuda.is_available():
        print(
            "warning: --cuda is set but no GPU is visible; running on the CPU (--no-cuda silences this)",
            file=sys.stderr,
        )
    return torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")


def set_precision(precision: str, device: torch.device, deterministic: bool) -> str:
    """Sets the float32 math of matmuls and convolutions and how cuDNN picks its convolution algorithms;
    returns how the network computes, for the log.

    On a GPU, tf32 and bf16 allow TensorFloat-32 (what JAX/XLA, which the paper's PQN ran on, uses by default
    on A100-class GPUs), and fp32 asks for strict IEEE fp32. The CPU has no TF32: fp32 and tf32 are the same.
    cuDNN times its algorithms for each new conv shape and keeps the fastest (cudnn.benchmark; convolutions,
    8x8 stride-1 ones at 84x84 first, are nearly all of Hadamax's FLOPs) unless `deterministic`: the
    timings can pick another algorithm, with other rounding or atomics, in another run.
    """
    torch.backends.cudnn.deterministic = deterministic
    torch.backends.cudnn.benchmark = device.type == "cuda" and not deterministic
    if device.type == "cuda":
        mode = "ieee" if precision == "fp32" else "tf32"
        torch.backends.cuda.matmul.fp32_precision = mode
        torch.backends.cudnn.conv.fp32_precision = mode
        float32 = "TF32 matmuls and convolutions" if mode == "tf32" else "strict IEEE fp32"
        float32 += ", deterministic cuDNN" if deterministic else ", cuDNN autotuned (cudnn.benchmark)"
    else:
        float32 = "fp32 (no TF32 on the CPU)"
        if precision == "bf16" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            print(
                "warning: --precision bf16 on a CPU without bf16 instructions (AVX512-BF16 or AMX): oneDNN "
                "emulates bf16, and a run is several times slower than in fp32 here",
                file=sys.stderr,
            )
    return f"{float32}, network under bf16 autocast" if precision == "bf16" else float32


def open_run_logs(args, run_name: str, resumed_step: int | None = None, wandb_id: str | None = None) -> SummaryWriter:
    """The run's logs: a W&B run with --track, TensorBoard's writer on runs/{run_name}, and for a new run its
    hyperparameters and runs/{run_name}/args.json. A resumed run keeps its folder and drops the events the killed
    run logged after its checkpoint's step (purge_step): those up to it were flushed before the checkpoint was
    written, so the curves go on without a gap or a repeat. With the checkpoint's wandb_id it continues the same
    W&B run. Every start (new or resumed) adds its provenance() to runs/{run_name}/provenance.jsonl."""
    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            save_code=True,
            id=wandb_id,
            resume="allow",  # a new id starts a run; a resumed run's id continues it (a Slurm requeue too)
        )
    writer = SummaryWriter(f"runs/{run_name}", purge_step=None if resumed_step is None else resumed_step + 1)
    origin = provenance()
    if resumed_step is None:
        table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        with open(f"runs/{run_name}/args.json", "w") as f:
            json.dump(asdict(args) | {"script": os.path.basename(__file__), "provenance": origin}, f, indent=2)
    with open(f"runs/{run_name}/provenance.jsonl", "a") as f:
        start = {"step": resumed_step or 0, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        f.write(json.dumps(start | origin) + "\n")
    return writer


def crossed(global_step: int, stride: int, every: int) -> bool:
    """Whether the last stride agent steps, up to global_step, crossed a multiple of every."""
    return global_step // every != (global_step - stride) // every


def format_duration(seconds: float) -> str:
    days, rest = divmod(int(seconds), 86400)
    return (f"{days}d " if days else "") + time.strftime("%H:%M:%S", time.gmtime(rest))


def print_progress(
    global_step: int,
    total_timesteps: int,
    sps: int,
    recent_returns: list[float],
    state: str,
    eta_since: tuple[int, float] | None = None,
):
    """The progress line: steps, SPS, the mean return of the last 100 training games, `state`, the ETA.

    The ETA runs at the rate since `eta_since` (a step and its time.time()) where given, else at `sps`: a replay
    agent's steps before learning starts are several times faster than the rest, and would make it far too short.
    """
    recent = f"{np.mean(recent_returns):.1f}" if recent_returns else "n/a"
    rate = float(sps)
    if eta_since is not None and global_step > eta_since[0] and time.time() > eta_since[1]:
        rate = (global_step - eta_since[0]) / (time.time() - eta_since[1])
    eta = (total_timesteps - global_step) / max(rate, 1.0)
    print(
        f"step {global_step:>10,}/{total_timesteps:,}  SPS {sps:>6,}  return(100) {recent:>8}  {state}  "
        f"ETA {format_duration(eta)}",
        flush=True,
    )


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity mask (a Slurm job's allocation, taskset), not the node's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks (macOS, Windows)
        return os.cpu_count() or 1


def set_threads(args) -> str:
    """Caps torch's threads at the CPUs this process may use (OMP_NUM_THREADS, when set, decides instead) and says
    so. libgomp already sizes torch's intra-op pool by the affinity mask; its inter-op pool, like ale-py's envs
    with num_threads=0, would take one thread per core of the node (std::thread::hardware_concurrency)."""
    cpus = usable_cpus()
    if "OMP_NUM_THREADS" not in os.environ and torch.get_num_threads() > cpus:
        torch.set_num_threads(cpus)
    try:
        torch.set_num_interop_threads(min(torch.get_num_interop_threads(), cpus))
    except RuntimeError:  # set already, or parallel work has started (a second run in one process)
        pass
    plural = lambda n, what: f"{n} {what}{'s' * (n != 1)}"  # noqa: E731
    line = f"{plural(cpus, 'CPU')} for this process: {plural(torch.get_num_threads(), 'torch thread')}"
    if atari_rom(args.env_id):  # the same count VecEnv gives ale-py
        line += f", {plural(min(args.env_threads or cpus, args.num_envs + args.num_eval_envs), 'env thread')}"
    return line


def provenance() -> dict:
    """What a result is traced to: the git commit of this script's folder and whether tracked files had changes
    ("not a git checkout" where there is none), this file's hash (for a copied script), and the versions of the
    packages that make its numbers."""
    import hashlib
    import importlib.metadata
    import subprocess

    folder = os.path.dirname(os.path.abspath(__file__))
    git = {"commit": "not a git checkout", "dirty": None}
    try:
        head = subprocess.run(["git", "-C", folder, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=20)
        if head.returncode == 0:
            status = subprocess.run(
                ["git", "-C", folder, "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=20,
            )
            git = {"commit": head.stdout.strip(), "dirty": status.stdout.strip() != ""}
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {"python": sys.version.split()[0]}
    for name in ("torch", "ale-py", "gymnasium", "numpy", "tyro"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    with open(os.path.abspath(__file__), "rb") as f:
        script_sha256 = hashlib.sha256(f.read()).hexdigest()
    return {"git_commit": git["commit"], "git_dirty": git["dirty"], "script_sha256": script_sha256} | versions


# ==================================================================================================
# Checkpoints and saved models (--checkpoint-every, --resume, --save-model, --eval-model).
# ==================================================================================================


def save_atomically(obj, path: str):
    """torch.save to a temporary file, fsync, then rename: a kill or a full disk mid-write leaves the
    previous file at `path` intact (and no temporary file behind)."""
    tmp = f"{path}.tmp"
    try:
        torch.save(obj, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_checkpoint(path: str, script: str, flag: str = "--resume") -> dict:
    """A checkpoint or saved model written by `script`; a missing, corrupt or foreign file exits with one line."""
    try:
        # --eval-model maps the file (mmap): of a DQN-family checkpoint it reads the weights, not the replay memory.
        checkpoint = torch.load(path, map_location="cpu", weights_only=False, mmap=flag == "--eval-model")
    except FileNotFoundError:
        raise SystemExit(f"error: {flag} {path}: no such file.")
    except Exception as e:
        raise SystemExit(f"error: {flag} {path} is not a readable checkpoint ({type(e).__name__}); pick an intact one.")
    if not isinstance(checkpoint, dict) or "script" not in checkpoint:
        raise SystemExit(f"error: {flag} {path} is not a checkpoint of these scripts.")
    if checkpoint["script"] != script:
        raise SystemExit(f"error: {flag} {path} was written by {checkpoint['script']}, not {script}.")
    return checkpoint


def evaluate_saved_model(args, saved: dict, device: torch.device, precision_note: str):
    """--eval-model: the network of the file plays the games of a final evaluation (noise off), in a run folder
    of its own; no training envs, no replay memory."""
    run_name = f"{args.env_id.replace('ALE/', '')}__{args.exp_name}-eval__{args.seed}__{int(time.time())}"
    probe = VecEnv(args.env_id, 1, args.seed)  # the observation shape and the number of actions of the game
    obs_shape, num_actions = probe.single_observation_space.shape, probe.num_actions
    probe.close()
    if device.type == "cpu" and len(obs_shape) == 1:  # as in training: the MLP runs faster on one thread
        torch.set_num_threads(1)
    q_network = make_network(obs_shape, num_actions, args)
    try:
        q_network.load_state_dict(saved["model"])
    except RuntimeError as e:
        raise SystemExit(
            f"error: --eval-model {args.eval_model}: its weights do not fit the network of its args "
            f"({str(e).splitlines()[0]})"
        )
    q_network.to(device, memory_format=torch.channels_last)
    # The final evaluation of a run with --compile on the CPU played fused blocks (fuse_hadamax_blocks swaps them
    # in place; on a GPU it played the eager network): so does this one, to score the very same games.
    compile_note = ""
    if args.compile and device.type == "cpu":
        compile_note = ", --compile: " + (fuse_hadamax_blocks(q_network)[1] or "nothing to fuse").removesuffix("; ")
    what = f"checkpoint at step {saved['global_step']:,}" if "global_step" in saved else "final model"
    print(
        f"{run_name}: evaluating the {what} of a {args.total_timesteps:,}-step run ({args.eval_model}), "
        f"{args.encoder} encoder, on {device}, {precision_note}{compile_note}"
    )
    writer = open_run_logs(args, run_name)
    final_evaluation(
        lambda x: q_network.q_values(x, noise=False), args, run_name, writer, device, RELAUNCH, note=" (noise off)"
    )
    writer.close()


def rng_states() -> dict:
    """Every random generator a run draws from, for checkpoints that resume bit for bit."""
    states = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict):
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


# What --eval-model takes from the command line; the game, the network and every other flag come from the file.
EVAL_FLAGS = (
    "exp_name",
    "seed",
    "torch_deterministic",
    "cuda",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "capture_video",
    "eval_episodes",
    "eval_epsilon",
    "eval_model",
    "precision",
    "env_threads",
)


def load_saved_model(cli, argv: list[str], script: str):
    """For --eval-model: (args, file) of a --save-model file or a checkpoint of `script`. The args are the run's,
    with the evaluation flags of the command line `argv` over them (those not given keep the run's values, so
    the same seed replays the run's final evaluation); a flag that would change the game or the network exits."""
    path = cli.eval_model
    if cli.resume:
        raise SystemExit("error: --eval-model only evaluates a saved model and --resume trains on; give one of them.")
    saved = load_checkpoint(path, script, "--eval-model")
    if not isinstance(saved.get("args"), dict) or "model" not in saved:
        raise SystemExit(f"error: --eval-model {path} holds no weights and args of a run.")
    names = {field.name for field in fields(cli)}
    run = type(cli)(**({k: v for k, v in saved["args"].items() if k in names} | {"resume": None, "eval_model": None}))
    args = tyro.cli(type(cli), args=argv, default=run)
    for name in sorted(names - set(EVAL_FLAGS)):
        given, trained = getattr(args, name), getattr(run, name)
        if name == "env_id" and given.removeprefix("ALE/") != trained.removeprefix("ALE/"):
            raise SystemExit(f"error: --eval-model {path} holds a model of {trained}, not of {given}.")
        if name == "compile" and given != trained:
            raise SystemExit(
                f"error: --eval-model {path} plays its network as its run's final evaluation did (that run had "
                f"--compile {trained}: fused Hadamax blocks on the CPU, if True); drop --compile."
            )
        if name != "env_id" and given != trained:
            raise SystemExit(
                f"error: --eval-model {path} was trained with --{name.replace('_', '-')} {trained}; an "
                f"evaluation takes the game and the network from its file, drop --{name.replace('_', '-')}."
            )
    return args, saved


def save_model(q_network: nn.Module, args, run_name: str, num_actions: int):
    """--save-model: the weights and the run's args to runs/{run_name}/{exp_name}.pt, written atomically."""
    model_path = f"runs/{run_name}/{args.exp_name}.pt"
    save_atomically(
        {
            "model": q_network.state_dict(),
            "args": vars(args),
            "num_actions": num_actions,
            "script": os.path.basename(__file__),
        },
        model_path,
    )
    print(f"model saved to {model_path}")


# ==================================================================================================
# Evaluation and video: the final evaluation of --save-model and --eval-model, --capture-video.
# ==================================================================================================


class GameRecorder:
    """RGB frames of real play of env 0 of an Atari VecEnv, up to the end of its first game.

    ale-py's vector env returns only the 84x84 network input, so an ALE emulator of the same ROM beside it
    replays env 0's reset (FIRE where the game has it, then the no-ops its frame count shows) and every
    executed action frame by frame. Without sticky actions the emulator is deterministic, so it plays the
    same game; its rewards and lives are checked against the env's at every step, and recording stops with
    a warning if they ever disagree.
    """

    def __init__(self, envs: VecEnv, rom: str):
        from ale_py import Action, ALEInterface, LoggerMode, roms

        ALEInterface.setLoggerMode(LoggerMode.Error)
        self.ale = ALEInterface()
        self.ale.setFloat("repeat_action_probability", envs.settings["repeat_action_probability"])
        self.ale.loadROM(roms.get_rom_path(rom))
        self.minimal_actions = list(self.ale.getMinimalActionSet())
        self.actions = (
            list(self.ale.getLegalActionSet()) if envs.settings["full_action_space"] else self.minimal_actions
        )
        self.ale.reset_game()
        reset_frames = int(envs.episode_frame[0])
        if ATARI_SETTINGS["use_fire_reset"] and Action.FIRE in self.minimal_actions:
            self.ale.act(Action.FIRE)
            reset_frames -= 1
        for _ in range(reset_frames):
            self.ale.act(Action.NOOP)
        self.frames = [self.ale.getScreenRGB()]
        self.recording = True

    def step(self, action: int, reward: float, lives: int, game_over: bool):
        """Plays env 0's executed action; reward, lives and game_over are what the env reported for it."""
        if not self.recording:
            return
        played = 0.0
        for _ in range(ATARI_SETTINGS["frameskip"]):
            played += self.ale.act(self.actions[action])
            if self.ale.game_over():
                break
        if played != reward or self.ale.game_over() != game_over or (not game_over and self.ale.lives() != lives):
            print("warning: the video's emulator fell out of step with the env; the video stops here", file=sys.stderr)
            self.recording = False
            return
        self.frames.append(self.ale.getScreenRGB())
        self.recording = not game_over


def evaluate(
    q_values,
    env_id: str,
    episodes: int,
    seed: int,
    device: torch.device,
    epsilon: float,
    relaunch: str,
    bf16: bool = False,
    record: bool = False,
    options: dict | None = None,
) -> tuple[list[float], list[np.ndarray]]:
    """Whole-game scores of epsilon-greedy play on `q_values` (a batch of observations -> Q-values), and
    with `record` the RGB frames of the first game of env 0 (Atari only).

    Each of min(episodes, 8) envs plays a fixed share of the games and all of them are waited for: keeping
    the first `episodes` games to end would favour short games (an env can end two or three short games
    while another plays one long one).
    """
    num_envs = min(episodes, 8)
    quota = np.full(num_envs, episodes // num_envs)
    quota[: episodes % num_envs] += 1
    envs = VecEnv(env_id, num_envs, seed, life_loss=False, relaunch=relaunch, **(options or {}))
    obs = envs.reset()
    recorder = GameRecorder(envs, atari_rom(env_id)) if record and envs.is_atari else None
    rng = np.random.default_rng(seed)
    scores = [[] for _ in range(num_envs)]
    while any(len(env_scores) < n for env_scores, n in zip(scores, quota)):
        with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=bf16):
            actions = q_values(torch.as_tensor(obs, device=device)).argmax(1).cpu().numpy()
        explore = rng.random(num_envs) < epsilon
        actions = np.where(explore, rng.integers(0, envs.num_actions, num_envs), actions)
        obs, reward, _, _, _, (ended, game_scores, _), executed = envs.step(actions)
        if recorder:
            recorder.step(int(executed[0]), float(reward[0]), int(envs.lives[0]), 0 in ended)
        for env_index, score in zip(ended, game_scores):
            if len(scores[env_index]) < quota[env_index]:
                scores[env_index].append(float(score))
    envs.close()
    return [score for env_scores in scores for score in env_scores], recorder.frames if recorder else []


def final_evaluation(q_values, args, run_name: str, writer, device: torch.device, relaunch: str, note: str = ""):
    """The evaluation of --save-model and --eval-model: --eval-episodes games at --eval-epsilon from seed
    --seed + 10,000, logged as eval/final_episodic_return and to runs/{run_name}/eval.json, and with
    --capture-video the first game (Atari only) saved to videos/{run_name}. Returns the scores."""
    scores, frames = evaluate(
        q_values,
        args.env_id,
        args.eval_episodes,
        args.seed + 10_000,
        device,
        args.eval_epsilon,
        relaunch,
        args.precision == "bf16",
        record=args.capture_video,
        options=env_options(args),
    )
    for i, score in enumerate(scores):
        writer.add_scalar("eval/final_episodic_return", score, i)
    with open(f"runs/{run_name}/eval.json", "w") as f:
        json.dump({"episodic_returns": scores, "mean": float(np.mean(scores))}, f)
    print(
        f"evaluation over {len(scores)} games at epsilon {args.eval_epsilon}{note}: "
        f"{', '.join(f'{s:g}' for s in scores)}; "
        f"mean {np.mean(scores):.2f}, std {np.std(scores):.2f}"
    )
    if args.capture_video and frames:
        from gymnasium.utils.save_video import save_video

        save_video(frames, f"videos/{run_name}", fps=15, name_prefix="eval")
    return scores


# ==================================================================================================
# Representation metrics (--track-representation): srank and dead units of each hidden layer.
# ==================================================================================================


def srank(features: torch.Tensor, delta: float = 0.01) -> int:
    """Effective rank: the fewest singular values whose sum reaches a (1 - delta) share of the total."""
    singular_values = torch.linalg.svdvals(features.double())
    cumulative = torch.cumsum(singular_values, 0)
    return int((cumulative < (1.0 - delta) * cumulative[-1]).sum().item()) + 1


def representation_metrics(encoder: nn.Module, obs: torch.Tensor) -> dict[str, float]:
    """The paper's representation analysis on one batch: srank of each Hadamax block's (or Nature conv
    layer's) output and of the penultimate features, and the fraction of penultimate units whose
    variance over the batch is below 1e-4 (dead units)."""
    captured = []
    hooked = [m for m in encoder.modules() if isinstance(m, (HadamaxBlock, FusedHadamaxBlock))]  # fused: --compile
    if isinstance(encoder, NatureEncoder):
        hooked = [m for m in encoder.convs if isinstance(m, nn.ReLU)]
    hooks = [m.register_forward_hook(lambda module, inputs, output: captured.append(output)) for m in hooked]
    try:
        with torch.no_grad():
            penultimate = encoder(obs).float()
    finally:
        for hook in hooks:
            hook.remove()
    metrics = {f"representation/srank_layer{i + 1}": srank(h.float().flatten(1)) for i, h in enumerate(captured)}
    metrics["representation/srank_penultimate"] = srank(penultimate)
    metrics["representation/dead_fraction"] = (penultimate.var(0) < 1e-4).float().mean().item()
    return metrics


# ==================================================================================================
# --compile, the fast path. On the CPU, FusedHadamaxBlock computes what HadamaxBlock computes (it stays
# the reference) in fewer passes over memory: one conv for both branches, then one autograd function,
# compiled by Inductor, for LayerNorm, GELU, the product and the pool. It serves the blocks whose pool
# tiles the map (4x4/4 and 2x2/2); tests/test_fused_hadamax.py holds it equal to the reference.
# ==================================================================================================


def compile_networks(q_network: RainbowNetwork, target_network: RainbowNetwork, device: torch.device):
    """The (acting, training, target, online next-Q) passes under --compile, sharing the eager networks'
    parameters, and what --compile did. On a GPU all four are compiled with CUDA graphs ("reduce-overhead").
    On the CPU the Hadamax blocks of both networks are fused (fuse_hadamax_blocks); with another encoder
    only the no-grad passes are compiled, since Inductor's backward of a whole network is slower than eager
    (docs/speed.md)."""
    if device.type == "cuda":
        mode = "reduce-overhead"
        return (
            torch.compile(q_network.act, mode=mode),
            torch.compile(q_network, mode=mode),
            torch.compile(target_network, mode=mode),
            torch.compile(q_network.q_values, mode=mode),
            "--compile: compiled with CUDA graphs",
        )
    fused, note = fuse_hadamax_blocks(q_network)
    if fused:
        fuse_hadamax_blocks(target_network)
        return (q_network.act, q_network, target_network, q_network.q_values, f"--compile: {note} in both networks")
    return (
        torch.compile(q_network.act),
        q_network,
        torch.compile(target_network),
        torch.compile(q_network.q_values),
        f"--compile: {note}no-grad passes compiled",
    )


GELU_SIGMOID_SCALE = 2 * math.sqrt(2 / math.pi)  # 0.5 (1 + tanh u) = sigmoid(2u): the tanh GELU as z sigmoid(...)


# Inductor writes a value with several readers to memory; recomputing it is cheaper than a trip through memory.
FUSED_INDUCTOR_OPTIONS = {
    "realize_reads_threshold": 64,
    "realize_cpu_opcount_threshold": 1000,
    "realize_cpu_acc_reads_threshold": 64,
}


def _pool_tiles(y: torch.Tensor, pool: int, pad: tuple[int, int, int, int]) -> torch.Tensor:
    """An NCHW map (in channels_last memory) as fp32 NHWC pooling windows (B, Ho, pool, Wo, pool, C): a view
    of y but for the padding of a SAME pool (zeros here) and the rows and columns a VALID pool leaves out."""
    v = F.pad(y.permute(0, 2, 3, 1), (0, 0, pad[0], pad[1], pad[2], pad[3]))
    rows, cols = v.shape[1] // pool, v.shape[2] // pool
    return v[:, : rows * pool, : cols * pool].reshape(v.shape[0], rows, pool, cols, pool, v.shape[3]).float()


def _layer_norm(x: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_hat, 1/std) of LayerNorm over the last (channel) axis, without its scale and bias."""
    centered = x - x.mean(-1, keepdim=True)
    rstd = torch.rsqrt((centered * centered).mean(-1, keepdim=True) + eps)
    return centered * rstd, rstd


def hadamax_pool_forward(y, weight, bias, eps: float, pool: int, pad: tuple[int, int, int, int]):
    """MaxPool(GELU(LN(y_a)) * GELU(LN(y_b))) of y = [y_a, y_b] (the two branches' conv outputs, concatenated on
    the channels) for a pool whose stride is its size, and the argmax of each window (row-major) as uint8."""
    v = _pool_tiles(y, pool, pad)
    half = v.shape[-1] // 2
    product = 1.0
    for h in (0, 1):
        z = (
            _layer_norm(v[..., h * half : (h + 1) * half], eps)[0] * weight[h * half : (h + 1) * half].float()
            + bias[h * half : (h + 1) * half].float()
        )
        product = product * z * torch.sigmoid(GELU_SIGMOID_SCALE * (z + 0.044715 * z * z * z))
    if any(pad):  # the padding of a SAME pool is -inf, as in HadamaxBlock
        _, rows, _, cols, _, _ = v.shape
        row = torch.arange(rows * pool, device=y.device).view(1, rows, pool, 1, 1, 1) - pad[2]
        col = torch.arange(cols * pool, device=y.device).view(1, 1, 1, cols, pool, 1) - pad[0]
        inside = (row >= 0) & (row < y.shape[2]) & (col >= 0) & (col < y.shape[3])
        product = torch.where(inside, product, float("-inf"))
    # The first maximum of a window in row-major order, the pixel max_pool2d picks (and sends the gradient to).
    out, index = product.permute(0, 1, 3, 5, 2, 4).flatten(4).max(-1)
    return out.to(y.dtype).permute(0, 3, 1, 2), index.to(torch.uint8).permute(0, 3, 1, 2)


def hadamax_pool_backward(grad_out, y, index, weight, bias, eps: float, pool: int, pad: tuple[int, int, int, int]):
    """The gradients of hadamax_pool_forward's output with respect to y, weight and bias."""
    batch, channels, height, width = y.shape
    half = channels // 2
    grad = grad_out.permute(0, 2, 3, 1).float()
    v = _pool_tiles(y, pool, pad)
    rows, cols = v.shape[1], v.shape[3]
    offsets = torch.arange(pool * pool, device=y.device, dtype=torch.float32).view(1, 1, pool, 1, pool, 1)
    # Compared in fp32 and summed under the mask: Inductor fuses that, not an integer gather.
    at_argmax = index.permute(0, 2, 3, 1).float().view(batch, rows, 1, cols, 1, half) == offsets
    branches = []
    for h in (0, 1):
        x_hat, rstd = _layer_norm(v[..., h * half : (h + 1) * half], eps)
        # Only a window's argmax pixel has a gradient: the GELU and its derivative are needed there alone.
        x_hat_max = torch.where(at_argmax, x_hat, 0.0).sum((2, 4))  # (B, Ho, Wo, C)
        z = x_hat_max * weight[h * half : (h + 1) * half].float() + bias[h * half : (h + 1) * half].float()
        s = torch.sigmoid(GELU_SIGMOID_SCALE * (z + 0.044715 * z * z * z))
        branches.append((x_hat, rstd, x_hat_max, z, s))
    grad_v, grad_weight, grad_bias = [], [], []
    for h, (x_hat, rstd, x_hat_max, z, s) in enumerate(branches):
        _, _, _, z_other, s_other = branches[1 - h]
        d_gelu = s + z * s * (1 - s) * GELU_SIGMOID_SCALE * (1 + 3 * 0.044715 * z * z)
        grad_z = grad * (z_other * s_other) * d_gelu
        grad_weight.append((grad_z * x_hat_max).sum((0, 1, 2)))
        grad_bias.append(grad_z.sum((0, 1, 2)))
        # LayerNorm's backward mixes the channels of a pixel, so it runs on the whole map.
        grad_x_hat = torch.where(
            at_argmax, (grad_z * weight[h * half : (h + 1) * half].float()).view(batch, rows, 1, cols, 1, half), 0.0
        )
        grad_v.append(
            (
                rstd
                * (grad_x_hat - grad_x_hat.mean(-1, keepdim=True) - x_hat * (grad_x_hat * x_hat).mean(-1, keepdim=True))
            ).to(y.dtype)
        )
    # Back from windows to the map: zeros for the rows a VALID pool left out, the SAME padding cut off.
    grad_v = torch.cat(grad_v, -1).flatten(3, 4).flatten(1, 2)
    padded_h, padded_w = height + pad[2] + pad[3], width + pad[0] + pad[1]
    grad_v = F.pad(grad_v, (0, 0, 0, padded_w - grad_v.shape[2], 0, padded_h - grad_v.shape[1]))
    grad_v = grad_v[:, pad[2] : pad[2] + height, pad[0] : pad[0] + width]
    return grad_v.permute(0, 3, 1, 2), torch.cat(grad_weight).to(weight.dtype), torch.cat(grad_bias).to(bias.dtype)


class HadamaxPool(torch.autograd.Function):
    """hadamax_pool_forward with its hand-written backward; `kernels` is the (forward, backward) pair to run,
    compiled or not."""

    @staticmethod
    def forward(ctx, y, weight, bias, eps, pool, pad, kernels):
        out, index = kernels[0](y, weight, bias, eps, pool, pad)
        ctx.save_for_backward(y, weight, bias, index)
        ctx.settings = eps, pool, pad, kernels
        return out

    @staticmethod
    def backward(ctx, grad_out):
        y, weight, bias, index = ctx.saved_tensors
        eps, pool, pad, kernels = ctx.settings
        grads = kernels[1](
            grad_out.contiguous(memory_format=torch.channels_last), y, index, weight, bias, eps, pool, pad
        )
        return *grads, None, None, None, None


class FusedHadamaxBlock(nn.Module):
    """HadamaxBlock's function on HadamaxBlock's own parameters (and state_dict keys), for two GELU branches
    and a pool whose stride is its size: both convolutions as one, then HadamaxPool."""

    def __init__(self, block: HadamaxBlock, kernels):
        super().__init__()
        self.convs, self.norms = block.convs, block.norms
        self.kernel, self.stride = block.kernel, block.stride
        self.pool, self.pool_same = block.pool, block.pool_same
        self.kernels = kernels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = pad_same(x, self.kernel, self.stride)
        weight = torch.cat([conv.weight for conv in self.convs])
        bias = torch.cat([conv.bias for conv in self.convs])
        y = F.conv2d(x, weight, bias, self.stride).contiguous(memory_format=torch.channels_last)
        pad = (0, 0, 0, 0)
        if self.pool_same:
            pad = (*same_padding(y.shape[3], self.pool, self.pool), *same_padding(y.shape[2], self.pool, self.pool))
        return HadamaxPool.apply(
            y,
            torch.cat([norm.weight for norm in self.norms]),
            torch.cat([norm.bias for norm in self.norms]),
            self.norms[0].eps,
            self.pool,
            pad,
            self.kernels,
        )


def fuse_hadamax_blocks(network: nn.Module) -> tuple[bool, str]:
    """Swaps, in place, the HadamaxBlocks of `network` that FusedHadamaxBlock serves (two GELU branches, a pool
    whose stride is its size) for FusedHadamaxBlocks on the same parameters, with compiled kernels; returns
    whether it swapped any and what it did, for the run's first line."""
    blocks = [
        (parent, name, child)
        for parent in network.modules()
        for name, child in parent.named_children()
        if isinstance(child, HadamaxBlock)
    ]
    if not blocks:
        return False, ""
    if any(len(block.convs) != 2 or not isinstance(block.act, nn.GELU) for _, _, block in blocks):
        return False, "the fused Hadamax block needs two GELU branches, so the reference blocks run; "
    tiling = [(parent, name, block) for parent, name, block in blocks if block.pool and block.pool == block.pool_stride]
    if not tiling:
        return False, "the fused Hadamax block needs a pool whose stride is its size, so the reference blocks run; "
    # One graph per block, batch size and grad mode is more than dynamo's default limit of 8 recompilations.
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
    kernels = tuple(
        torch.compile(kernel, dynamic=False, options=FUSED_INDUCTOR_OPTIONS)
        for kernel in (hadamax_pool_forward, hadamax_pool_backward)
    )
    for parent, name, block in tiling:
        setattr(parent, name, FusedHadamaxBlock(block, kernels))
    return True, f"{len(tiling)} of {len(blocks)} Hadamax blocks fused (those with a 4x4/4 or 2x2/2 pool)"


if __name__ == "__main__":
    main()
