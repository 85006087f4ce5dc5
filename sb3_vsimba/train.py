"""``python -m sb3_vsimba.train`` (``sb3-vsimba train``): rl-zoo3's trainer with ``vsimba_sac`` registered.

Every rl-zoo3 flag works (``--env``, ``--seed``, ``-n``, ``--eval-freq``, ``--eval-episodes``, ``--save-freq``,
``-tb``, ``-f``, ``--hyperparams``, ``-P``, ``-optimize``, ``--storage``, ``--study-name``, ...). What differs from
``python -m rl_zoo3.train``:

- ``--algo`` defaults to ``vsimba_sac`` and ``--eval-episodes`` to 10 (the paper's protocol);
- hyperparameters come from ``zoo_hyperparams/<algo>.yml`` of this repository when it has the env (``-conf``
  overrides; other envs keep rl-zoo's own files);
- a ``vsimba/...`` env is built by :func:`~sb3_vsimba.make_vsimba_env`, see :class:`VSimbaExperimentManager`;
- evaluation uses :class:`~sb3_vsimba.callbacks.VSimbaEvalCallback` (success at any step, env-step x-axis, CSV);
- ``-optimize`` samples the V-Simba search space of :mod:`sb3_vsimba.hyperparams_opt`;
- crash-safe checkpoints (:mod:`sb3_vsimba.checkpoints`) in ``<run>/checkpoints``, on by default for runs of
  :data:`LONG_RUN_STEPS` agent steps or more: ``--checkpoint-freq N`` (agent steps; 0 turns them off),
  ``--keep-checkpoints K`` (default 2), ``--checkpoint-folder DIR`` (another folder; one run's checkpoints per
  folder); ``--resume RUN_DIR`` continues the run in ``RUN_DIR`` (a folder ``<log-folder>/<algo>/<env>_<n>``) from
  its newest complete checkpoint (in ``--checkpoint-folder`` when given), given the run's own command line, and
  ``--without-replay`` continues it without the replay buffer when every checkpoint's replay is damaged;
- ``--vec-env subproc`` envs ignore the preemption signals (:class:`~sb3_vsimba.env_util.SignalSafeSubprocVecEnv`),
  so that a signal to the whole job ends the run with a checkpoint.

rl-zoo3 has no plugin hook for algorithms: :func:`register` extends its tables the way its documentation does
for SBX (``rl_zoo3.ALGOS[name] = cls``), plus its Optuna sampler tables and the experiment manager that
``rl_zoo3.train.train`` instantiates.
"""

import argparse
import importlib
import sys
from collections import OrderedDict
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import rl_zoo3
import rl_zoo3.train
import yaml
from rl_zoo3 import ALGOS
from rl_zoo3.callbacks import SaveVecNormalizeCallback
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import get_class_by_name
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, ProgressBarCallback
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv

from sb3_vsimba.callbacks import VSimbaEvalCallback
from sb3_vsimba.checkpoints import (
    Checkpoint,
    ResumableCheckpointCallback,
    latest_checkpoint,
    load_checkpoint,
    resume_callbacks,
)
from sb3_vsimba.env_util import SignalSafeSubprocVecEnv, heuristic_discount, make_vsimba_env
from sb3_vsimba.envs import ENV_IDS, suite_info
from sb3_vsimba.envs.registration import NAMESPACE, unknown_name_error
from sb3_vsimba.errors import InputNotFoundError, InvalidValueError
from sb3_vsimba.hardware import record_hardware
from sb3_vsimba.hyperparams_opt import convert_vsimba_sac_params, sample_vsimba_sac_params
from sb3_vsimba.vec_env import VecReturnScaling
from sb3_vsimba.vsimba_sac import VSimbaSAC

#: The name of VSimbaSAC in rl-zoo3 (``--algo vsimba_sac``).
ALGO = "vsimba_sac"


def _zoo_hyperparams_dir() -> Path:
    """The folder of this package's rl-zoo3 YAML files.

    ``zoo_hyperparams/`` sits at the top of the repository, where users edit it; ``setup.cfg`` installs a copy of it as
    ``sb3_vsimba/zoo_hyperparams/`` (the wheel's layout). An editable install or a plain checkout has no copy and reads
    the folder beside ``sb3_vsimba/``.
    """
    package = Path(__file__).resolve().parent
    installed = package / "zoo_hyperparams"
    return installed if installed.is_dir() else package.parent / "zoo_hyperparams"


#: This package's rl-zoo3 configuration folder, one YAML per algorithm (``zoo_hyperparams/`` of the repository).
ZOO_HYPERPARAMS = _zoo_hyperparams_dir()

#: The small DMC tasks that a CPU user tries first (docs/quickstart.md), configured beside the paper's 29 tasks.
DEMO_TASKS: tuple[str, ...] = tuple(
    f"vsimba/dmc-{task}-v0"
    for task in ("cartpole-balance", "cartpole-swingup", "cup-catch", "finger-spin", "walker-walk")
)

#: Added to ``--seed`` for evaluation envs, so that they do not replay the training envs' initial states.
EVAL_SEED_OFFSET = 1000

#: Runs of at least this many agent steps write checkpoints unless ``--checkpoint-freq 0`` (a paper run: 500k).
LONG_RUN_STEPS = 100_000

#: Agent steps between checkpoints by default (about half an hour of a paper run on a GPU).
DEFAULT_CHECKPOINT_FREQ = 50_000

#: The program name in usage and error messages.
PROG = "sb3-vsimba train"

#: Arguments put before the user's, which therefore override them (argparse keeps an option's last value).
DEFAULT_ARGS: tuple[str, ...] = ("--algo", ALGO, "--eval-episodes", "10")


def _zoo_has_config(algo: str) -> bool:
    return (Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml").is_file()


def default_config(algo: str, env_id: str) -> str | None:
    """The YAML file to read ``algo``'s hyperparameters for ``env_id`` from, when it is not rl-zoo's own.

    :param algo: rl-zoo algorithm name, e.g. ``"vsimba_sac"``
    :param env_id: gymnasium id
    :return: ``zoo_hyperparams/<algo>.yml`` when it configures ``env_id`` (or rl-zoo has no file for ``algo``,
        so that rl-zoo's error names the file), ``None`` to keep rl-zoo's default
    """
    ours = ZOO_HYPERPARAMS / f"{algo}.yml"
    if ours.is_file():
        with ours.open() as file:
            if env_id in (yaml.safe_load(file) or {}) or not _zoo_has_config(algo):
                return str(ours)
    elif not _zoo_has_config(algo):
        raise InputNotFoundError(
            f"No hyperparameters for --algo {algo}: neither {ours} nor rl-zoo3's hyperparams/{algo}.yml exists. "
            "Pass the YAML file with -conf PATH."
        )
    return None


class VSimbaExperimentManager(ExperimentManager):
    """rl-zoo3's ``ExperimentManager`` that builds ``vsimba/...`` envs with the paper's pipeline.

    rl-zoo3 wraps ``VecNormalize`` *below* ``VecFrameStack`` (``normalize`` then ``frame_stack``). SB3's
    off-policy algorithms store ``get_original_obs()`` of that ``VecNormalize`` in the replay buffer, which there
    is a single unstacked frame, not the stack the policy saw. For a ``vsimba/...`` id this manager builds instead
    ``make_vsimba_env``'s order: pixels, action repeat and time limit per env, ``Monitor`` (the run folder's
    ``*.monitor.csv``), frame stack with the suite's reset padding, then :class:`~sb3_vsimba.vec_env.VecReturnScaling`
    outermost, so the buffer stores uint8 stacks and raw rewards and the reward scale is applied at sampling
    (docs/recipe.md, Environment pipeline and Reward scaling).

    Extra YAML keys for ``vsimba/...`` ids:

    - ``reward_scaling`` (default true): the paper's ``VecReturnScaling``, with the model's discount; its
      statistics are saved as ``vecnormalize.pkl`` (rl-zoo's name) and reloaded by ``-i`` to continue training.
      rl-zoo's ``normalize`` is refused (it would sit below the frame stack). ``reward_scaling: false`` for
      ``vsimba_sac`` also passes ``reward_scaling=False`` to the model (Table 1 (g): no scaling at all; otherwise
      ``VSimbaSAC`` would scale the raw rewards itself);
    - ``gamma`` may be left out: it is then the suite's heuristic discount (paper Table 2), written to the run's
      ``config.yml``;
    - ``frame_stack`` (rl-zoo's key) is the number of stacked frames (the paper's 3);
    - ``replay_buffer_class`` may be a dotted path (``sb3_vsimba.buffers.FrameStackReplayBuffer``); an n-step
      buffer's ``replay_buffer_kwargs`` get the model's ``gamma`` unless they set one, as SB3 does for its own.

    Evaluation envs are built the same way, seeded ``seed + EVAL_SEED_OFFSET``, without monitor files, with a
    frozen ``VecReturnScaling`` whose statistics SB3 copies from the training env before each evaluation.
    """

    def __init__(
        self,
        *args: Any,
        checkpoint_freq: int | None = None,
        keep_checkpoints: int = 2,
        checkpoint_folder: str | None = None,
        resume: str | None = None,
        without_replay: bool = False,
        overlap_env: bool | None = None,
        **kwargs: Any,
    ) -> None:
        """rl-zoo3's arguments, plus:

        :param checkpoint_freq: agent steps between crash-safe checkpoints; ``None``: :data:`DEFAULT_CHECKPOINT_FREQ`
            for runs of :data:`LONG_RUN_STEPS` steps or more, else none; 0: none
        :param keep_checkpoints: checkpoints kept
        :param checkpoint_folder: the folder of the checkpoints (``None``: ``<run>/checkpoints``)
        :param without_replay: with ``resume``, load the checkpoint without its replay buffer and refill it with
            random steps (:func:`~sb3_vsimba.checkpoints.load_checkpoint`): when every checkpoint's replay is damaged
        :param resume: a run folder to continue from its newest complete checkpoint, instead of a new run
        :param overlap_env: ``VSimbaSAC(overlap_env=...)`` forced on or off; ``None``: ``VSimbaSAC``'s default,
            ``"auto"``, which overlaps with ``--vec-env subproc`` (docs/guide/speed.md)
        """
        super().__init__(*args, **kwargs)
        if kwargs.get("config") is None:
            config = default_config(self.algo, self.env_name.gym_id)
            if config is not None:
                self.config = config
        self.reward_scaling = False
        self.gamma: float | None = None
        self.checkpoint_freq = checkpoint_freq
        self.keep_checkpoints = keep_checkpoints
        self.checkpoint_folder = checkpoint_folder
        if self.vec_env_class is SubprocVecEnv:
            self.vec_env_class = SignalSafeSubprocVecEnv
        self.overlap_env = overlap_env
        self._resume_from: Checkpoint | None = None
        self._resume_state: dict[str, Any] | None = None
        self.without_replay = without_replay
        if without_replay and resume is None:
            raise InvalidValueError("--without-replay goes with --resume RUN_DIR (the run to continue)")
        if resume is not None:
            if self.continue_training:
                raise InvalidValueError("Pass either --resume RUN_DIR (a checkpointed run) or -i MODEL.zip, not both")
            try:
                checkpoint = latest_checkpoint(checkpoint_folder or Path(resume) / "checkpoints", not without_replay)
            except FileNotFoundError as error:  # no such run folder, or no complete checkpoint in it
                raise InputNotFoundError(f"--resume {resume}: {error}") from error
            self.save_path = str(resume)
            self.params_path = f"{self.save_path}/{self.env_name}"
            # rl-zoo's "continue training" path builds the envs and calls _load_pretrained_agent.
            self.trained_agent = str(checkpoint.path / "model.zip")
            self.continue_training = True
            self._resume_from = checkpoint

    @property
    def is_vsimba_env(self) -> bool:
        """Whether the env is a ``vsimba/...`` id (built with ``make_vsimba_env``)."""
        return self.env_name.gym_id in ENV_IDS

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        hyperparams, saved_hyperparams = super().read_hyperparameters()
        if self.is_vsimba_env and "gamma" not in hyperparams:
            env_kwargs = self.env_kwargs or hyperparams.get("env_kwargs") or {}
            episode_length = suite_info(self.env_name.gym_id).episode_length(env_kwargs.get("action_repeat", 2))
            hyperparams["gamma"] = heuristic_discount(episode_length)
            saved_hyperparams = OrderedDict(sorted({**saved_hyperparams, "gamma": hyperparams["gamma"]}.items()))
            print(
                f"gamma = {hyperparams['gamma']}: the heuristic discount for {episode_length} agent steps per episode"
            )
        return hyperparams, saved_hyperparams

    def _preprocess_hyperparams(
        self, hyperparams: dict[str, Any]
    ) -> tuple[dict[str, Any], Callable | None, list[BaseCallback], Callable | None]:
        env_id = self.env_name.gym_id
        explicit_scaling = "reward_scaling" in hyperparams
        reward_scaling = hyperparams.pop("reward_scaling", self.is_vsimba_env)
        if explicit_scaling and not reward_scaling and self.algo == ALGO:
            # Table 1 (g): no scaling at all, neither the env's VecReturnScaling nor VSimbaSAC's own default one.
            hyperparams["reward_scaling"] = False
        if self.overlap_env is not None:
            if self.algo != ALGO:
                flag = "--overlap-env" if self.overlap_env else "--no-overlap-env"
                raise InvalidValueError(f"{flag} is an option of {ALGO} (VSimbaSAC), not of {self.algo}")
            hyperparams["overlap_env"] = self.overlap_env
        if reward_scaling and not self.is_vsimba_env:
            if self.algo != ALGO:
                raise InvalidValueError(
                    f"reward_scaling is the V-Simba pipeline's VecReturnScaling, for vsimba/... ids only; {env_id} is "
                    "built by rl-zoo: use its `normalize` key instead."
                )
            # Not a V-Simba id: VSimbaSAC scales the rewards itself (its "auto" default does so on a raw env anyway).
            hyperparams["reward_scaling"] = True
        buffer_class = hyperparams.get("replay_buffer_class")
        if isinstance(buffer_class, str) and "." in buffer_class:
            hyperparams["replay_buffer_class"] = get_class_by_name(buffer_class)
        hyperparams, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if self._eval_env_kwargs_args is None:
            # rl-zoo copies env_kwargs to the eval env only when they come from --env-kwargs; from the YAML or
            # --hyperparams they would reach the training env alone (another action repeat, shadows) at eval.
            self.eval_env_kwargs = self.env_kwargs
        if self.is_vsimba_env:
            if self.normalize:
                raise InvalidValueError(
                    f"`normalize` would put a VecNormalize below the frame stack of {env_id}, so the replay buffer "
                    "would store single frames. Remove it and use `reward_scaling: true` (the paper's scaler, above "
                    "the frame stack)."
                )
            if env_wrapper is not None:
                raise InvalidValueError(
                    f"`env_wrapper` is not supported for {env_id}: make_vsimba_env builds its per-env wrappers. "
                    "Use `vec_env_wrapper` (applied above the frame stack, below reward scaling)."
                )
        self.reward_scaling = bool(reward_scaling)
        self.gamma = hyperparams.get("gamma")
        buffer_class = hyperparams.get("replay_buffer_class")
        if isinstance(buffer_class, type) and issubclass(buffer_class, NStepReplayBuffer) and self.gamma is not None:
            hyperparams["replay_buffer_kwargs"] = {"gamma": self.gamma, **hyperparams.get("replay_buffer_kwargs", {})}
        return hyperparams, env_wrapper, callbacks, vec_env_wrapper

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
        if not self.is_vsimba_env:
            return super().create_envs(n_envs, eval_env=eval_env, no_log=no_log)
        venv, _ = make_vsimba_env(
            self.env_name.gym_id,
            n_envs=n_envs,
            seed=self.seed + EVAL_SEED_OFFSET if eval_env else self.seed,
            vec_env_cls=self.vec_env_class,
            frame_stack=self.frame_stack or 1,
            reward_scaling=False,
            env_kwargs=self.eval_env_kwargs if eval_env else self.env_kwargs,
            vec_env_kwargs=self.vec_env_kwargs,
            monitor_dir=None if eval_env or no_log else self._monitor_dir(),
        )
        if self.vec_env_wrapper is not None:
            venv = self.vec_env_wrapper(venv)
        if self.reward_scaling:
            venv = self._return_scaling(venv, eval_env)
        return venv

    def _monitor_dir(self) -> str:
        """The run folder; for a resumed run a sub-folder of it, so that ``Monitor`` keeps the earlier CSV files."""
        if self._resume_from is None:
            return self.save_path
        return str(Path(self.save_path) / f"monitor_resumed_at_{self._resume_from.num_timesteps}")

    def _return_scaling(self, venv: VecEnv, eval_env: bool) -> VecReturnScaling:
        """``VecReturnScaling`` over ``venv``: the statistics of the agent given with ``-i``, else fresh ones."""
        stats_path = Path(self.trained_agent).parent / self.env_name / "vecnormalize.pkl"
        if self.continue_training and stats_path.is_file():
            print(f"Loading reward-scaling statistics from {stats_path}")
            scaling = VecReturnScaling.load(str(stats_path), venv)
            if not isinstance(scaling, VecReturnScaling):
                raise TypeError(
                    f"{stats_path} holds a {type(scaling).__name__}, not V-Simba's VecReturnScaling: it comes from a "
                    "run with another reward normalisation; continue it with that configuration."
                )
        else:
            assert self.gamma is not None, "read_hyperparameters sets gamma for vsimba/... ids"
            scaling = VecReturnScaling(venv, gamma=self.gamma)
        if eval_env:
            scaling.training = False
            scaling.norm_reward = False
        return scaling

    def create_callbacks(self) -> None:
        """rl-zoo3's callbacks (progress bar, checkpoints, evaluation) with :class:`VSimbaEvalCallback`.

        Rewritten rather than extended because rl-zoo3 builds SB3's ``EvalCallback`` inside this method.
        """
        if self.show_progress:
            self.callbacks.append(ProgressBarCallback())
        if self.save_freq > 0:
            # Frequencies count calls, one per step of all envs together.
            self.save_freq = max(self.save_freq // self.n_envs, 1)
            self.callbacks.append(
                CheckpointCallback(
                    save_freq=self.save_freq, save_path=self.save_path, name_prefix="rl_model", verbose=1
                )
            )
        if self.eval_freq > 0 and not self.optimize_hyperparameters:
            self.eval_freq = max(self.eval_freq // self.n_envs, 1)
            if self.verbose > 0:
                print("Creating test environment")
            self.callbacks.append(
                VSimbaEvalCallback(
                    self.create_envs(self.n_eval_envs, eval_env=True),
                    callback_on_new_best=SaveVecNormalizeCallback(save_freq=1, save_path=self.params_path),
                    best_model_save_path=self.save_path,
                    n_eval_episodes=self.n_eval_episodes,
                    log_path=self.save_path,
                    eval_freq=self.eval_freq,
                    deterministic=self.deterministic_eval,
                    verbose=min(self.verbose, 1),
                )
            )
        freq = self.checkpoint_freq
        if freq is None:
            freq = DEFAULT_CHECKPOINT_FREQ if self.n_timesteps >= LONG_RUN_STEPS else 0
        if freq > 0 and not self.optimize_hyperparameters:
            self.callbacks.append(
                ResumableCheckpointCallback(
                    freq,
                    self.checkpoint_folder or Path(self.save_path) / "checkpoints",
                    keep_last=self.keep_checkpoints,
                    verbose=self.verbose,
                )
            )

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: VecEnv) -> BaseAlgorithm:
        """rl-zoo's ``-i`` path, or for ``--resume`` the checkpoint's model with everything else of the run."""
        if self._resume_from is None:
            return super()._load_pretrained_agent(hyperparams, env)
        print(f"Resuming from {self._resume_from.path}")
        try:
            model, self._resume_state = load_checkpoint(
                self._resume_from.path,
                env,
                callback=self.callbacks,
                device=self.device,
                algorithm=ALGOS[self.algo],
                without_replay=self.without_replay,
            )
        except FileNotFoundError as error:  # every checkpoint damaged
            raise InputNotFoundError(f"--resume {self.save_path}: {error}") from error
        return model

    def learn(self, model: BaseAlgorithm) -> None:
        """rl-zoo3's ``learn``; a resumed run continues its x-axis (``reset_num_timesteps=False``) to ``-n`` steps.

        :param model: the model to train
        """
        record_hardware(self.save_path, model.device, model.num_timesteps)  # one segment per start of training
        if self._resume_state is None:
            super().learn(model)
            return
        kwargs = dict(self._resume_state["learn_arguments"])
        if self.log_interval != -1:
            kwargs["log_interval"] = None if self.log_interval < -1 else self.log_interval
        try:
            if self.n_timesteps > model.num_timesteps:
                remaining = self.n_timesteps - model.num_timesteps
                log_dirs = self._resume_state.get("tensorboard_dirs")
                callbacks = resume_callbacks(self.callbacks, model.num_timesteps, log_dirs)
                model.learn(remaining, callback=callbacks, reset_num_timesteps=False, **kwargs)
        except KeyboardInterrupt:
            pass  # as rl-zoo: the model is saved
        finally:
            if self.callbacks:
                self.callbacks[0].on_training_end()
            assert model.env is not None
            model.env.close()

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        super().save_trained_model(model)
        scaling = model.get_vec_normalize_env()
        if self.reward_scaling and scaling is not None:
            scaling.save(str(Path(self.params_path) / "vecnormalize.pkl"))


def register() -> None:
    """Register ``vsimba_sac`` with rl-zoo3: its algorithm table, Optuna search space and experiment manager.

    Idempotent. ``rl_zoo3.train`` / ``rl_zoo3.exp_manager`` / ``rl_zoo3.enjoy`` share the ``ALGOS`` dict that is
    extended here, as in rl-zoo3's SBX guide.
    """
    rl_zoo3.ALGOS[ALGO] = VSimbaSAC
    HYPERPARAMS_SAMPLER[ALGO] = sample_vsimba_sac_params
    HYPERPARAMS_CONVERTER[ALGO] = convert_vsimba_sac_params
    rl_zoo3.train.ExperimentManager = VSimbaExperimentManager


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an int of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an int >= {minimum}, got {text!r}")
        return value

    return parse


def check_env_id(argv: Sequence[str]) -> None:
    """Raise for an ``--env`` that gymnasium does not know, before rl-zoo3 starts (which raises a plain ``ValueError``).

    :param argv: the ``train`` command line; its ``--gym-packages`` are imported first, as rl-zoo3 does, since they
        may register the id
    :raises InvalidValueError: naming the closest known ids
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--env")
    parser.add_argument("--gym-packages", nargs="+", default=[])
    known, _ = parser.parse_known_args(argv)
    for module in known.gym_packages:
        importlib.import_module(module)
    if known.env is None or known.env in gym.registry:
        return
    if known.env.startswith(f"{NAMESPACE}/"):
        raise unknown_name_error("V-Simba env id", known.env, ENV_IDS)
    raise unknown_name_error("gymnasium env id", known.env, gym.registry)


def train(argv: Sequence[str] | None = None) -> None:
    """Run rl-zoo3's trainer with V-Simba registered and :data:`DEFAULT_ARGS` in front of ``argv``.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``), e.g.
        ``["--env", "vsimba/dmc-cheetah-run-v0", "--seed", "0"]``
    :raises InvalidValueError: for an unknown ``--env``
    """
    register()
    ours = argparse.ArgumentParser(prog=PROG, add_help=False)
    ours.add_argument("--checkpoint-freq", type=_int_at_least(0), help="agent steps between checkpoints (0: none)")
    ours.add_argument("--keep-checkpoints", type=_int_at_least(1), default=2, help="checkpoints kept")
    ours.add_argument(
        "--checkpoint-folder", help="folder of the checkpoints, one run's per folder (default: RUN_DIR/checkpoints)"
    )
    ours.add_argument("--resume", help="run folder to continue from its newest complete checkpoint")
    ours.add_argument(
        "--without-replay",
        action="store_true",
        help="with --resume: start from an empty replay buffer, refilled with random steps (every checkpoint's replay "
        "damaged)",
    )
    ours.add_argument(
        "--overlap-env",
        action=argparse.BooleanOptionalAction,
        help="step the envs while the update runs (VSimbaSAC's overlap_env=True), or never (--no-overlap-env); "
        "default: with --vec-env subproc",
    )
    options, user_args = ours.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    if "-h" in user_args or "--help" in user_args:
        ours.print_help()
    else:
        check_env_id(user_args)
    saved_argv = sys.argv
    # rl_zoo3.train.train() parses sys.argv itself (its program name is sys.argv[0]'s), and instantiates
    # rl_zoo3.train.ExperimentManager.
    sys.argv = [PROG, *DEFAULT_ARGS, *user_args]
    rl_zoo3.train.ExperimentManager = partial(VSimbaExperimentManager, **vars(options))
    try:
        rl_zoo3.train.train()
    finally:
        sys.argv = saved_argv
        rl_zoo3.train.ExperimentManager = VSimbaExperimentManager


if __name__ == "__main__":
    from sb3_vsimba.console import run_command  # `sb3-vsimba train`'s one-line user errors, without the CLI

    run_command(train)
