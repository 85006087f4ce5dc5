"""
Bytes per transition of FrameStackReplayBuffer at full capacity, beside SB3's ReplayBuffer
(docs/recipe.md, Replay memory).

84x84 RGB frames, frame stack 3, 6-d actions. The buffer is filled past capacity (so it has wrapped) with
synthetic episodes; its figure is measured twice: the bytes of every array it holds, and the growth of the
process's resident memory (RSS) from before construction to after filling. SB3's figure is the bytes of the
arrays of a ReplayBuffer for the same data at a small capacity, scaled (it would need 63.5 GB at 500k).

    python benchmarks/buffer_memory.py [--capacity 50000] [--scenarios dmc metaworld adroit]
"""

import argparse
from collections.abc import Iterator

import numpy as np
import psutil
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_vsimba.buffers import FrameStackReplayBuffer

FRAME = (3, 84, 84)
N_STACK = 3
ACTION_DIM = 6
PAPER_TRANSITIONS = 500_000  # 1M env steps with action repeat 2
# Agent steps per episode and frame-stack padding of the paper's suites (docs/recipe.md, Environment pipeline).
SCENARIOS = {
    "dmc": ("DMC: 500 steps, reset pad", 500, "reset"),
    "metaworld": ("MW: 250 steps, zero pad", 250, "zeros"),
    "adroit": ("Adroit: 100 steps, zeros", 100, "zeros"),
}


def spaces_for(frame: tuple[int, ...] = FRAME, n_stack: int = N_STACK) -> tuple[spaces.Box, spaces.Box]:
    stacked = spaces.Box(0, 255, (n_stack * frame[0], *frame[1:]), np.uint8)
    return stacked, spaces.Box(-1, 1, (ACTION_DIM,), np.float32)


def frame_bank(seed: int = 0) -> np.ndarray:
    """Random frames to draw from, so that generating frames costs neither time nor memory in the loop."""
    return np.random.default_rng(seed).integers(0, 256, (64, *FRAME), dtype=np.uint8)


def synthetic_transitions(
    frames: np.ndarray, n_transitions: int, episode_length: int, padding: str, seed: int = 0
) -> Iterator[tuple[np.ndarray, ...]]:
    """
    One env's transitions as SB3's off-policy loop passes them to ``add``: frames drawn from ``frames``, a frame
    stack padded with zeros (SB3's VecFrameStack) or with copies of the reset frame (DMC), episodes ending in
    truncation.
    """
    rng = np.random.default_rng(seed)

    def frame() -> np.ndarray:
        return frames[rng.integers(len(frames))]

    t = 0
    for _ in range(n_transitions):
        if t == 0:
            reset = frame()
            stack = [np.zeros_like(reset) if padding == "zeros" else reset] * (N_STACK - 1) + [reset]
        t += 1
        next_stack = [*stack[1:], frame()]
        end = t == episode_length
        infos = [{"TimeLimit.truncated": end}]
        action = rng.uniform(-1, 1, (1, ACTION_DIM)).astype(np.float32)
        yield (
            np.concatenate(stack)[None],
            np.concatenate(next_stack)[None],
            action,
            rng.normal(size=1).astype(np.float32),
            np.array([end]),
            infos,
        )
        stack = next_stack
        if end:
            t = 0


def held_bytes(buffer: FrameStackReplayBuffer) -> int:
    """Bytes of every array and tensor the buffer (and its episode-start store) holds."""
    held = [*vars(buffer).values(), *vars(buffer.start_frames).values()]
    return sum(a.nbytes for a in held if isinstance(a, np.ndarray | th.Tensor))


def sb3_bytes_per_transition(capacity: int = 1000) -> float:
    observation_space, action_space = spaces_for()
    buffer = ReplayBuffer(capacity, observation_space, action_space, handle_timeout_termination=True)
    arrays = (buffer.observations, buffer.next_observations, buffer.actions, buffer.rewards, buffer.dones)
    return sum(a.nbytes for a in (*arrays, buffer.timeouts)) / capacity


def measure(capacity: int, episode_length: int, padding: str) -> tuple[float, float]:
    """(held bytes, RSS growth) per transition after filling past capacity."""
    process = psutil.Process()
    frames = frame_bank()
    rss_before = process.memory_info().rss
    buffer = FrameStackReplayBuffer(capacity, *spaces_for(), n_stack=N_STACK)
    for transition in synthetic_transitions(frames, capacity + capacity // 10, episode_length, padding):
        buffer.add(*transition)
    assert buffer.full
    return held_bytes(buffer) / capacity, (process.memory_info().rss - rss_before) / capacity


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--capacity", type=int, default=50_000, help="transitions (50k: about 1.1 GB)")
    parser.add_argument("--scenarios", nargs="+", choices=list(SCENARIOS), default=list(SCENARIOS))
    args = parser.parse_args()

    frame_bytes = int(np.prod(FRAME))
    other_bytes = ACTION_DIM * 4 + 3 * 4  # action, reward, done, timeout as SB3 stores them
    bound = 1.02 * frame_bytes + other_bytes
    sb3 = sb3_bytes_per_transition()
    print(f"84x84 RGB, frame stack {N_STACK}, {ACTION_DIM}-d actions; capacity {args.capacity} transitions")
    print(f"one frame {frame_bytes} B; bound 1.02 x frame + action/reward/flags = {bound:.0f} B/transition")
    sb3_gb = sb3 * PAPER_TRANSITIONS / 1e9
    print(f"SB3 ReplayBuffer (obs + next_obs stacks): {sb3:.0f} B/transition, {sb3_gb:.1f} GB for 500k transitions")
    print(f"{'episodes':<26}{'held B/tr':>10}{'RSS B/tr':>10}{'x frame':>9}{'GB @500k':>10}{'SB3/ours':>10}  bound")
    for scenario in args.scenarios:
        name, length, padding = SCENARIOS[scenario]
        held, rss = measure(args.capacity, length, padding)
        worst = max(held, rss)
        print(
            f"{name:<26}{held:>10.0f}{rss:>10.0f}{(worst - other_bytes) / frame_bytes:>9.4f}"
            f"{worst * PAPER_TRANSITIONS / 1e9:>10.2f}{sb3 / worst:>10.2f}  {'ok' if worst <= bound else 'EXCEEDED'}"
        )


if __name__ == "__main__":
    main()
