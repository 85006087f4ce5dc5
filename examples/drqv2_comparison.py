"""V-Simba beside DrQ-v2's networks under the same SAC, on the same DMC pixel task and seed.

Only the policy differs: ``"CnnPolicy"`` (the V-Simba encoder and heads, one categorical critic) against
``"DrQv2Policy"`` (DrQ-v2's encoder and predictors, twin scalar critics). The env pipeline, update, batch, schedule
and seed are the same. Prints the parameters, the learn() time per agent step and the evaluation return side by
side, with ratios. ``sb3-vsimba sweep --variants vsimba drqv2`` runs the same comparison over tasks and seeds.

    python examples/drqv2_comparison.py           # 100k agent steps each on cartpole-swingup (a GPU is advised)
    python examples/drqv2_comparison.py --smoke   # seconds: 32x32 images, 50-step episodes, tiny batch and run
"""

from __future__ import annotations

import argparse
import time

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vsimba import VSimbaSAC, make_vsimba_env

TASK = "vsimba/dmc-cartpole-swingup-v0"
POLICIES = {"V-Simba": "CnnPolicy", "DrQ-v2": "DrQv2Policy"}
ROWS = (("parameters", ",.0f"), ("learn seconds / step", ".4f"), ("evaluation return", ".1f"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    steps = 60 if args.smoke else 100_000
    env_kwargs = dict(image_size=32, action_repeat=20, shadows=False) if args.smoke else {}
    small = dict(batch_size=8, buffer_size=1_000, learning_starts=50) if args.smoke else {}

    results = {}
    for name, policy in POLICIES.items():
        venv, gamma = make_vsimba_env(TASK, seed=0, env_kwargs=env_kwargs)
        model = VSimbaSAC(policy, venv, gamma=gamma, seed=0, **small)
        start = time.perf_counter()
        model.learn(steps)
        seconds = (time.perf_counter() - start) / steps  # env step and update
        eval_env, _ = make_vsimba_env(TASK, seed=1000, reward_scaling=False, env_kwargs=env_kwargs)
        mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=1 if args.smoke else 10)
        parameters = sum(p.numel() for p in model.policy.parameters())
        results[name] = (parameters, seconds, mean_return)
        venv.close()
        eval_env.close()

    (ours, theirs) = results.values()
    print(f"{TASK}, {steps} agent steps, seed 0")
    print(f"{'':>22} {'V-Simba':>12} {'DrQ-v2':>12} {'ratio':>8}")
    for column, (label, fmt) in enumerate(ROWS):
        ratio = ours[column] / theirs[column] if theirs[column] else float("nan")
        print(f"{label:>22} {ours[column]:>12{fmt}} {theirs[column]:>12{fmt}} {ratio:>8.2f}")


if __name__ == "__main__":
    main()
