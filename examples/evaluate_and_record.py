"""Evaluating a trained agent and recording a video of it: SB3's ``evaluate_policy`` and ``VecVideoRecorder``.

Loads a saved model (``--model PATH``; without it, trains a short one first), evaluates it with the paper's
protocol (deterministic episodes on an env seeded apart from training, returns in the task's raw reward units:
``reward_scaling=False``) and records one episode as an MP4 (moviepy, the ``[zoo]`` extra). The same from the
command line: ``sb3-vsimba enjoy --env ... -f logs -n 10 --video-folder videos``.

    python examples/evaluate_and_record.py --model vsimba_walker.zip --task vsimba/dmc-walker-run-v0
    python examples/evaluate_and_record.py --smoke   # seconds: a tiny model, a short video
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecVideoRecorder

from sb3_vsimba import VSimbaSAC, make_vsimba_env
from sb3_vsimba.envs import suite_info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a saved VSimbaSAC (.zip); none: train a short one first")
    parser.add_argument("--task", default="vsimba/dmc-cartpole-balance-v0", help="the env the model was trained on")
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    env_kwargs = dict(image_size=32, action_repeat=20, shadows=False) if args.smoke else {}

    if args.model is None:
        venv, gamma = make_vsimba_env(args.task, seed=0, env_kwargs=env_kwargs)
        small = dict(batch_size=8, buffer_size=1_000, learning_starts=40) if args.smoke else {}
        VSimbaSAC("CnnPolicy", venv, gamma=gamma, seed=0, **small).learn(60 if args.smoke else 20_000).save("agent")
        args.model = "agent.zip"
    model = VSimbaSAC.load(args.model, buffer_size=1)  # a replay buffer of one transition: acting needs none

    eval_env, _ = make_vsimba_env(args.task, seed=1000, reward_scaling=False, env_kwargs=env_kwargs)
    episodes = 2 if args.smoke else 10
    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=episodes, deterministic=True)
    print(f"{args.task}: mean return {mean_return:.1f} +/- {std_return:.1f} over {episodes} episodes")

    length = suite_info(args.task).episode_length(env_kwargs.get("action_repeat", 2))  # agent steps per episode
    video_env, _ = make_vsimba_env(args.task, seed=2000, reward_scaling=False, env_kwargs=env_kwargs)
    video_env = VecVideoRecorder(video_env, "videos", lambda step: step == 0, video_length=length, name_prefix="agent")
    obs = video_env.reset()
    for _ in range(length):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, _, _ = video_env.step(action)
    video_env.close()  # writes the file
    print(f"video: {', '.join(str(path) for path in sorted(Path('videos').glob('agent*.mp4')))}")
    eval_env.close()


if __name__ == "__main__":
    main()
