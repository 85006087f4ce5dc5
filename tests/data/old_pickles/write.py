"""Write the old-pickle fixtures with the package as it was at an earlier commit (see README.md here).

Run from a worktree of that commit, so that ``sb3_vsimba`` is the earlier code:

    git worktree add /tmp/old-<sha> <sha>
    PYTHONPATH=/tmp/old-<sha> OMP_NUM_THREADS=1 python tests/data/old_pickles/write.py <sha> tests/data/old_pickles
    git worktree remove /tmp/old-<sha>

It writes ``model-<sha>.zip`` (a ``VSimbaSAC("CnnPolicy")`` trained briefly on :class:`TinySquare` with small
networks; the algorithm scales the rewards where that version could), ``vecnormalize-<sha>.pkl`` (a
``VecReturnScaling`` saved after some steps) and, where the class existed, ``reward_scaler-<sha>.pkl`` (the model's
``RewardScaler``). The env classes live here, without a package import, so that the tests build the same envs.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

SIZE = 16
EPISODE = 10


class TinySquare(gym.Env):
    """A red 4x4 square on a blue-gray floor, ``(3, 16, 16)`` uint8 frames; the action moves it, the reward is minus
    its distance to the centre; 10-step episodes ended by a time limit (``TimeLimit.truncated``).

    :param channels: 3 (colour) or 1 (the square's brightness alone: a single-channel camera)
    """

    metadata = {"render_modes": []}

    def __init__(self, channels: int = 3) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (channels, SIZE, SIZE), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.position = np.zeros(2)
        self.t = 0

    def _obs(self) -> np.ndarray:
        colour, floor = ((200, 30, 30), (90, 100, 140)) if self.observation_space.shape[0] == 3 else ((200,), (90,))
        frame = np.empty(self.observation_space.shape, dtype=np.uint8)
        frame[:] = np.array(floor, dtype=np.uint8)[:, None, None]
        row, col = np.round(self.position).astype(int)
        frame[:, row : row + 4, col : col + 4] = np.array(colour, dtype=np.uint8)[:, None, None]
        return frame

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position, self.t = self.np_random.uniform(0, SIZE - 4, size=2), 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.position = np.clip(self.position + 2.0 * np.asarray(action, dtype=float), 0, SIZE - 4)
        self.t += 1
        reward = -float(np.linalg.norm(self.position - (SIZE - 4) / 2)) / SIZE
        return self._obs(), reward, False, self.t >= EPISODE, {}


#: The small networks of the fixture models (tens of kB with their optimisers).
POLICY_KWARGS = dict(
    actor_hidden_dim=8,
    critic_hidden_dim=8,
    critic_num_blocks=1,
    action_embed_dim=4,
    n_atoms=11,
    features_extractor_kwargs=dict(hidden_channels=4, num_blocks=1),
)


def venv(channels: int = 3, seed: int = 0):
    """One :class:`TinySquare` in SB3's ``DummyVecEnv`` with ``Monitor``, seeded."""
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(lambda: TinySquare(channels), n_envs=1, seed=seed)


def deflate(path: Path) -> None:
    """Recompress a zip that SB3 stored uncompressed (its entries' bytes unchanged; ``zipfile`` reads either)."""
    import zipfile

    with zipfile.ZipFile(path) as src:
        entries = [(info, src.read(info.filename)) for info in src.infolist()]
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as dst:
        for info, data in entries:
            dst.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED, compresslevel=9)


def write(commit: str, out: Path) -> None:
    import torch as th

    from sb3_vsimba import VSimbaSAC
    from sb3_vsimba import vec_env as vec_env_module

    th.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    model = VSimbaSAC(
        "CnnPolicy", venv(), buffer_size=200, batch_size=8, learning_starts=20, seed=0, policy_kwargs=POLICY_KWARGS
    )
    model.learn(40)
    model.save(out / f"model-{commit}.zip")
    deflate(out / f"model-{commit}.zip")
    scaler = getattr(model, "reward_scaler", None)
    if scaler is not None:
        with open(out / f"reward_scaler-{commit}.pkl", "wb") as f:
            pickle.dump(scaler, f)
    scaling = vec_env_module.VecReturnScaling(venv(), gamma=0.99)
    scaling.reset()
    for _ in range(25):
        scaling.step(np.zeros((1, 2), dtype=np.float32))
    scaling.save(str(out / f"vecnormalize-{commit}.pkl"))
    print("wrote", sorted(p.name for p in out.glob(f"*-{commit}.*")), "with", sys.modules["sb3_vsimba"].__file__)


if __name__ == "__main__":
    write(sys.argv[1], Path(sys.argv[2]))
