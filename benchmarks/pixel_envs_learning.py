"""Learning check for the image input normalisation on users' pixel envs: each choice of
``policy_kwargs=dict(input_normalization=...)`` and the default (``"auto"``) beside SB3's stock ``SAC("CnnPolicy")``,
at the same small budget and seed (docs/recipe.md, Encoder).

Envs (all solvable only from pixels):

- ``square-gray``: a white square on a black background, ``(3, 40, 40)`` frames; the action moves the square and
  the reward is minus its distance to the centre (in half-frame units), 40-step episodes ended by a time limit.
  Every pixel is gray (equal channels), which a per-pixel channel LayerNorm maps to one value;
- ``square-colour``: the same with a red square;
- ``square-mono``: the same as a single-channel ``(1, 40, 40)`` image;
- ``inverted-pendulum``: gymnasium's MuJoCo ``InvertedPendulum-v5`` rendered to ``(3, 48, 48)`` frames by
  ``VecPixelObservation``, three stacked (``VecFrameStack``), +1 per step while the pole stands.

Every agent gets the same settings: batch 64, 500 uniformly random steps, a 10k buffer, gamma 0.9 on the squares and
0.99 on the pendulum, the rest its defaults (V-Simba's paper defaults, SB3's SAC defaults). The final score is the
mean return of 10 deterministic episodes on a separately seeded env. ``auto`` is what ``VSimbaSAC("CnnPolicy", env)``
picks on these envs (they are not the paper's ``vsimba/`` envs): ``"frame"``. ``frame-lr3e-4`` is ``"frame"`` at SB3
SAC's learning rate (3e-4, V-Simba's is 1e-4), to tell the normalisation's share of a gap to stock SAC from the
learning rate's.

    python benchmarks/pixel_envs_learning.py --steps 3000 --jobs 2 --out benchmarks/results/pixel_envs_learning.csv
    python benchmarks/pixel_envs_learning.py --table benchmarks/results/pixel_envs_learning*.csv
    python benchmarks/pixel_envs_learning.py --features

Each run is one process with one torch thread (``--jobs`` at once). ``--table`` prints the table of earlier runs'
CSVs (several seeds: mean, standard deviation and count) without training. ``--features`` trains nothing either: it
prints what each input normalisation keeps, as the encoder's feature difference between two frames that differ in
one property only (the root-mean-square difference over the features' root mean square, at initialisation, mean
over five seeds; 0 means the encoder cannot tell the two frames apart).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import numpy as np

ENVS = ("square-gray", "square-colour", "square-mono", "inverted-pendulum")
#: The keyword arguments of ``VSimbaSAC`` per agent (``sb3-sac``: SB3's ``SAC`` with none).
VSIMBA_AGENTS: dict[str, dict] = {
    "channel": {"policy_kwargs": {"input_normalization": "channel"}},
    "shift": {"policy_kwargs": {"input_normalization": "shift"}},
    "frame": {"policy_kwargs": {"input_normalization": "frame"}},
    "shift-l2": {"policy_kwargs": {"input_normalization": "shift-l2"}},
    "auto": {},
    "frame-lr3e-4": {"policy_kwargs": {"input_normalization": "frame"}, "learning_rate": 3e-4},
}
AGENTS = ("sb3-sac", *VSIMBA_AGENTS)
SIZE, SQUARE, EPISODE = 40, 8, 40


class MovingSquare(gym.Env):
    """A square the action moves; reward: minus its distance to the frame's centre, in half-frame units.

    :param colour: the square's colour, one value per channel (``(255, 255, 255)`` gray, ``(255,)`` single-channel)
    """

    metadata = {"render_modes": []}

    def __init__(self, colour: tuple[int, ...] = (255, 255, 255)) -> None:
        self.colour = np.array(colour, dtype=np.uint8)
        self.observation_space = gym.spaces.Box(0, 255, (len(colour), SIZE, SIZE), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.position = np.zeros(2)

    def _obs(self) -> np.ndarray:
        frame = np.zeros(self.observation_space.shape, dtype=np.uint8)
        row, col = np.round(self.position).astype(int)
        frame[:, row : row + SQUARE, col : col + SQUARE] = self.colour[:, None, None]
        return frame

    def _reward(self) -> float:
        centre = (SIZE - SQUARE) / 2
        return -float(np.linalg.norm(self.position - centre)) / (SIZE / 2)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = self.np_random.uniform(0, SIZE - SQUARE, size=2)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.position = np.clip(self.position + 3.0 * np.asarray(action, dtype=float), 0, SIZE - SQUARE)
        return self._obs(), self._reward(), False, False, {}


def make_env(name: str, seed: int):
    """The VecEnv of an env name, seeded."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack

    from sb3_vsimba import VecPixelObservation

    if name == "inverted-pendulum":
        venv = make_vec_env(
            "InvertedPendulum-v5",
            n_envs=1,
            seed=seed,
            env_kwargs={"render_mode": "rgb_array", "width": 48, "height": 48},
        )
        return VecFrameStack(VecPixelObservation(venv, 48, 48), 3, channels_order="first")
    colour = {"square-gray": (255, 255, 255), "square-colour": (255, 0, 0), "square-mono": (255,)}[name]
    return make_vec_env(lambda: gym.wrappers.TimeLimit(MovingSquare(colour), EPISODE), n_envs=1, seed=seed)


def run_one(env_name: str, agent: str, steps: int, seed: int) -> dict:
    """Train one agent and evaluate it (in this process)."""
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_vsimba import VSimbaSAC

    th.set_num_threads(1)
    gamma = 0.99 if env_name == "inverted-pendulum" else 0.9
    common = dict(batch_size=64, learning_starts=500, buffer_size=10_000, gamma=gamma, seed=seed, verbose=0)
    env = make_env(env_name, seed)
    start = time.time()
    if agent == "sb3-sac":
        model = SAC("CnnPolicy", env, **common)
    else:
        model = VSimbaSAC("CnnPolicy", env, **VSIMBA_AGENTS[agent], **common)
    model.learn(steps)
    seconds = time.time() - start
    mean, std = evaluate_policy(model, make_env(env_name, seed + 1000), n_eval_episodes=10, deterministic=True)
    chosen = getattr(model.policy, "encoder", None)
    return {
        "env": env_name,
        "agent": agent,
        "input_normalization": getattr(chosen, "input_normalization", "") if agent != "sb3-sac" else "",
        "seed": seed,
        "steps": steps,
        "mean_return": round(float(mean), 2),
        "std_return": round(float(std), 2),
        "train_seconds": round(seconds, 1),
    }


#: The pairs of ``(C, 40, 40)`` frames of ``--features``: an 8x8 square on a gray floor (level 60) with a static
#: lighter patch (level 150; with two levels only, any two frames would be affine images of each other, which the
#: whole-frame LayerNorm ignores by design), each pair differing in one property: ``(channels, square colour,
#: square position, gain of the whole frame)``.
FEATURE_PAIRS = {
    "position (gray)": ((3, (230,) * 3, (4, 4), 1.0), (3, (230,) * 3, (24, 20), 1.0)),
    "brightness (gray)": ((3, (120,) * 3, (16, 16), 1.0), (3, (240,) * 3, (16, 16), 1.0)),
    "colour (red, blue)": ((3, (200, 0, 0), (16, 16), 1.0), (3, (0, 0, 200), (16, 16), 1.0)),
    "exposure (whole frame x 0.5)": ((3, (200, 0, 0), (16, 16), 1.0), (3, (200, 0, 0), (16, 16), 0.5)),
    "position (single channel)": ((1, (230,), (4, 4), 1.0), (1, (230,), (24, 20), 1.0)),
    "position, moving (3 stacked single-channel frames)": ((-3, (230,), (4, 4), 1.0), (-3, (230,), (24, 20), 1.0)),
}


def pair_frame(channels: int, colour: tuple[int, ...], at: tuple[int, int], gain: float) -> np.ndarray:
    """One frame of :data:`FEATURE_PAIRS`; ``channels < 0``: ``-channels`` single-channel frames, the square 2
    pixels further down and right in each."""
    if channels < 0:
        return np.concatenate([pair_frame(1, colour, (at[0] + 2 * k, at[1] + 2 * k), gain) for k in range(-channels)])
    image = np.full((channels, SIZE, SIZE), 60.0)
    image[:, -6:, -6:] = 150.0
    image[:, at[0] : at[0] + SQUARE, at[1] : at[1] + SQUARE] = np.array(colour, dtype=float)[:, None, None]
    return np.round(gain * image).astype(np.uint8)


def feature_differences(modes: tuple[str, ...] = ("channel", "shift", "frame", "shift-l2"), seeds: int = 5) -> None:
    """Print ``--features``' table: the relative feature difference of each pair of :data:`FEATURE_PAIRS` for each
    input normalisation."""
    import torch as th

    from sb3_vsimba.torch_layers import VSimbaEncoder

    th.set_num_threads(1)
    print("| what differs | " + " | ".join(f"`{m!r}`" for m in modes) + " |")
    print("|---|" + "---|" * len(modes))
    for name, pair in FEATURE_PAIRS.items():
        frames = th.as_tensor(np.stack([pair_frame(*frame) for frame in pair]))
        space = gym.spaces.Box(0, 255, tuple(frames.shape[1:]), np.uint8)
        cells = []
        for mode in modes:
            values = []
            for seed in range(seeds):
                th.manual_seed(seed)
                with th.no_grad():
                    features = VSimbaEncoder(space, input_normalization=mode)(frames).double()
                rms = features.square().mean().sqrt().clamp_min(1e-12)
                values.append(float((features[0] - features[1]).square().mean().sqrt() / rms))
            cells.append(f"{np.mean(values):.2g}")
        print(f"| {name} | " + " | ".join(cells) + " |")


def random_return(env_name: str, seed: int, episodes: int = 10) -> float:
    """Mean return of uniformly random actions."""
    env = make_env(env_name, seed + 1000)
    env.action_space.seed(seed)
    total, done_episodes = 0.0, 0
    env.reset()
    while done_episodes < episodes:
        _, reward, done, _ = env.step(np.array([env.action_space.sample()]))
        total += float(reward[0])
        done_episodes += int(done[0])
    env.close()
    return total / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--jobs", type=int, default=1, help="runs at once, one process and one torch thread each")
    parser.add_argument("--out", default=None, help="CSV of the results")
    parser.add_argument(
        "--table", nargs="+", metavar="CSV", help="print the table of earlier runs' CSVs, train nothing"
    )
    parser.add_argument(
        "--features", action="store_true", help="print what each input normalisation keeps, train nothing"
    )
    parser.add_argument("--one", nargs=3, metavar=("ENV", "AGENT", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.features:
        feature_differences()
        return
    if args.one:
        row = run_one(args.one[0], args.one[1], args.steps, int(args.one[2]))
        print("RESULT", ",".join(f"{k}={v}" for k, v in row.items()), flush=True)
        return

    def launch(job: tuple[str, str, int]) -> dict:
        env_name, agent, seed = job
        cmd = [sys.executable, __file__, "--steps", str(args.steps), "--one", env_name, agent, str(seed)]
        environ = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
        out = subprocess.run(cmd, capture_output=True, text=True, env=environ, check=False)
        line = next((x for x in out.stdout.splitlines() if x.startswith("RESULT ")), None)
        if line is None:
            raise RuntimeError(f"{job} failed:\n{out.stderr[-3000:]}")
        row = dict(item.split("=", 1) for item in line[len("RESULT ") :].split(","))
        print(f"{env_name:18s} {agent:8s} seed {seed}: {row['mean_return']:>8s} ({row['train_seconds']} s)", flush=True)
        return row

    if args.table:
        rows = []
        for path in args.table:
            with open(path, newline="") as f:
                rows.extend(csv.DictReader(f))
    else:
        jobs = [(e, a, s) for e in args.envs for s in args.seeds for a in args.agents]
        with ThreadPoolExecutor(args.jobs) as pool:
            rows = list(pool.map(launch, jobs))
        if args.out:
            with open(args.out, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
    print_table(rows)


def print_table(rows: list[dict]) -> None:
    """The mean return per env and agent over the rows' seeds (with the seeds' standard deviation when several),
    beside the mean return of random actions over the same seeds' evaluation envs."""
    envs = [e for e in ENVS if any(r["env"] == e for r in rows)]
    agents = [a for a in AGENTS if any(r["agent"] == a for r in rows)]
    steps = {int(r["steps"]) for r in rows}
    if len(steps) > 1:
        raise SystemExit(f"the rows have different budgets ({sorted(steps)} env steps): give one budget's CSVs")
    print(f"\nMean return of 10 deterministic episodes after {steps.pop()} env steps, over seeds:\n")
    print("| env | random | " + " | ".join(agents) + " |")
    print("|---|---|" + "---|" * len(agents))
    for env_name in envs:
        seeds = sorted({int(r["seed"]) for r in rows if r["env"] == env_name})
        cells = []
        for agent in agents:
            values = [float(r["mean_return"]) for r in rows if r["env"] == env_name and r["agent"] == agent]
            if not values:
                cells.append("not run")
            elif len(values) == 1:
                cells.append(f"{values[0]:.2f}")
            else:
                cells.append(f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f} ({len(values)})")
        random_mean = np.mean([random_return(env_name, seed) for seed in seeds])
        print(f"| {env_name} | {random_mean:.2f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
