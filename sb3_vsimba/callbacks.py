"""SB3 callbacks of the paper's protocol: evaluation (docs/recipe.md, Evaluation protocol)."""

import csv
import os
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize, sync_envs_normalization

from sb3_vsimba.diagnostics_callback import DiagnosticsCallback
from sb3_vsimba.envs.wrappers import ActionRepeat
from sb3_vsimba.errors import InvalidValueError


def _vec_wrappers(venv: VecEnv) -> list[VecEnv]:
    """The VecEnv and every VecEnv below it, outermost first."""
    chain = [venv]
    while isinstance(chain[-1], VecEnvWrapper):
        chain.append(chain[-1].venv)
    return chain


def detect_action_repeat(venv: VecEnv) -> int:
    """The action repeat of a VecEnv's envs: ``ActionRepeat.repeat`` when they are wrapped with it, else 1.

    :param venv: the (evaluation) VecEnv
    :return: simulator steps per agent step
    """
    if not venv.env_is_wrapped(ActionRepeat, indices=[0])[0]:
        return 1
    return int(venv.get_attr("repeat", indices=[0])[0])


class VSimbaEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` with the paper's evaluation protocol.

    - Deterministic actions (``tanh(mean)``), 10 episodes by default; returns are the raw episode returns that
      SB3's ``Monitor`` reports, so reward scaling does not change them.
    - Success rate (Adroit, Meta-World): an episode counts as a success if ``info["is_success"]`` or
      ``info["success"]`` was true at *any* step. SB3's ``EvalCallback`` reads ``is_success`` at the last step
      only, which misses a success that was reached and then lost.
    - Sustained success (Adroit, ``info["is_sustained_success"]`` at the episode's end): the DrM / VRL3
      criterion, saved beside it as ``sustained_successes`` in ``evaluations.npz`` and
      ``sustained_success_rate`` in ``evaluations.csv``.
    - The paper's x-axis, environment steps = agent steps x action repeat: logged as ``eval/env_steps``, saved as
      ``env_steps`` in ``evaluations.npz`` beside SB3's ``timesteps``, and written with every evaluation's mean
      and standard deviation of the return, mean episode length and success rate to ``evaluations.csv``.
    - Reward scaling: SB3 copies the training env's ``VecNormalize`` statistics (here ``VecReturnScaling``) to the
      evaluation env before each evaluation, which needs the evaluation env to be wrapped the same way. This
      callback checks that when training starts, with an error that says how to fix it, and freezes the
      evaluation env's ``VecNormalize`` wrappers (``training=False``, ``norm_reward=False``) so that evaluation
      episodes never update statistics.

    :param eval_env: the evaluation env, wrapped like the training env (for a V-Simba id:
        ``make_vsimba_env(env_id, seed=...)``, whose ``VecReturnScaling`` this callback freezes)
    :param callback_on_new_best: called when the mean return improves
    :param callback_after_eval: called after every evaluation
    :param n_eval_episodes: episodes per evaluation (the paper's protocol: 10)
    :param eval_freq: evaluate every ``eval_freq`` calls (agent steps of each training env)
    :param log_path: folder of ``evaluations.npz`` and ``evaluations.csv`` (none written when ``None``)
    :param best_model_save_path: folder where ``best_model.zip`` is saved
    :param deterministic: deterministic actions (the paper's protocol: True)
    :param render: render the evaluation episodes
    :param verbose: 1 prints every evaluation
    :param warn: warn when the evaluation env has no ``Monitor``
    :param action_repeat: env steps per agent step; ``None`` reads it from the envs' ``ActionRepeat`` wrapper
        (1 when they have none)
    """

    #: Columns of ``evaluations.csv``.
    CSV_FIELDS = (
        "timesteps",
        "env_steps",
        "mean_return",
        "std_return",
        "mean_ep_length",
        "success_rate",
        "episodes",
        "sustained_success_rate",
    )

    def __init__(
        self,
        eval_env: VecEnv,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 10,
        eval_freq: int = 10_000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
        action_repeat: int | None = None,
    ) -> None:
        if isinstance(n_eval_episodes, bool) or not isinstance(n_eval_episodes, int) or n_eval_episodes < 1:
            raise InvalidValueError(
                f"n_eval_episodes must be a positive int (the paper uses 10), got {n_eval_episodes!r}"
            )
        if action_repeat is not None and (
            isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1
        ):
            raise ValueError(f"action_repeat must be a positive int or None (read from the env), got {action_repeat!r}")
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )
        self.action_repeat = detect_action_repeat(self.eval_env) if action_repeat is None else action_repeat
        self.csv_path = None if log_path is None else os.path.join(log_path, "evaluations.csv")
        self.evaluations_env_steps: list[int] = []
        self.evaluations_success_rate: list[float] = []
        self.evaluations_sustained_successes: list[list[bool]] = []
        self._sustained_buffer: list[bool] = []
        self._episode_succeeded = np.zeros(self.eval_env.num_envs, dtype=bool)

    @property
    def env_steps(self) -> int:
        """Environment steps so far: the model's agent steps times the action repeat."""
        return self.num_timesteps * self.action_repeat

    def _init_callback(self) -> None:
        super()._init_callback()
        for wrapper in _vec_wrappers(self.eval_env):
            if isinstance(wrapper, VecNormalize):
                wrapper.training = False
                wrapper.norm_reward = False
        if self.model.get_vec_normalize_env() is None:
            return
        # Fail now rather than at the first evaluation, hours into training.
        try:
            sync_envs_normalization(self.training_env, self.eval_env)
        except (AssertionError, AttributeError) as error:
            layout = " -> ".join(type(w).__name__ for w in _vec_wrappers(self.training_env))
            raise ValueError(
                f"The evaluation env must be wrapped like the training env ({layout}) so that SB3 can copy the "
                "reward-scaling statistics to it. For a V-Simba id build it with make_vsimba_env(env_id, seed=...) "
                "(reward_scaling=True, the default); this callback freezes its statistics."
            ) from error

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        info, env_index = locals_["info"], locals_["i"]
        success = info.get("is_success", info.get("success"))
        if success is not None:
            self._episode_succeeded[env_index] |= bool(success)
        if locals_["done"]:
            if success is not None:
                self._is_success_buffer.append(bool(self._episode_succeeded[env_index]))
            if "is_sustained_success" in info:
                self._sustained_buffer.append(bool(info["is_sustained_success"]))
            self._episode_succeeded[env_index] = False

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if evaluating:
            # evaluate_policy resets the envs: episodes left open by an earlier evaluation start over.
            self._episode_succeeded[:] = False
            self._sustained_buffer = []
            # Recorded before SB3's EvalCallback dumps the logger with its own evaluation keys.
            self.logger.record("eval/env_steps", self.env_steps)
        continue_training = super()._on_step()
        if evaluating and self.log_path is not None:
            self.evaluations_env_steps.append(self.env_steps)
            self.evaluations_success_rate.append(
                float(np.mean(self._is_success_buffer)) if self._is_success_buffer else float("nan")
            )
            if self._sustained_buffer:
                self.evaluations_sustained_successes.append(list(self._sustained_buffer))
            self._write_logs()
        return continue_training

    def _write_logs(self) -> None:
        """Rewrite ``evaluations.npz`` (SB3's arrays plus ``env_steps``) and ``evaluations.csv``."""
        assert self.log_path is not None and self.csv_path is not None
        successes = {"successes": self.evaluations_successes} if self.evaluations_successes else {}
        sustained = self.evaluations_sustained_successes
        if sustained and len(sustained) == len(self.evaluations_timesteps):
            successes["sustained_successes"] = sustained
        sustained_rates = [f"{np.mean(row):.6g}" for row in sustained] if sustained else []
        sustained_rates += [""] * (len(self.evaluations_timesteps) - len(sustained_rates))
        # SB3 has just written the same file without the env-step axis.
        np.savez(
            self.log_path,
            timesteps=self.evaluations_timesteps,
            env_steps=self.evaluations_env_steps,
            results=self.evaluations_results,
            ep_lengths=self.evaluations_length,
            **successes,
        )
        with open(self.csv_path, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(self.CSV_FIELDS)
            for timesteps, env_steps, returns, lengths, success_rate, sustained_rate in zip(
                self.evaluations_timesteps,
                self.evaluations_env_steps,
                self.evaluations_results,
                self.evaluations_length,
                self.evaluations_success_rate,
                sustained_rates,
                strict=True,
            ):
                success = "" if np.isnan(success_rate) else f"{success_rate:.6g}"
                writer.writerow(
                    [
                        timesteps,
                        env_steps,
                        f"{np.mean(returns):.6g}",
                        f"{np.std(returns):.6g}",
                        f"{np.mean(lengths):.6g}",
                        success,
                        len(returns),
                        sustained_rate,
                    ]
                )


__all__ = ["DiagnosticsCallback", "VSimbaEvalCallback"]
