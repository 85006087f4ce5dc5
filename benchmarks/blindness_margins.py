"""How far the blindness check's threshold lies from what encoders give on real frames (docs/guide/diagnostics.md,
``train/blind_pairs``). The check calls a pair of frames that differ blind when its features' difference, relative
to the features' root mean square, is below ``1e-3`` times the frames' root-mean-square difference
(:func:`sb3_vsimba.diagnostics.blind_pair_fraction`); this prints that ratio's smallest value over the pairs that
differ, per env and input normalisation, at initialisation (seed 0).

Frames: the first 33 observations under uniformly random actions (the reset's and 32 steps', seeded 0), the pipeline
of ``tests/test_guards.py``'s false-alarm tests: ``make_vsimba_env`` with its defaults for the paper's 29 tasks, and
for the 11 gymnasium MuJoCo envs the env rendered to 84x84 RGB by ``VecPixelObservation`` with three frames stacked
by ``VecFrameStack``. Each probe is compared as stored and as still frames (each observation's newest frame repeated
over the stack), as the check compares them; a column's figure is the smaller of the two.

- ``first transition``: the same with the default normalisation on the first transition's two frames only (the
  reset's observation and the next), what the check sees before the first update of a model moved to a new env;
  ``-`` where they do not differ by more than one gray level (the check then waits for more frames);
- ``gray, "channel"`` / ``gray, "shift"``: the per-pixel LayerNorms on the frames' luminance in all three channels,
  the blind case, for scale.

    OMP_NUM_THREADS=1 python benchmarks/blindness_margins.py
    OMP_NUM_THREADS=1 python benchmarks/blindness_margins.py --envs vsimba/dmc-walker-run-v0 Pusher-v5
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

from sb3_vsimba import VecPixelObservation, make_vsimba_env
from sb3_vsimba.diagnostics import FRAME_DIFFERENCE, blind_pair_fraction
from sb3_vsimba.envs.registration import PAPER_TASKS
from sb3_vsimba.guards import still_frames
from sb3_vsimba.torch_layers import VSimbaEncoder

MODES = ("channel", "shift", "frame", "shift-l2")
#: Gymnasium's own MuJoCo tasks, rendered to pixels.
GYM_PIXEL_ENVS = sorted(
    env_id for env_id, spec in gym.registry.items() if env_id.endswith("-v5") and "envs.mujoco" in str(spec.entry_point)
)
PAPER = [task for tasks in PAPER_TASKS.values() for task in tasks]
STEPS = 32


def make(env_id: str) -> VecEnv:
    if env_id.startswith("vsimba/"):
        return make_vsimba_env(env_id, seed=0)[0]
    size = 84
    venv = make_vec_env(
        env_id, n_envs=1, seed=0, env_kwargs={"render_mode": "rgb_array", "width": size, "height": size}
    )
    return VecFrameStack(VecPixelObservation(venv, size, size), 3, channels_order="first")


def first_frames(env_id: str) -> th.Tensor:
    """The reset's observation and :data:`STEPS` more under seeded random actions, ``(STEPS + 1, C, H, W)`` uint8."""
    venv = make(env_id)
    venv.action_space.seed(0)
    frames = [venv.reset()]
    for _ in range(STEPS):
        frames.append(venv.step(np.stack([venv.action_space.sample()]))[0])
    venv.close()
    return th.as_tensor(np.concatenate(frames))


def smallest_ratio(frames: th.Tensor, features: th.Tensor) -> float:
    """The smallest feature-to-frame distance ratio over the pairs of frames that differ, as
    :func:`~sb3_vsimba.diagnostics.blind_pair_fraction` computes the two distances; NaN without such pairs."""
    x = frames.flatten(1).double() / 255.0
    f = features.flatten(1).double()
    rows, cols = th.triu_indices(len(x), len(x), 1)
    frame_distance = th.cdist(x, x)[rows, cols] / math.sqrt(x.shape[1])
    feature_distance = th.cdist(f, f)[rows, cols] / (math.sqrt(f.shape[1]) * f.square().mean().sqrt().clamp_min(1e-12))
    differ = frame_distance > FRAME_DIFFERENCE
    if not differ.any():
        return math.nan
    ratio = float((feature_distance[differ] / frame_distance[differ]).min())
    # The check's own function agrees: with the smallest ratio as its threshold (less a rounding margin), no pair
    # is blind.
    assert float(blind_pair_fraction(frames, features, feature_difference=ratio * (1 - 1e-9))[0]) == 0.0
    return ratio


def margins(frames: th.Tensor, mode: str) -> float:
    """The smaller of :func:`smallest_ratio` on the frames as stored and as still frames (three stacked)."""
    th.manual_seed(0)
    encoder = VSimbaEncoder(spaces.Box(0, 255, tuple(frames.shape[1:]), np.uint8), input_normalization=mode)
    ratios = []
    with th.no_grad():
        for probe in (frames, still_frames(frames, frames.shape[1] // 3)):
            ratios.append(smallest_ratio(probe, encoder(probe)))
    return min((r for r in ratios if not math.isnan(r)), default=math.nan)


def luminance(frames: th.Tensor) -> th.Tensor:
    """Each 3-channel frame of the stacks replaced by its luminance in all three channels."""
    b, c, h, w = frames.shape
    rgb = frames.view(b, c // 3, 3, h, w).double()
    gray = th.einsum("bkchw,c->bkhw", rgb, th.tensor([0.299, 0.587, 0.114], dtype=th.float64)).round()
    return gray[:, :, None].expand(b, c // 3, 3, h, w).reshape(b, c, h, w).to(th.uint8)


def cell(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.3g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=[*PAPER, *GYM_PIXEL_ENVS], help="paper task ids and gym ids")
    args = parser.parse_args()
    th.set_num_threads(1)
    columns = [*(f'"{m}"' for m in MODES), "first transition, default", 'gray, "channel"', 'gray, "shift"']
    print("| env | default | " + " | ".join(columns) + " |")
    print("|---|---|" + "---|" * len(columns))
    rows = {}
    started = time.perf_counter()
    for env_id in args.envs:
        frames = first_frames(env_id)
        default = "channel" if env_id.startswith("vsimba/") else "frame"
        ratios = {mode: margins(frames, mode) for mode in MODES}
        ratios["first"] = margins(frames[:2], default)
        gray = luminance(frames)
        ratios["gray channel"], ratios["gray shift"] = margins(gray, "channel"), margins(gray, "shift")
        rows[env_id] = default, ratios
        print(
            f"| {env_id} | `{default!r}` | "
            + " | ".join(cell(ratios[k]) for k in (*MODES, "first", "gray channel", "gray shift"))
            + " |",
            flush=True,
        )
    paper = [r for env_id, r in rows.items() if env_id.startswith("vsimba/")]

    def smallest(values: list[float]) -> str:
        values = [v for v in values if not math.isnan(v)]
        return cell(min(values)) if values else "-"

    print(f"\n{len(rows)} envs ({len(paper)} paper tasks), {time.perf_counter() - started:.0f} s; threshold 1e-3")
    print(f"default normalisation, smallest ratio over all envs: {smallest([r[d] for d, r in rows.values()])}")
    print(f"any normalisation on the paper tasks' colour frames: {smallest([r[m] for _, r in paper for m in MODES])}")
    print(f"first transition, default normalisation: {smallest([r['first'] for _, r in rows.values()])} ", end="")
    print(f"({sum(not math.isnan(r['first']) for _, r in rows.values())} of {len(rows)} envs' first two frames differ)")
    blind = [r[k] for _, r in rows.values() for k in ("gray channel", "gray shift") if not math.isnan(r[k])]
    print(f"per-pixel LayerNorms on gray frames, largest ratio: {cell(max(blind)) if blind else '-'}")


if __name__ == "__main__":
    main()
