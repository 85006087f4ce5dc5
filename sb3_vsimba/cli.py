"""The ``sb3-vsimba`` command: ``train``, ``enjoy``, ``plot`` (rl-zoo3's) and ``sweep`` (:mod:`sb3_vsimba.sweep`).

    sb3-vsimba train --env vsimba/dmc-cheetah-run-v0 --seed 0 -f logs -tb logs/tb   # rl-zoo3's flags, see train.py
    sb3-vsimba enjoy --env vsimba/dmc-cheetah-run-v0 -f logs -n 5 --video-folder videos
    sb3-vsimba plot logs --out figures
    sb3-vsimba report sweeps/table1   # Table 1 and the compute claim beside the paper's (sb3_vsimba.report)

Without the console script: ``python -m sb3_vsimba.cli ...``.
"""

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from huggingface_sb3 import EnvironmentName
from rl_zoo3 import ALGOS, create_test_env, get_saved_hyperparams
from rl_zoo3.utils import StoreDict, get_model_path
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecVideoRecorder

from sb3_vsimba.console import DEBUG_ENV, run_command
from sb3_vsimba.env_util import make_vsimba_env
from sb3_vsimba.envs import ENV_IDS, suite_info
from sb3_vsimba.errors import InputNotFoundError, InvalidValueError
from sb3_vsimba.plots import SUCCESS_CRITERIA, plot_log_dir, read_run_args
from sb3_vsimba.report import report
from sb3_vsimba.sweep.cli import sweep
from sb3_vsimba.train import ALGO, EVAL_SEED_OFFSET, register, train


@dataclass
class EnjoyResult:
    """What ``sb3-vsimba enjoy`` measured.

    :param model_path: the model that was replayed
    :param returns: raw return of each episode (``Monitor``'s)
    :param lengths: length of each episode in agent steps
    :param successes: whether each episode succeeded at any step (suites that report success)
    :param video: the recorded video file, if any
    """

    model_path: str
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    video: str | None = None


def _enjoy_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sb3-vsimba enjoy",
        description="Replay a trained agent from an `sb3-vsimba train` log folder and optionally record a video.",
    )
    parser.add_argument("--env", required=True, help="environment id, e.g. vsimba/dmc-cheetah-run-v0")
    parser.add_argument("--algo", default=ALGO, help=f"algorithm of the run (default: {ALGO})")
    parser.add_argument("-f", "--folder", default="logs", help="log folder given to `sb3-vsimba train -f`")
    parser.add_argument("--exp-id", type=int, default=0, help="run number <env>_<N> (0: the latest)")
    parser.add_argument("--load-best", action="store_true", help="load best_model.zip instead of the final model")
    parser.add_argument("--load-checkpoint", type=int, help="load the checkpoint saved at this many agent steps")
    parser.add_argument("--load-last-checkpoint", action="store_true", help="load the newest checkpoint")
    parser.add_argument("-n", "--n-episodes", type=int, default=1, help="episodes to play")
    parser.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET, help="seed of the env")
    parser.add_argument("--stochastic", action="store_true", help="sample actions (default: deterministic)")
    parser.add_argument("--device", default="auto", help="torch device")
    parser.add_argument("--video-folder", help="record an mp4 of the first episodes into this folder")
    parser.add_argument("--video-length", type=int, help="agent steps to record (default: one episode)")
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict, help="override the run's env kwargs")
    return parser


def _run_env_kwargs(run_config: dict, args_path: Path) -> dict:
    """The env kwargs a run was trained with: its config's, replaced by the command line's (rl-zoo's rule)."""
    env_kwargs = dict(run_config.get("env_kwargs") or {})
    if args_path.is_file():
        trained_args = read_run_args(args_path)
        if trained_args.get("env_kwargs") is not None:
            env_kwargs = dict(trained_args["env_kwargs"])
    return env_kwargs


def _make_env(env_id: str, run_config: dict, stats_path: str | None, env_kwargs: dict, seed: int) -> VecEnv:
    """The run's observation pipeline without reward scaling (returns are reported raw)."""
    if env_id in ENV_IDS:
        venv, _ = make_vsimba_env(
            env_id,
            seed=seed,
            frame_stack=run_config.get("frame_stack") or 1,
            reward_scaling=False,
            env_kwargs=env_kwargs,
        )
        return venv
    return create_test_env(
        env_id, stats_path=stats_path, seed=seed, should_render=False, hyperparams=run_config, env_kwargs=env_kwargs
    )


def _record_episode(result: EnjoyResult, info: dict) -> None:
    """Add the episode that ``info`` (the last info of an episode, with ``Monitor``'s ``"episode"``) ends."""
    result.returns.append(float(info["episode"]["r"]))
    result.lengths.append(int(info["episode"]["l"]))
    message = f"Episode {len(result.returns)}: return {result.returns[-1]:.2f}, length {result.lengths[-1]}"
    if info.get("is_success") is not None:
        result.successes.append(bool(info["is_success"]))
        message += f", success {result.successes[-1]}"
    print(message)


def enjoy(argv: Sequence[str] | None = None) -> EnjoyResult:
    """``sb3-vsimba enjoy``: load a model from a log folder and play episodes with it.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    :return: the episodes' returns, lengths and successes, and the video path
    """
    args = _enjoy_parser().parse_args(argv)
    if args.n_episodes < 1:
        raise InvalidValueError(f"--n-episodes must be at least 1, got {args.n_episodes}")
    register()
    if args.algo not in ALGOS:
        raise InvalidValueError(f"Unknown --algo {args.algo!r}; rl-zoo3 knows {', '.join(sorted(ALGOS))}")
    env_name = EnvironmentName(args.env)
    try:
        _, model_path, log_path = get_model_path(
            args.exp_id,
            args.folder,
            args.algo,
            env_name,
            args.load_best,
            args.load_checkpoint,
            args.load_last_checkpoint,
        )
    except AssertionError as error:  # rl-zoo asserts that the run folder exists
        raise InputNotFoundError(
            f"{error}: train first (`sb3-vsimba train --algo {args.algo} --env {args.env} -f {args.folder}`) or pass "
            "the right -f / --exp-id"
        ) from error
    run_config, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs = _run_env_kwargs(run_config, Path(log_path) / env_name / "args.yml")
    env_kwargs.update(args.env_kwargs or {})
    env = _make_env(args.env, run_config, stats_path, env_kwargs, args.seed)

    result = EnjoyResult(model_path=model_path)
    if args.video_folder is not None:
        if args.env in ENV_IDS:
            default_length = suite_info(args.env).episode_length(env_kwargs.get("action_repeat", 2))
        else:
            default_length = 1000
        length = args.video_length or default_length
        prefix = f"{args.algo}-{env_name}"
        env = VecVideoRecorder(env, args.video_folder, lambda step: step == 0, video_length=length, name_prefix=prefix)
        result.video = os.path.join(args.video_folder, f"{prefix}-step-0-to-step-{length}.mp4")

    # A replay buffer of one transition: none is needed to act.
    load_kwargs = {"buffer_size": 1} if issubclass(ALGOS[args.algo], OffPolicyAlgorithm) else {}
    model = ALGOS[args.algo].load(model_path, device=args.device, **load_kwargs)
    print(f"Loaded {model_path}")
    obs = env.reset()
    try:
        while len(result.returns) < args.n_episodes:
            action, _ = model.predict(obs, deterministic=not args.stochastic)  # type: ignore[arg-type]
            obs, _, dones, infos = env.step(action)
            for done, info in zip(dones, infos, strict=True):
                if done and "episode" in info:
                    _record_episode(result, info)
    finally:
        env.close()
    returns = np.asarray(result.returns)
    print(f"Mean return over {returns.size} episodes: {returns.mean():.2f} +/- {returns.std():.2f}")
    if result.successes:
        print(f"Success rate: {np.mean(result.successes):.2f}")
    return result


def _plot_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sb3-vsimba plot",
        description="Learning curves (per task and per benchmark: mean and IQM with 95%% bootstrap CIs) and a "
        "markdown table of final scores from an `sb3-vsimba train` log folder; several algorithms side by side.",
    )
    parser.add_argument("log_dir", help="log folder given to `sb3-vsimba train -f`")
    parser.add_argument("--out", required=True, help="output folder of the PNGs, scores.md and curves.csv")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples per confidence interval")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--success",
        choices=sorted(SUCCESS_CRITERIA),
        default="any",
        help="success criterion: " + "; ".join(f"{key}: {text}" for key, text in SUCCESS_CRITERIA.items()),
    )
    return parser


def plot(argv: Sequence[str] | None = None) -> list[Path]:
    """``sb3-vsimba plot LOG_DIR --out DIR``.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    :return: the files written
    """
    args = _plot_parser().parse_args(argv)
    written = plot_log_dir(
        args.log_dir, args.out, reps=args.reps, seed=args.seed, progress=not args.no_progress, success=args.success
    )
    for path in written:
        print(path)
    return written


COMMANDS = {"train": train, "enjoy": enjoy, "plot": plot, "sweep": sweep, "report": report}


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``sb3-vsimba`` console script.

    A user error (:data:`sb3_vsimba.console.USER_ERRORS`) ends the command with one line on stderr,
    ``sb3-vsimba: error: MESSAGE``, and exit status 2; ``--debug`` (anywhere on the command line) or
    ``SB3_VSIMBA_DEBUG=1`` prints its traceback first. Any other exception is a bug and propagates with its traceback.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    """
    run_command(_run, argv)


def _run(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(
        prog="sb3-vsimba",
        description="Train (rl-zoo3 with V-Simba), replay and plot V-Simba agents. "
        "`sb3-vsimba COMMAND -h` lists a command's options.",
    )
    parser.add_argument("--debug", action="store_true", help=f"traceback of a user error (or set {DEBUG_ENV}=1)")
    parser.add_argument("command", choices=sorted(COMMANDS), help="what to do")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="the command's arguments")
    args = parser.parse_args(argv)
    COMMANDS[args.command](args.args)


if __name__ == "__main__":
    main()
