"""C51 with the Hadamax encoder, in one file, with a replay memory that stores every frame once.

C51 (Bellemare et al., 2017) as in CleanRL's c51_atari.py, with the Nature CNN swapped for Hadamax
(Kooi et al., 2025): three blocks of Hadamard products of two GELU-activated conv branches,
down-sampled by max-pooling. The defaults are CleanRL's Atari values. The replay memory keeps each
84x84 frame once (about 7.1 GB for 1M transitions, against 28-56 GB for stored frame stacks),
`--num-envs` above 1 keeps the update-to-data ratio (one gradient step per `--train-frequency` agent
steps), and the projection of the target distribution onto the support is vectorised.

    python c51_hadamax.py --env-id NameThisGame-v5
    python c51_hadamax.py --env-id CartPole-v1 --num-envs 4 --total-timesteps 60000 --buffer-size 60000 \
        --learning-starts 1000 --train-frequency 2 --target-network-frequency 256 --batch-size 64 \
        --learning-rate 1e-3 --anneal-lr --exploration-fraction 0.16 --end-e 0.01 --v-min 0 --v-max 100
"""

# Map of this file, top to bottom:
#   Args                 the flags; `--help` prints each one's line
#   C51                  QNetwork, make_network, project_distribution, linear_schedule, steps_due,
#                        spawn_streams, make_optimizer (the update is in main)
#   the Hadamax encoder  variance_scaling_, same_padding, pad_same, ChannelLayerNorm, HadamaxBlock, Hadamax
#   main()               the training loop
#   machinery            the replay memory (ReplayBuffer), environments (VecEnv), the baseline encoders and
#                        make_encoder, run setup and logs, checkpoints and saved models, evaluation and video,
#                        representation metrics, --compile
#
# What a copier may delete with each optional feature (by name, so this survives edits), with the lines of
# main() that carry the feature's name in a comment:
#   --compile (the fast path)   compile_networks, GELU_SIGMOID_SCALE, FUSED_INDUCTOR_OPTIONS, _pool_tiles,
#                               _layer_norm, hadamax_pool_forward, hadamax_pool_backward, HadamaxPool,
#                               FusedHadamaxBlock, fuse_hadamax_blocks; the flag compile
#   representation metrics      srank, representation_metrics; the flags track_representation and
#                               representation_every; lines marked `representation`
#   --eval-model                EVAL_FLAGS, load_saved_model, evaluate_saved_model; the flag eval_model; lines
#                               marked `--eval-model`
#   video                       GameRecorder and evaluate's `record`; the flag capture_video
#   checkpointing               load_checkpoint, rng_states, set_rng_states; ReplayBuffer.state, load_state and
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
from dataclasses import asdict, dataclass, fields
from typing import Literal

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
    eval_epsilon: float | None = None
    """the epsilon of the eval envs and of the final evaluation (default: --end-e, as CleanRL's evaluation)"""

    # Environment
    env_id: str = "Breakout-v5"
    """the environment id: an Atari game as `Pong-v5` or `ALE/Pong-v5`, or any gymnasium id with discrete actions"""
    total_timesteps: int = 10_000_000
    """total agent steps over all training envs (Atari frames = 4 x agent steps)"""
    num_envs: int = 1
    """the number of parallel training environments"""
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

    # C51
    learning_rate: float = 2.5e-4
    """the learning rate of the Adam optimizer"""
    adam_eps: float = 0.01 / 32
    """the epsilon of the Adam optimizer"""
    n_atoms: int = 51
    """the number of atoms of the return distribution"""
    v_min: float = -10.0
    """the return of the lowest atom"""
    v_max: float = 10.0
    """the return of the highest atom"""
    anneal_lr: bool = False
    """if toggled, the learning rate decays linearly to 0 over training"""
    buffer_size: int = 1_000_000
    """the replay memory size in transitions (about 7.1 KB each on Atari)"""
    gamma: float = 0.99
    """the discount factor"""
    tau: float = 1.0
    """the target network update rate (1.0: a hard copy)"""
    target_network_frequency: int = 10_000
    """the number of agent steps between target network updates"""
    batch_size: int = 32
    """the number of transitions sampled from the replay memory per gradient step"""
    start_e: float = 1.0
    """the starting epsilon of the epsilon-greedy exploration"""
    end_e: float = 0.01
    """the final epsilon"""
    exploration_fraction: float = 0.10
    """the fraction of `total_timesteps` over which epsilon decays linearly from start-e to end-e"""
    learning_starts: int = 80_000
    """the agent step at which learning starts"""
    train_frequency: int = 4
    """the number of agent steps (over all training envs) per gradient step"""
    reward_scale: float = 1.0
    """training rewards are multiplied by this (after sign-clipping on Atari); logged returns are raw"""
    compile: bool = False
    """if toggled, the fast path: fused Hadamax blocks on the CPU, CUDA graphs on a GPU (slower to start)"""


# ==================================================================================================
# C51: the distributional head, the projection of the target distribution onto the atoms, the
# schedules; the update is in main().
# ==================================================================================================

RELAUNCH = "cleanrl"  # play after a life loss goes on as with CleanRL's wrappers: NOOP, FIRE, 2 (see VecEnv)


class QNetwork(nn.Module):
    """The encoder and a head of n_atoms logits per action; forward gives the expected values (Q-values)."""

    def __init__(
        self, encoder: nn.Module, num_actions: int, n_atoms: int = 51, v_min: float = -10.0, v_max: float = 10.0
    ):
        super().__init__()
        self.encoder = encoder
        self.num_actions, self.n_atoms = num_actions, n_atoms
        self.register_buffer("atoms", torch.linspace(v_min, v_max, steps=n_atoms))
        self.q = nn.Linear(encoder.out_features, num_actions * n_atoms)
        if not (isinstance(encoder, NatureEncoder) and not encoder.layer_norm):  # CleanRL's net keeps PyTorch's init
            variance_scaling_(self.q.weight, 1.0, "fan_in")
            nn.init.zeros_(self.q.bias)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """(B, actions, atoms) logits of the return distributions."""
        return self.q(self.encoder(x)).view(-1, self.num_actions, self.n_atoms)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (torch.softmax(self.logits(x).float(), dim=2) * self.atoms).sum(2)


def make_network(obs_shape, num_actions: int, args: Args) -> QNetwork:
    """The network of the flags: the encoder of --encoder and its switches (the Nature CNN without PQN's
    LayerNorm: CleanRL's), then the distributional head over --n-atoms atoms on [--v-min, --v-max]."""
    encoder = make_encoder(
        obs_shape, args.encoder, args.hadamard, args.maxpool, args.activation, args.depth, nature_layer_norm=False
    )
    return QNetwork(encoder, num_actions, n_atoms=args.n_atoms, v_min=args.v_min, v_max=args.v_max)


def project_distribution(
    next_pmfs: torch.Tensor, rewards: torch.Tensor, terminated: torch.Tensor, gamma: float, atoms: torch.Tensor
) -> torch.Tensor:
    """C51's projection of r + gamma (1 - terminated) z onto the support `atoms`, for a whole batch at once.

    Each target atom, clipped to [v_min, v_max], lands at b = (Tz - v_min) / delta_z between support
    points l = floor(b) and u = ceil(b) and splits its probability p as p (u - b) to l and p (b - l)
    to u; when b falls on a support point (l == u) all of p goes there. One index_add_ over the flat
    (batch x atoms) target replaces CleanRL's Python loop over the batch.
    """
    batch, n_atoms = next_pmfs.shape
    v_min, v_max = atoms[0], atoms[-1]
    delta_z = (v_max - v_min) / (n_atoms - 1)
    next_atoms = rewards[:, None] + gamma * (1.0 - terminated.to(next_pmfs.dtype))[:, None] * atoms[None, :]
    b = (next_atoms.clamp(v_min, v_max) - v_min) / delta_z
    lower, upper = b.floor().clamp(0, n_atoms - 1), b.ceil().clamp(0, n_atoms - 1)
    to_lower = (upper + (lower == upper).to(b.dtype) - b) * next_pmfs
    to_upper = (b - lower) * next_pmfs
    offset = (torch.arange(batch, device=next_pmfs.device) * n_atoms)[:, None]
    target = torch.zeros(batch * n_atoms, dtype=next_pmfs.dtype, device=next_pmfs.device)
    target.index_add_(0, (lower.long() + offset).view(-1), to_lower.reshape(-1))
    target.index_add_(0, (upper.long() + offset).view(-1), to_upper.reshape(-1))
    return target.view(batch, n_atoms)


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    """CleanRL's epsilon schedule: linear from start_e to end_e over `duration` agent steps, then end_e."""
    if duration <= 0:
        return end_e
    return max((end_e - start_e) / duration * t + start_e, end_e)


def steps_due(global_step: int, learning_starts: int, every: int) -> int:
    """How many updates of period `every` agent steps are due by global_step, counting from learning_starts.

    With N envs a vector step adds N agent steps, so N / every updates fall in it on average: the
    update-to-data ratio does not depend on N (with N = 1 this is CleanRL's `global_step % every == 0`).
    """
    return max(0, global_step - learning_starts) // every


def spawn_streams(seed: int) -> tuple[np.random.SeedSequence, np.random.Generator]:
    """The replay memory's sampling seed and the generator of the actions: independent streams of one seed, so
    that neither draws from the other's sequence (one seed for both would give both the same PCG64 stream)."""
    replay_seed, action_seed = np.random.SeedSequence(seed).spawn(2)
    return replay_seed, np.random.default_rng(action_seed)


def make_optimizer(q_network: nn.Module, learning_rate: float, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam with the fused update: the same rule as the default per-tensor loop in one pass over each
    tensor's memory instead of several; it differs from that loop only by rounding."""
    return torch.optim.Adam(q_network.parameters(), lr=learning_rate, eps=eps, fused=True)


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
# main(): the flags, the envs and the network, the C51 loop, then the saved model and its evaluation.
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
    num_iterations = args.total_timesteps // args.num_envs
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

    # Training and greedy eval envs share one vector (the eval ones are the last num_eval_envs).
    envs = VecEnv(args.env_id, args.num_envs + args.num_eval_envs, args.seed, relaunch=RELAUNCH, **env_options(args))
    obs_shape = envs.single_observation_space.shape
    obs_dtype = np.uint8 if envs.is_atari else np.float32
    # The replay memory first: it checks that it fits, and its large arrays are mapped lazily before
    # tune_malloc stops glibc from using mmap.
    replay_seed, rng = spawn_streams(args.seed)
    rb = ReplayBuffer(obs_shape, obs_dtype, args.num_envs, args.buffer_size, envs.num_actions, replay_seed)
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
    acting_network, training_logits, target_logits, compile_note = (
        compile_networks(q_network, target_network, device)
        if args.compile
        else (q_network, q_network.logits, target_network.logits, "")
    )
    num_params = sum(p.numel() for p in q_network.parameters())
    print(
        f"{run_name}: {args.encoder} encoder, {num_params:,} parameters, {envs.num_actions} actions, "
        f"replay memory {rb.nbytes / 1e9:.2f} GB, {args.total_timesteps:,} agent steps on {device}, {precision_note}"
        + (f", {compile_note}" if compile_note else "")
    )

    # --track: a resumed run continues its W&B run (the id in its checkpoint); os.urandom draws from no seeded stream
    wandb_id = checkpoint.get("wandb_id") if checkpoint else None
    wandb_id = wandb_id or os.urandom(8).hex()
    writer = open_run_logs(args, run_name, checkpoint["global_step"] if checkpoint else None, wandb_id)

    n = args.num_envs
    use_bf16 = args.precision == "bf16"
    # --track-representation samples its batches with a generator of its own, so that turning it on
    # draws nothing from the streams training uses (the replay memory's, rng, numpy's, torch's).
    representation_rng = np.random.default_rng([args.seed, 1])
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

    global_step, gradient_steps, target_updates, first_iteration, recent_returns = 0, 0, 0, 1, []
    if checkpoint:  # checkpointing
        global_step, first_iteration = checkpoint["global_step"], checkpoint["iteration"] + 1
        # The train and target-update credits: steps_due(global_step) less these is what is still owed.
        gradient_steps, target_updates = checkpoint["gradient_steps"], checkpoint["target_updates"]
        recent_returns = checkpoint["recent_returns"]
        set_rng_states(checkpoint["rng"])
        rng.bit_generator.state = checkpoint["action_rng"]
        representation_rng.bit_generator.state = checkpoint["representation_rng"]
        rb.load_state(checkpoint["replay"])
        checkpoint["replay"] = None  # its copy of the memory is no longer needed
    if checkpoint and checkpoint["envs"] is not None:  # checkpointing
        # gymnasium envs were saved mid-game and continue exactly; ale-py's cannot be, so Atari
        # resumes with fresh games (seeded by the step), losing only the games in flight.
        envs.set_state(checkpoint["envs"])
        obs = checkpoint["next_obs"]
    else:
        envs.seed = args.seed + global_step
        obs = envs.reset()
        if checkpoint:
            rb.start_new_episodes()
    start_step, start_time, last_print = global_step, time.time(), 0.0
    eta_since = (start_step, start_time)  # then where learning starts: the steps before it are far faster
    for iteration in range(first_iteration, num_iterations + 1):
        # ALGO LOGIC: one epsilon-greedy step of every env, stored in the replay memory
        epsilon = linear_schedule(
            args.start_e, args.end_e, args.exploration_fraction * args.total_timesteps, global_step
        )
        actions = rng.integers(0, envs.num_actions, envs.num_envs)
        greedy = rng.random(envs.num_envs) >= np.where(np.arange(envs.num_envs) < n, epsilon, args.eval_epsilon)
        if greedy.any():  # only the envs that exploit need the network
            # no_grad, not inference_mode: a compiled network run under inference_mode, then for training
            # with CUDA graphs, fails (pytorch/pytorch#135892)
            with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
                q_values = acting_network(torch.as_tensor(obs[greedy], device=device))
            actions[greedy] = q_values.argmax(1).cpu().numpy()

        next_obs, reward, terminated, truncated, final_obs, (ended, scores, lengths), actions = envs.step(actions)
        global_step += n
        reset = np.zeros(envs.num_envs, dtype=bool)
        reset[ended] = True  # the envs that began a new episode (final_obs holds their real last obs)
        train_reward = np.sign(reward[:n]) if envs.is_atari else reward[:n]
        rb.add(obs[:n], actions[:n], train_reward * args.reward_scale, terminated[:n], final_obs[:n], reset[:n])
        obs = next_obs
        for env_index, score, length in zip(ended, scores, lengths):
            tag = "charts" if env_index < n else "eval"
            writer.add_scalar(f"{tag}/episodic_return", score, global_step)
            writer.add_scalar(f"{tag}/episodic_length", length, global_step)
            if env_index < n:
                recent_returns = (recent_returns + [score])[-100:]

        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = args.learning_rate * (1.0 - global_step / args.total_timesteps)
        # ALGO LOGIC: one gradient step per train_frequency agent steps over all envs, after learning_starts
        while gradient_steps < steps_due(global_step, args.learning_starts, args.train_frequency):
            b_obs, b_actions, b_rewards, b_terminated, b_next_obs = (
                torch.as_tensor(a, device=device) for a in rb.sample(args.batch_size)
            )
            with torch.no_grad(), torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
                next_pmfs = torch.softmax(target_logits(b_next_obs).float(), dim=2)
            with torch.no_grad():
                # The target network's own greedy action (CleanRL's C51: no double-Q selection).
                next_actions = (next_pmfs * target_network.atoms).sum(2).argmax(1)
                next_pmfs = next_pmfs[torch.arange(len(next_actions), device=device), next_actions]
                target_pmfs = project_distribution(next_pmfs, b_rewards, b_terminated, args.gamma, target_network.atoms)
            with torch.autocast(device.type, torch.bfloat16, enabled=use_bf16):
                logits = training_logits(b_obs).float()
            log_pmfs = torch.log_softmax(logits[torch.arange(len(b_actions), device=device), b_actions], dim=1)
            # Cross-entropy to the projected target; log_softmax rather than CleanRL's log(p.clamp(1e-5, 1 - 1e-5)):
            # the same loss wherever 1e-5 < p < 1 - 1e-5, and a gradient where p is outside.
            loss = -(target_pmfs * log_pmfs).sum(1).mean()
            old_val = (log_pmfs.detach().exp() * q_network.atoms).sum(1)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            nonfinite_loss = torch.where(torch.isfinite(loss.detach()), nonfinite_loss, loss.detach())
            if gradient_steps % 100 == 0:  # the only host syncs of the update
                stop_if_diverged()
                writer.add_scalar("losses/loss", loss.item(), global_step)
                writer.add_scalar("losses/q_values", old_val.mean().item(), global_step)
            gradient_steps += 1
        while target_updates < steps_due(global_step, args.learning_starts, args.target_network_frequency):
            with torch.no_grad():
                for target_param, param in zip(target_network.parameters(), q_network.parameters()):
                    target_param.copy_(param) if args.tau == 1.0 else target_param.lerp_(param, args.tau)
            target_updates += 1

        if args.track_representation and crossed(global_step, n, args.representation_every):  # representation
            env_index, slot = rb.sample_slots(256, representation_rng)
            sample = torch.as_tensor(rb.gather(env_index, slot)[0], device=device)
            for tag, value in representation_metrics(q_network.encoder, sample).items():
                writer.add_scalar(tag, value, global_step)
        if iteration % 100 == 0 or iteration == num_iterations:
            sps = int((global_step - start_step) / (time.time() - start_time))
            if global_step <= args.learning_starts:
                eta_since = (global_step, time.time())
            writer.add_scalar("charts/epsilon", epsilon, global_step)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            if time.time() - last_print > 10 or iteration == num_iterations:
                last_print = time.time()
                print_progress(
                    global_step, args.total_timesteps, sps, recent_returns, f"epsilon {epsilon:.3f}", eta_since
                )

        if args.checkpoint_every and (crossed(global_step, n, args.checkpoint_every) or iteration == num_iterations):
            stop_if_diverged()
            # The replay memory goes in whole, for an exact resume: on Atari that is about 7.1 KB per
            # transition, so ~7 GB per checkpoint with the default 1M-transition buffer. As tensors sharing
            # the arrays' memory, torch.save writes them without the copy that pickling numpy arrays makes.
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
                    "action_rng": rng.bit_generator.state,
                    "representation_rng": representation_rng.bit_generator.state,
                    "envs": envs.get_state(),
                    "next_obs": obs,
                    "replay": rb.state(),
                    "gradient_steps": gradient_steps,
                    "target_updates": target_updates,
                    "recent_returns": recent_returns,
                },
                checkpoint_path,
            )
            print(f"checkpoint saved to {checkpoint_path} at step {global_step:,}", flush=True)

    stop_if_diverged()
    envs.close()
    print(
        f"{global_step:,} agent steps, {gradient_steps:,} gradient steps, {target_updates:,} target updates "
        f"in {time.time() - start_time:.0f} s"
    )
    if args.save_model:
        save_model(q_network, args, run_name, envs.num_actions)
        final_evaluation(q_network, args, run_name, writer, device, RELAUNCH)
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


class ReplayBuffer:
    """Uniform replay over `buffer_size` transitions that keeps each observation frame once.

    A stacked observation (4, 84, 84) shares 3 frames with the next one, so each env gets a ring of
    slots holding only the newest frame of its successive observations; a transition at slot j is
    (stack ending at j, action, reward, terminated, stack ending at j + 1), rebuilt at sample time.
    Per slot it also keeps `age`: how many older frames of the ring belong to the same env episode
    (capped at stack - 1). Right after a reset ale-py's stack holds zeros before the first frame, so
    frames older than `age` are zeroed at sample time and a stack never mixes two episodes. A life
    loss ends a training episode (terminated) but not the game: the env does not reset and its stack
    goes on, so the ring does too.
    When an env resets (game over or time limit), the observation after its last action is the real
    final one (VecEnv's final_obs), not the new episode's first: its newest frame is kept in the slot
    after the last transition, a slot that starts no transition (`valid` False), and the new episode
    starts one slot further. So a truncated transition bootstraps from its real next observation,
    and a terminated one keeps it too (masked out of the target by `terminated`); each reset costs
    one slot. Vector observations are stored the same way with a stack of 1 (whole observations).
    Memory: (84 * 84 + 8) bytes per slot on Atari, against 2 x 4 x 84 x 84 for an (obs, next_obs) pair.
    """

    # The arrays and ring positions a checkpoint keeps (with the sampling generator's state).
    STATE = ("frames", "actions", "rewards", "terminated", "valid", "age", "head", "pending")

    def __init__(
        self,
        obs_shape,
        obs_dtype,
        num_envs: int,
        buffer_size: int,
        num_actions: int,
        seed: int | np.random.SeedSequence = 0,
    ):
        self.stacked = len(obs_shape) == 3  # (stack, H, W) images; anything else is stored whole
        self.stack = obs_shape[0] if self.stacked else 1
        frame_shape = tuple(obs_shape[1:]) if self.stacked else tuple(obs_shape)
        self.num_envs = num_envs
        # One slot per env holds the current observation, which starts no transition yet.
        self.capacity = -(-buffer_size // num_envs) + 1
        action_dtype = np.uint8 if num_actions <= 256 else np.int64
        per_slot = (
            int(np.prod(frame_shape)) * np.dtype(obs_dtype).itemsize + np.dtype(action_dtype).itemsize + 4 + 1 + 1 + 1
        )  # reward float32, terminated, valid, age
        self.nbytes = num_envs * self.capacity * per_slot
        available = available_memory()
        reserve = 1 << 30  # for the network, the envs and the process itself
        if available is not None and self.nbytes + reserve > available:
            fits = max(0, (available - reserve) // per_slot - num_envs)
            raise SystemExit(
                f"error: a replay buffer of {buffer_size:,} transitions needs {self.nbytes / 1e9:.2f} GB "
                f"({per_slot:,} bytes each) plus {reserve / 1e9:.1f} GB to spare, but only {available / 1e9:.2f} GB "
                f"of memory is available; lower --buffer-size (about {fits:,} would fit)."
            )
        shape = (num_envs, self.capacity)
        self.frames = np.zeros(shape + frame_shape, dtype=obs_dtype)
        self.actions = np.zeros(shape, dtype=action_dtype)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.terminated = np.zeros(shape, dtype=bool)
        self.valid = np.zeros(shape, dtype=bool)  # the slot starts a transition whose next frame is stored
        self.age = np.zeros(shape, dtype=np.uint8)  # older frames of the same episode, capped at stack - 1
        self.head = np.zeros(num_envs, dtype=np.int64)  # slots used so far; head % capacity holds the current obs
        self.pending = np.ones(num_envs, dtype=bool)  # the current obs starts an episode and is not stored yet
        self.env_index = np.arange(num_envs)
        self.rng = np.random.default_rng(seed)

    def state(self) -> dict:
        """What a checkpoint keeps, for an exact resume: the arrays (as tensors sharing their memory, which
        torch.save writes without the copy that pickling numpy arrays makes) and the sampler's state."""
        return {name: torch.from_numpy(getattr(self, name)) for name in self.STATE} | {
            "rng": self.rng.bit_generator.state
        }

    def load_state(self, state: dict):
        for name in self.STATE:
            getattr(self, name)[...] = state[name].numpy()
        self.rng.bit_generator.state = state["rng"]

    def start_new_episodes(self):
        """Every env starts a new episode (fresh Atari games after a resume), as after a reset in add."""
        self.head += ~self.pending  # (an env that reset in the checkpoint's last step already moved on)
        self.valid[self.env_index, self.head % self.capacity] = False
        self.pending[:] = True

    def _newest(self, obs: np.ndarray) -> np.ndarray:
        return obs[:, -1] if self.stacked else obs

    def add(self, obs, actions, rewards, terminated, next_obs, reset):
        """One vector step of every env: obs before the actions, the real next obs (VecEnv's final_obs,
        so a time-limit truncation is no termination) and `reset`, the envs that began a new episode."""
        e, slot = self.env_index, self.head % self.capacity
        if self.pending.any():  # the first observation of an episode: zeros before its newest frame
            p = self.pending
            self.frames[e[p], slot[p]] = self._newest(obs[p])
            self.age[e[p], slot[p]] = 0
        self.actions[e, slot] = actions
        self.rewards[e, slot] = rewards
        self.terminated[e, slot] = terminated
        after = (slot + 1) % self.capacity
        self.frames[e, after] = self._newest(next_obs)
        self.age[e, after] = np.minimum(self.age[e, slot] + 1, self.stack - 1)
        self.valid[e, after] = False
        self.valid[e, slot] = True
        reset = np.asarray(reset, dtype=bool)
        self.head += 1 + reset  # after a reset the final frame keeps its slot; the new episode takes the next
        if reset.any():
            self.valid[e[reset], self.head[reset] % self.capacity] = False
        self.pending = reset.copy()

    def __len__(self) -> int:
        """The number of transitions that can be sampled."""
        return int(self.sampleable().sum())

    def _complete(self, env, slot) -> np.ndarray:
        """Whether (env, slot) starts a transition whose frames are all still in the ring."""
        ok = self.valid[env, slot]
        wrapped = self.head[env] >= self.capacity
        # In a ring that went round, the slots after the current one are the oldest: a slot's older
        # frames may already be overwritten by the newest ones.
        older_kept = (slot - self.head[env] - 1) % self.capacity
        return ok & (~wrapped | (older_kept >= self.age[env, slot]))

    def sampleable(self) -> np.ndarray:
        """(num_envs, capacity) mask of the slots a sample may return."""
        env, slot = np.meshgrid(self.env_index, np.arange(self.capacity), indexing="ij")
        return self._complete(env, slot)

    def sample(self, batch_size: int):
        """Uniform with replacement: (obs, actions, rewards, terminated, next_obs) as numpy arrays."""
        return self.gather(*self.sample_slots(batch_size))

    def sample_slots(self, batch_size: int, rng: np.random.Generator | None = None):
        """(env, slot) of batch_size transitions drawn uniformly, with replacement, among the complete ones
        (drawn with `rng` where given, leaving the buffer's own generator untouched)."""
        rng = self.rng if rng is None else rng
        used = np.minimum(self.head, self.capacity)
        ends = np.cumsum(used)
        env, slot = np.zeros(batch_size, dtype=np.int64), np.zeros(batch_size, dtype=np.int64)
        todo = np.arange(batch_size)
        for _ in range(1000):  # redraw the few that fall on a slot that starts no complete transition
            flat = rng.integers(0, ends[-1], len(todo))
            env[todo] = np.searchsorted(ends, flat, side="right")
            slot[todo] = flat - (ends[env[todo]] - used[env[todo]])
            todo = todo[~self._complete(env[todo], slot[todo])]
            if len(todo) == 0:
                return env, slot
        raise RuntimeError("the replay buffer holds no complete transition yet")

    def gather(self, env, slot):
        """The transitions starting at (env, slot): stacks rebuilt from the ring, zeros before an episode's start."""
        back = np.arange(self.stack - 1, -2, -1)  # stack-1 ... 0 frames back from slot, then -1: the next frame
        window = self.frames[env[:, None], (slot[:, None] - back) % self.capacity]
        if self.stacked:
            window[back[None, :] > self.age[env, slot][:, None]] = 0
            obs, next_obs = window[:, :-1], window[:, 1:]
        else:
            obs, next_obs = window[:, 0], window[:, 1]
        return (
            obs,
            self.actions[env, slot].astype(np.int64),
            self.rewards[env, slot],
            self.terminated[env, slot],
            next_obs,
        )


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
    """Refuse sizes that cannot work before any env or network is built (and set --eval-epsilon's default)."""
    if not 0.0 <= args.end_e <= 1.0 or not 0.0 <= args.start_e <= 1.0 or not 0.0 <= args.exploration_fraction <= 1.0:
        raise SystemExit("error: --start-e, --end-e and --exploration-fraction must lie in [0, 1].")
    if args.eval_epsilon is None:  # CleanRL evaluates at its final exploration epsilon
        args.eval_epsilon = args.end_e
    check_shared_args(args)
    for name in (
        "total_timesteps",
        "num_envs",
        "buffer_size",
        "batch_size",
        "train_frequency",
        "target_network_frequency",
        "eval_episodes",
    ):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}.")
    if args.num_eval_envs < 0 or args.checkpoint_every < 0:
        raise SystemExit("error: --num-eval-envs and --checkpoint-every must be 0 or more.")
    if args.representation_every <= 0:
        raise SystemExit(f"error: --representation-every must be positive, got {args.representation_every}.")
    if args.learning_starts < args.batch_size:
        raise SystemExit(
            f"error: --learning-starts {args.learning_starts} is less than --batch-size {args.batch_size}."
        )
    if args.buffer_size < args.batch_size:
        raise SystemExit(f"error: --buffer-size {args.buffer_size} is less than --batch-size {args.batch_size}.")
    if args.buffer_size < 8 * args.num_envs:
        raise SystemExit(
            f"error: --buffer-size {args.buffer_size} leaves under 8 transitions to each of the {args.num_envs} envs."
        )
    if args.total_timesteps < args.num_envs:
        raise SystemExit(
            f"error: --total-timesteps {args.total_timesteps} is less than one step of the {args.num_envs} envs."
        )
    if not 0.0 <= args.gamma <= 1.0 or not 0.0 < args.tau <= 1.0:
        raise SystemExit("error: --gamma must lie in [0, 1] and --tau in (0, 1].")
    if args.n_atoms < 2:
        raise SystemExit(f"error: --n-atoms must be 2 or more, got {args.n_atoms}.")
    if not args.v_min < args.v_max:
        raise SystemExit(f"error: --v-min {args.v_min} must be less than --v-max {args.v_max}.")
    if args.learning_rate <= 0:
        raise SystemExit(f"error: --learning-rate must be positive, got {args.learning_rate}.")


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


def evaluate_saved_model(args, saved: dict, device: torch.device, precision_note: str):
    """--eval-model: the network of the file plays the games of a final evaluation, in a run folder of its own;
    no training envs, no replay memory."""
    run_name = f"{args.env_id.replace('ALE/', '')}__{args.exp_name}-eval__{args.seed}__{int(time.time())}"
    probe = VecEnv(args.env_id, 1, args.seed)  # the observation shape and the number of actions of the game
    obs_shape, num_actions = probe.single_observation_space.shape, probe.num_actions
    probe.close()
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
    final_evaluation(q_network, args, run_name, writer, device, RELAUNCH)
    writer.close()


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


def compile_networks(q_network: nn.Module, target_network: nn.Module, device: torch.device):
    """The (acting, training logits, target logits) passes under --compile, sharing the eager networks'
    parameters, and what --compile did. On a GPU all three are compiled with CUDA graphs ("reduce-overhead").
    On the CPU the Hadamax blocks of both networks are fused (fuse_hadamax_blocks); with another encoder
    only the no-grad passes are compiled, since Inductor's backward of a whole network is slower than eager
    (docs/speed.md). Acting batches vary (only exploiting envs need the network), so their shapes are left dynamic."""
    if device.type == "cuda":
        mode = "reduce-overhead"
        return (
            torch.compile(q_network, mode=mode),
            torch.compile(q_network.logits, mode=mode),
            torch.compile(target_network.logits, mode=mode),
            "--compile: compiled with CUDA graphs",
        )
    fused, note = fuse_hadamax_blocks(q_network)
    if fused:
        fuse_hadamax_blocks(target_network)
        return q_network, q_network.logits, target_network.logits, f"--compile: {note} in both networks"
    return (
        torch.compile(q_network),
        q_network.logits,
        torch.compile(target_network.logits),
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
