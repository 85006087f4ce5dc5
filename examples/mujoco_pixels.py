"""A gymnasium MuJoCo env learned from pixels: InvertedPendulum-v5 rendered to images by VecPixelObservation.

Any env whose ``render()`` returns RGB frames gets the paper's pixel pipeline: render at the observation size,
``VecPixelObservation`` (the frames become the observations), action repeat 2 (``ActionRepeat``, per env), frame
stack 3 and the return-variance reward scaling (``VecReturnScaling``, outermost), with the discount of the episode
length in agent steps. Headless machines render with EGL (``MUJOCO_GL=egl``, the package's default).

    python examples/mujoco_pixels.py           # 50k agent steps, the paper's batch of 256 (a GPU is advised)
    python examples/mujoco_pixels.py --smoke   # seconds: small images, tiny batch and run
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vsimba import VecPaddedFrameStack, VecPixelObservation, VecReturnScaling, VSimbaSAC, heuristic_discount
from sb3_vsimba.envs.wrappers import ActionRepeat

ENV_ID = "InvertedPendulum-v5"  # 1,000 simulator steps per episode at most


def make_pixel_env(size: int, seed: int, scale_rewards: bool, gamma: float) -> VecPixelObservation:
    venv = make_vec_env(
        ENV_ID,
        seed=seed,
        env_kwargs={"render_mode": "rgb_array", "width": size, "height": size},
        wrapper_class=ActionRepeat,
        wrapper_kwargs={"repeat": 2},
    )
    venv = VecPaddedFrameStack(VecPixelObservation(venv, height=size, width=size), n_stack=3)
    return VecReturnScaling(venv, gamma=gamma) if scale_rewards else venv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    steps, size = (60, 32) if args.smoke else (50_000, 84)
    small = dict(batch_size=8, buffer_size=1_000, learning_starts=30) if args.smoke else {}

    gamma = heuristic_discount(1000 // 2)  # 500 agent steps per episode: 0.99
    venv = make_pixel_env(size, seed=0, scale_rewards=True, gamma=gamma)
    print(f"{ENV_ID} from pixels: observations {venv.observation_space.shape}, gamma {gamma}")
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, seed=0, **small)
    model.learn(steps)
    eval_env = make_pixel_env(size, seed=1000, scale_rewards=False, gamma=gamma)  # raw returns
    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=2 if args.smoke else 10)
    print(f"mean return {mean_return:.1f} +/- {std_return:.1f} (agent steps balanced, at most 500)")
    venv.close()  # frees the renderers' GL contexts while EGL is still loaded
    eval_env.close()


if __name__ == "__main__":
    main()
