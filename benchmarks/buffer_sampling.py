"""
Batch-256 n-step-3 sampling speed of FrameStackReplayBuffer beside SB3's NStepReplayBuffer
(docs/recipe.md, Replay memory).

Both buffers hold the same synthetic DMC-like data (84x84 RGB, frame stack 3, 500-step episodes padded with
the reset frame), SB3's as full stacked obs and next_obs. Timings alternate between the buffers, in the same
run, and report the median over rounds. ``sample`` includes the conversion to torch tensors on ``--device``.

    python benchmarks/buffer_sampling.py [--capacity 10000] [--rounds 20] [--device cpu] [--storage-device cuda]
"""

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch as th
from buffer_memory import frame_bank, spaces_for, synthetic_transitions
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_vsimba.buffers import FrameStackReplayBuffer

BATCH_SIZE = 256
N_STEPS = 3


class CopyingFrameStack(FrameStackReplayBuffer):
    """FrameStackReplayBuffer converting batches as SB3 does (a second copy), to separate that saving out."""

    def to_torch(self, array: np.ndarray | th.Tensor, copy: bool = True) -> th.Tensor:
        return super().to_torch(array, copy=copy)


def batches_per_second(sample: Callable[[], object], device: th.device, calls: int) -> float:
    sample()  # warm-up
    if device.type == "cuda":
        th.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(calls):
        sample()
    if device.type == "cuda":
        th.cuda.synchronize(device)
    return calls / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--capacity", type=int, default=10_000, help="transitions (SB3's copy: 127 kB each)")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--calls", type=int, default=10, help="sample() calls per buffer per round")
    parser.add_argument("--device", default="cpu", help="device of the sampled batches")
    parser.add_argument("--storage-device", help="also time a FrameStackReplayBuffer with torch storage there")
    args = parser.parse_args()
    device = th.device(args.device)

    observation_space, action_space = spaces_for()
    kwargs = dict(device=device, n_steps=N_STEPS, gamma=0.99)
    buffers: dict[str, NStepReplayBuffer] = {
        "SB3 NStepReplayBuffer": NStepReplayBuffer(args.capacity, observation_space, action_space, **kwargs),
        "FrameStackReplayBuffer": FrameStackReplayBuffer(args.capacity, observation_space, action_space, **kwargs),
        "FrameStack, SB3's copying to_torch": CopyingFrameStack(
            args.capacity, observation_space, action_space, **kwargs
        ),
    }
    if args.storage_device:
        buffers[f"FrameStack, {args.storage_device} storage"] = FrameStackReplayBuffer(
            args.capacity, observation_space, action_space, storage_device=args.storage_device, **kwargs
        )
    for transition in synthetic_transitions(frame_bank(), args.capacity + args.capacity // 10, 500, "reset"):
        for buffer in buffers.values():
            buffer.add(*transition)

    # The same indices give the same batch: the timed buffers hold the same data.
    reference, *others = buffers.values()
    for other in others:
        np.random.seed(0)
        expected = reference.sample(BATCH_SIZE)
        np.random.seed(0)
        got = other.sample(BATCH_SIZE)
        assert all(th.equal(a, b) for a, b in zip(expected, got, strict=True))

    rates: dict[str, list[float]] = {name: [] for name in buffers}
    for _ in range(args.rounds):
        for name, buffer in buffers.items():
            rates[name].append(batches_per_second(lambda b=buffer: b.sample(BATCH_SIZE), device, args.calls))
    sb3 = float(np.median(rates["SB3 NStepReplayBuffer"]))
    print(
        f"batch {BATCH_SIZE}, n-step {N_STEPS}, capacity {args.capacity}, batches on {device}; median of {args.rounds}"
    )
    print(f"{'buffer':<34}{'batches/s':>10}{'samples/s':>11}{'vs SB3':>8}")
    for name, rate in rates.items():
        median = float(np.median(rate))
        print(f"{name:<34}{median:>10.1f}{median * BATCH_SIZE:>11.0f}{median / sb3:>8.2f}")


if __name__ == "__main__":
    main()
