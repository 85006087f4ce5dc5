"""
The time of one batch-256 gradient step of V-Simba beside DrQ-v2, SB3's SAC and a bare PyTorch loop.

Six updates on ``(9, 84, 84)`` uint8 frame stacks with 6-d actions, in one process:

- (a) ``VSimbaSAC("CnnPolicy")``: ``model.train(1, 256)`` on a filled ``FrameStackReplayBuffer`` (sampling, random
  shift, actor, temperature, critic + encoder, target update, logging: everything one step of ``learn()`` updates);
- (b) ``VSimbaSAC(DrQv2Policy)``: the same, with DrQ-v2's networks (``sb3_vsimba.baselines.drqv2``);
- (c) SB3's stock ``SAC("CnnPolicy")`` (NatureCNN actor and twin critics with their own encoders, a target
  encoder, SB3's ``ReplayBuffer``, no augmentation);
- (d) the V-Simba networks and losses of (a) as a bare PyTorch loop: no SB3 class, the batch drawn by
  ``index_select`` from tensors in memory, the reference for the cost of the SB3 integration;
- (e) (a) with ``compile=True`` (the networks compiled, the step around them eager) and (f) (a) with
  ``compile="update"`` (the whole gradient step one compiled function, on CUDA a CUDA graph). The graphs are compiled
  during ``--warmup`` (minutes on a CPU).

The variants are timed in turn, ``--steps`` gradient steps each per repetition, ``--repeats`` times, so that load
from other processes hits all of them alike; the table gives the median step time of each and the ratios of (a) to
the others. On CUDA each step ends with a synchronisation (``train()`` has one for its logs; the bare loop and the
timer add one), so the times are device times.

    nice -n 5 python benchmarks/update_speed.py [--device cpu] [--threads 1] [--repeats 7] [--steps 2]
        [--variants abcdef] [--compile] [--storage-device cuda]
    python benchmarks/update_speed.py --profile a     # torch.profiler table of (a), the top operators
    python benchmarks/update_speed.py --dispatches --variants aef   # calls per gradient step (see dispatches())
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecFrameStack
from torch import nn

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.augmentations import random_shift
from sb3_vsimba.distributional import categorical_loss, categorical_td_target
from sb3_vsimba.policies import LOG_STD_MAX, LOG_STD_MIN, VSimbaQNetworks, default_optimizer_kwargs
from sb3_vsimba.torch_layers import ResidualMLP, VSimbaEncoder, orthogonal_init

FRAME = (3, 84, 84)
N_STACK = 3
ACTION_DIM = 6
BATCH_SIZE = 256
NAMES = {
    "a": "VSimbaSAC CnnPolicy",
    "b": "VSimbaSAC DrQv2Policy",
    "c": "SB3 SAC CnnPolicy",
    "d": "V-Simba, bare PyTorch loop",
    "e": "VSimbaSAC CnnPolicy, compile=True",
    "f": 'VSimbaSAC CnnPolicy, compile="update"',
}
#: Profiler events that are a call of a compiled region: a compiled frame's (forward) graph, a backward graph.
REGION_EVENTS = ("Torch-Compiled Region", "CompiledFunction")


class RandomFrames(gym.Env):
    """RGB frames drawn from a small bank of random images, random rewards, 500-step episodes (DMC's length)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        seed: int = 0,
        episode_length: int = 500,
        frame: tuple[int, int, int] = FRAME,
        action_dim: int = ACTION_DIM,
    ):
        self.observation_space = spaces.Box(0, 255, frame, np.uint8)
        self.action_space = spaces.Box(-1, 1, (action_dim,), np.float32)
        self.bank = np.random.default_rng(seed).integers(0, 256, (32, *frame), dtype=np.uint8)
        self.episode_length = episode_length
        self._t = 0

    def _frame(self) -> np.ndarray:
        return self.bank[self.np_random.integers(len(self.bank))]

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        return self._frame(), float(self.np_random.normal()), False, self._t >= self.episode_length, {}


def frame_stack_env(seed: int, frame: tuple[int, int, int] = FRAME, action_dim: int = ACTION_DIM) -> VecEnv:
    env = DummyVecEnv([lambda: RandomFrames(seed, frame=frame, action_dim=action_dim)])
    return VecFrameStack(env, N_STACK, channels_order="first")


def sb3_update(
    model_class: type[SAC],
    policy: str | type,
    fill: int,
    device: th.device,
    seed: int,
    batch_size: int = BATCH_SIZE,
    frame: tuple[int, int, int] = FRAME,
    action_dim: int = ACTION_DIM,
    **kwargs: Any,
) -> tuple[SAC, Callable[[], None]]:
    """A model whose replay buffer holds ``fill`` transitions of ``N_STACK`` stacked frames of shape ``frame`` with
    ``action_dim``-d actions, and its one-gradient-step update on ``batch_size`` of them."""
    model = model_class(
        policy,
        frame_stack_env(seed, frame, action_dim),
        buffer_size=fill,
        learning_starts=fill,
        batch_size=batch_size,
        device=device,
        seed=seed,
        **kwargs,
    )
    model.learn(fill)  # uniformly random actions only: fills the buffer, sets up the logger, no update yet
    return model, lambda: model.train(gradient_steps=1, batch_size=batch_size)


class BareVSimbaUpdate:
    """
    V-Simba's update (docs/recipe.md, Who trains what, Losses, Optimiser) as a plain PyTorch loop over the package's
    network modules, with none of SB3's classes: the actor's squashed Gaussian is written out, the batch comes from
    tensors already on the device.

    :param device: where the networks and the data live
    :param capacity: transitions held in memory
    :param seed: seed of the data and the networks
    """

    def __init__(self, device: th.device, capacity: int, seed: int = 0):
        gen = th.Generator().manual_seed(seed)
        th.manual_seed(seed)
        obs_space = spaces.Box(0, 255, (N_STACK * FRAME[0], *FRAME[1:]), np.uint8)
        self.encoder = VSimbaEncoder(obs_space, input_normalization="channel").to(device)  # as on the paper's envs
        self.actor_trunk = ResidualMLP(self.encoder.features_dim, 128, 1)
        self.mu, self.log_std = nn.Linear(128, ACTION_DIM), nn.Linear(128, ACTION_DIM)
        self.actor = nn.ModuleList([self.actor_trunk, self.mu, self.log_std]).to(device)
        self.actor.apply(orthogonal_init)
        self.critic = VSimbaQNetworks(self.encoder.features_dim, ACTION_DIM).to(device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = th.tensor(math.log(0.01), device=device, requires_grad=True)
        self.target_entropy = -0.5 * ACTION_DIM
        self.gamma, self.tau = 0.99, 5e-3
        hp = dict(lr=1e-4, **default_optimizer_kwargs(th.optim.AdamW))
        self.actor_optimizer = th.optim.AdamW(self.actor.parameters(), **hp)
        self.critic_optimizer = th.optim.AdamW([*self.encoder.parameters(), *self.critic.parameters()], **hp)
        self.alpha_optimizer = th.optim.AdamW([self.log_alpha], **hp)
        shape = (capacity, *obs_space.shape)
        self.obs = th.randint(0, 256, shape, dtype=th.uint8, generator=gen).to(device)
        self.next_obs = th.randint(0, 256, shape, dtype=th.uint8, generator=gen).to(device)
        self.actions = (th.rand(capacity, ACTION_DIM, generator=gen) * 2 - 1).to(device)
        self.rewards = th.randn(capacity, 1, generator=gen).to(device)
        self.discounts = (self.gamma ** th.randint(1, 4, (capacity, 1), generator=gen).float()).to(device)
        self.dones = th.zeros(capacity, 1, device=device)
        self.device = device

    def sample_actions(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Tanh-squashed Gaussian actions and their log-probabilities."""
        latent = self.actor_trunk(features)
        mean = self.mu(latent)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (th.tanh(self.log_std(latent)) + 1.0)
        std = log_std.exp()
        noise = th.randn_like(mean)
        actions = th.tanh(mean + std * noise)
        log_prob = (-0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return actions, log_prob - th.log(1 - actions.square() + 1e-6).sum(-1)

    def __call__(self) -> None:
        index = th.randint(0, self.obs.shape[0], (BATCH_SIZE,), device=self.device)
        # uint8 straight into the encoder, as VSimbaSAC's policy passes it (it scales pixels itself).
        obs = random_shift(self.obs.index_select(0, index))
        next_obs = random_shift(self.next_obs.index_select(0, index))
        actions, rewards = self.actions[index], self.rewards[index]
        discounts, dones = self.discounts[index], self.dones[index]
        features = self.encoder(obs)
        with th.no_grad():
            next_features = self.encoder(next_obs)

        alpha = self.log_alpha.detach().exp()
        actions_pi, log_prob = self.sample_actions(features.detach())
        actor_loss = (alpha * log_prob - self.critic.q_values(features.detach(), actions_pi)[0]).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward(inputs=list(self.actor.parameters()))
        self.actor_optimizer.step()

        entropy = -log_prob.detach().mean()
        alpha_loss = self.log_alpha.exp() * (entropy - self.target_entropy)
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()

        alpha = self.log_alpha.detach().exp()
        with th.no_grad():
            next_actions, next_log_prob = self.sample_actions(next_features)
            next_probs = th.softmax(self.critic_target(next_features, next_actions)[0], dim=-1)
            target = categorical_td_target(
                rewards, discounts, dones, next_probs, -alpha * next_log_prob[:, None], self.critic.support
            )
        critic_loss = categorical_loss(self.critic(features, actions)[0], target)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        with th.no_grad():
            th._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.tau)
        if self.device.type == "cuda":
            # What train() does once per call to log its losses: one host synchronisation.
            th.stack([actor_loss.detach(), critic_loss.detach(), alpha_loss.detach()]).cpu()


def build(
    variants: str, device: th.device, fill: int, seed: int, compile_a: bool, storage_device: str | None = None
) -> dict[str, Callable[[], None]]:
    from sb3_vsimba.baselines.drqv2 import DrQv2Policy

    # FrameStackReplayBuffer's frames on the GPU: batches are gathered there, no host-to-device copy of pixels.
    buffer = {"replay_buffer_kwargs": {"storage_device": storage_device}} if storage_device else {}
    updates: dict[str, Callable[[], None]] = {}
    # The paper's envs' input normalisation (this synthetic env would get "frame": docs/recipe.md, Encoder).
    paper = {"policy_kwargs": {"input_normalization": "channel"}}
    compiled = {"a": compile_a, "e": True, "f": "update"}
    for key in variants:
        if key in compiled:
            _, updates[key] = sb3_update(
                VSimbaSAC, "CnnPolicy", fill, device, seed, compile=compiled[key], **buffer, **paper
            )
        elif key == "b":
            _, updates[key] = sb3_update(VSimbaSAC, DrQv2Policy, fill, device, seed, **buffer)
        elif key == "c":
            _, updates[key] = sb3_update(SAC, "CnnPolicy", fill, device, seed)
        elif key == "d":
            updates[key] = BareVSimbaUpdate(device, fill, seed)
        else:
            raise ValueError(f"Unknown variant {key!r}: choose among {', '.join(NAMES)}")
    return updates


def timed(update: Callable[[], None], device: th.device) -> tuple[float, float]:
    """Wall time and process CPU time (all threads, user + system) of one update."""
    start, start_cpu = time.perf_counter(), time.process_time()
    update()
    if device.type == "cuda":
        th.cuda.synchronize(device)
    return time.perf_counter() - start, time.process_time() - start_cpu


def profile(update: Callable[[], None], device: th.device, steps: int, rows: int) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    for _ in range(2):
        update()
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with torch_profile(activities=activities) as prof:
        for _ in range(steps):
            timed(update, device)
    sort_by = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(prof.key_averages().table(sort_by=sort_by, row_limit=rows))


def dispatches(update: Callable[[], None], device: th.device, steps: int) -> dict[str, float]:
    """What one call of ``update`` dispatches, as ``torch.profiler`` records it, averaged over ``steps`` calls:

    - ``regions``: calls of compiled regions, forward and backward graphs counted apart (inductor's
      ``Torch-Compiled Region`` events and AOTAutograd's ``CompiledFunction`` / ``CompiledFunctionBackward`` not inside
      another region);
    - ``aten_outside``: top-level aten calls outside the regions: ``aten::`` events that no other ``aten::`` event or
      region encloses (the backward's included: autograd nodes, not aten calls, enclose them);
    - ``aten_all_outside``: every aten call outside the regions, nested ones included;
    - on CUDA, ``launches`` (kernel launches, graph launches and copies the host issues: ``cudaLaunchKernel``,
      ``cuLaunchKernel``, ``cudaGraphLaunch``, ``cudaMemcpyAsync``, ``cudaMemsetAsync`` and their variants) and
      ``kernels`` (kernels the device ran).

    :param update: one gradient step (warmed up: compiled already)
    :param device: where it runs
    :param steps: calls profiled
    :return: the counts per call
    """
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with torch_profile(activities=activities) as prof:
        for _ in range(steps):
            timed(update, device)
    counts = dict.fromkeys(("regions", "aten_outside", "aten_all_outside"), 0.0)
    if device.type == "cuda":
        counts.update(launches=0.0, kernels=0.0)
    launch_calls = ("cudaLaunchKernel", "cuLaunchKernel", "cudaGraphLaunch", "cudaMemcpyAsync", "cudaMemsetAsync")
    for event in prof.events():
        if event.device_type == th.autograd.DeviceType.CUDA:
            counts["kernels"] += 1
            continue
        ancestors = []
        parent = event.cpu_parent
        while parent is not None:
            ancestors.append(parent.name)
            parent = parent.cpu_parent
        in_region = any(name.startswith(REGION_EVENTS) for name in ancestors)
        if event.name.startswith(REGION_EVENTS) and not in_region:
            counts["regions"] += 1
        elif event.name.startswith("aten::") and not in_region:
            counts["aten_all_outside"] += 1
            counts["aten_outside"] += not any(name.startswith("aten::") for name in ancestors)
        elif device.type == "cuda" and event.name.startswith(launch_calls):
            counts["launches"] += 1
    return {key: value / steps for key, value in counts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=7, help="rounds over all variants")
    parser.add_argument("--steps", type=int, default=3, help="timed gradient steps per variant per round")
    parser.add_argument("--warmup", type=int, default=2, help="untimed gradient steps per variant first")
    parser.add_argument("--fill", type=int, default=1000, help="transitions in each replay buffer")
    parser.add_argument("--variants", default="abcd", help="which of a, b, c, d, e, f to run (e.g. 'aef')")
    parser.add_argument("--compile", action="store_true", help="(a) with VSimbaSAC(..., compile=True)")
    parser.add_argument("--storage-device", help="FrameStackReplayBuffer storage_device of (a) and (b), e.g. cuda")
    parser.add_argument("--profile", metavar="VARIANT", help="print the torch.profiler table of one variant")
    parser.add_argument("--dispatches", action="store_true", help="print the calls per gradient step of each variant")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    device = th.device(args.device)
    if args.threads is not None:
        th.set_num_threads(args.threads)

    if args.profile:
        update = build(args.profile, device, args.fill, args.seed, args.compile, args.storage_device)[args.profile]
        profile(update, device, args.steps, rows=25)
        return

    updates = build(args.variants, device, args.fill, args.seed, args.compile, args.storage_device)
    for update in updates.values():
        for _ in range(args.warmup):
            timed(update, device)
    if args.dispatches:
        print("| variant | update | compiled-region calls | top-level aten calls outside | all aten calls outside |")
        print("|---|---|---|---|---|")
        for key, update in updates.items():
            counts = dispatches(update, device, args.steps)
            print(
                f"| ({key}) | {NAMES[key]} | {counts['regions']:.0f} | {counts['aten_outside']:.0f} "
                f"| {counts['aten_all_outside']:.0f} |"
            )
        return
    times: dict[str, list[tuple[float, float]]] = {key: [] for key in updates}
    for _ in range(args.repeats):
        for key, update in updates.items():
            times[key] += [timed(update, device) for _ in range(args.steps)]
    report(times, device, args)


def report(times: dict[str, list[tuple[float, float]]], device: th.device, args: argparse.Namespace) -> None:
    gpu = f" ({th.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    print(f"device {device}{gpu}, {th.get_num_threads()} threads, torch {th.__version__}, batch {BATCH_SIZE}, ", end="")
    extras = (", (a) compiled" if args.compile else "") + (
        f", frames stored on {args.storage_device}" if args.storage_device else ""
    )
    print(f"{args.repeats} rounds x {args.steps} steps per variant{extras}")
    print("| variant | update | wall ms (median) | wall IQR | CPU ms (median) |\n|---|---|---|---|---|")
    medians: dict[str, tuple[float, float]] = {}
    for key, values in times.items():
        wall, cpu = ([v[i] for v in values] for i in (0, 1))
        medians[key] = statistics.median(wall), statistics.median(cpu)
        q1, _, q3 = statistics.quantiles(wall, n=4)
        print(
            f"| ({key}) | {NAMES[key]} | {1e3 * medians[key][0]:.0f} | {1e3 * q1:.0f}-{1e3 * q3:.0f} "
            f"| {1e3 * medians[key][1]:.0f} |"
        )
    for index, what in enumerate(("wall", "CPU")):
        ratios = [f"a/{k} = {medians['a'][index] / medians[k][index]:.3f}" for k in medians if k != "a"]
        if "a" in medians and ratios:
            print(f"{what} time ratios: {', '.join(ratios)}")
    if "a" in times and args.repeats > 1:
        # The spread: the ratio within each round, where the load hit the variants of the round alike.
        for key in (k for k in times if k != "a"):
            per_round = sorted(
                statistics.median(v[0] for v in times["a"][r * args.steps : (r + 1) * args.steps])
                / statistics.median(v[0] for v in times[key][r * args.steps : (r + 1) * args.steps])
                for r in range(args.repeats)
            )
            q1, _, q3 = statistics.quantiles(per_round, n=4) if len(per_round) > 2 else (per_round[0],) * 3
            print(
                f"wall a/{key} per round: median {statistics.median(per_round):.3f}, IQR {q1:.3f}-{q3:.3f}, "
                f"range {per_round[0]:.3f}-{per_round[-1]:.3f} ({args.repeats} rounds)"
            )


if __name__ == "__main__":
    main()
