"""The callbacks of a run as a checkpoint saves and restores them: their tree, their states and the evaluation files.

See :mod:`sb3_vsimba.checkpoints` for what is saved.
"""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    EvalCallback,
    EventCallback,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.logger import TensorBoardOutputFormat
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_vsimba.checkpoints.layout import _copy_atomically

#: Attributes saved for callbacks of these classes (besides ``n_calls``; ``EvalCallback``: every ``evaluations_*``).
CALLBACK_ATTRIBUTES: dict[type[BaseCallback], tuple[str, ...]] = {
    EvalCallback: ("best_mean_reward", "last_mean_reward"),
    StopTrainingOnNoModelImprovement: ("last_best_mean_reward", "no_improvement_evals"),
    StopTrainingOnMaxEpisodes: ("n_episodes",),
}


class TensorboardPurge(BaseCallback):
    """Continues a resumed run's tensorboard folder without the points its killed process logged after the
    checkpoint (SummaryWriter's ``purge_step``): the resumed run logs them again. :func:`resume` and
    ``sb3-vsimba train --resume`` add it; it has no state to checkpoint.

    SB3's ``reset_num_timesteps=False`` appends to the *newest* ``<tb_log_name>_<N>`` folder, which is another
    run's when runs share ``tensorboard_log`` (rl-zoo's seeds of one env do); given the folders the checkpoint
    recorded, the writers go back to those.

    :param checkpoint_step: the ``num_timesteps`` of the checkpoint (its points stay: they were logged before it)
    :param log_dirs: the tensorboard folders of the checkpointed run, one per tensorboard output (``None``: keep
        the folders SB3 chose)
    """

    def __init__(self, checkpoint_step: int, log_dirs: list[str] | None = None) -> None:
        super().__init__()
        self.checkpoint_step = checkpoint_step
        self.log_dirs = log_dirs

    def _on_training_start(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        outputs = [output for output in self.model.logger.output_formats if isinstance(output, TensorBoardOutputFormat)]
        log_dirs = self.log_dirs if self.log_dirs is not None and len(self.log_dirs) == len(outputs) else None
        for index, output in enumerate(outputs):
            log_dir = output.writer.get_logdir() if log_dirs is None else log_dirs[index]
            output.writer.close()
            output.writer = SummaryWriter(log_dir=log_dir, purge_step=self.checkpoint_step + 1)

    def _on_step(self) -> bool:
        return True


def tensorboard_dirs(model: BaseAlgorithm) -> list[str]:
    """The folders the model's logger writes tensorboard events to.

    :param model: the model
    :return: the folders (empty without tensorboard output)
    """
    return [o.writer.get_logdir() for o in model.logger.output_formats if isinstance(o, TensorBoardOutputFormat)]


def resume_callbacks(callback: MaybeCallback, checkpoint_step: int, log_dirs: list[str] | None) -> list[BaseCallback]:
    """``learn()``'s callbacks for a resumed run: :class:`TensorboardPurge` first, then ``callback`` (plain
    functions wrapped as ``learn()`` wraps them).

    :param callback: the user's callbacks
    :param checkpoint_step: the step of the checkpoint the run resumes from
    :param log_dirs: the checkpointed run's tensorboard folders, as for :class:`TensorboardPurge`
    :return: the callbacks to pass to ``learn()``
    """
    callbacks = callback if isinstance(callback, list) else [callback]
    wrapped = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in callbacks if c is not None]
    return [TensorboardPurge(checkpoint_step, log_dirs), *wrapped]


def callback_tree(callback: MaybeCallback) -> list[BaseCallback]:
    """The callbacks of a ``learn(callback=...)`` argument, depth first, without the containers
    (lists, ``CallbackList``) and without what ``learn()`` and :func:`resume` add themselves
    (``ProgressBarCallback``, the ``ConvertCallback`` of a plain function, :class:`TensorboardPurge`).

    :param callback: a callback, a list of callbacks, or ``None``
    :return: the callbacks, depth first
    """
    if callback is None:
        return []
    if isinstance(callback, list):
        return [node for child in callback for node in callback_tree(child)]
    if isinstance(callback, CallbackList):
        return callback_tree(callback.callbacks)
    if not isinstance(callback, BaseCallback) or isinstance(
        callback, (ProgressBarCallback, ConvertCallback, TensorboardPurge)
    ):
        return []  # learn() wraps plain functions into ConvertCallbacks: nothing to restore
    nodes = [callback]
    if isinstance(callback, EventCallback):
        nodes += callback_tree(callback.callback)
    if isinstance(callback, EvalCallback):
        nodes += callback_tree(callback.callback_on_new_best)
    return nodes


def _top_level(callback: MaybeCallback) -> list[BaseCallback]:
    """The callbacks that SB3 calls at rollout start: those in lists and ``CallbackList`` s, not event children."""
    if isinstance(callback, list):
        return [node for child in callback for node in _top_level(child)]
    if isinstance(callback, CallbackList):
        return _top_level(callback.callbacks)
    return [callback] if isinstance(callback, BaseCallback) else []


def _callback_keys(callbacks: list[BaseCallback]) -> list[str]:
    """``ClassName#k`` for the k-th callback of each class, so that the callbacks of a resumed run match by role."""
    seen: dict[str, int] = {}
    keys = []
    for callback in callbacks:
        name = type(callback).__qualname__
        keys.append(f"{name}#{seen.get(name, 0)}")
        seen[name] = seen.get(name, 0) + 1
    return keys


def _eval_files(callback: EvalCallback) -> dict[str, str]:
    """The files an ``EvalCallback`` keeps rewriting, by role."""
    files = {}
    if callback.log_path is not None:
        files["npz"] = f"{callback.log_path}.npz"
    csv_path = getattr(callback, "csv_path", None)
    if csv_path is not None:
        files["csv"] = csv_path
    if callback.best_model_save_path is not None:
        files["best_model"] = os.path.join(callback.best_model_save_path, "best_model.zip")
    return files


def _callback_state(callback: BaseCallback) -> dict[str, Any]:
    state: dict[str, Any] = {"n_calls": callback.n_calls, "num_timesteps": callback.num_timesteps}
    for cls, names in CALLBACK_ATTRIBUTES.items():
        if isinstance(callback, cls):
            state.update({name: copy.deepcopy(getattr(callback, name)) for name in names})
    if isinstance(callback, EvalCallback):
        state.update({k: copy.deepcopy(v) for k, v in vars(callback).items() if k.startswith("evaluations_")})
    if hasattr(callback, "get_checkpoint_state"):
        state["custom"] = callback.get_checkpoint_state()
    return state


def _set_callback_state(callback: BaseCallback, state: dict[str, Any]) -> None:
    for name, value in state.items():
        if name == "custom":
            callback.set_checkpoint_state(value)  # type: ignore[attr-defined]
        elif name != "eval_files":
            setattr(callback, name, copy.deepcopy(value))


def _restore_callbacks(callbacks: list[BaseCallback], states: dict[str, dict[str, Any]], checkpoint: Path) -> None:
    """Put the saved states on the callbacks of the resumed run, matched by :func:`_callback_keys`."""
    keys = _callback_keys(callbacks)
    missing = sorted(set(states) - set(keys))
    if missing:
        warnings.warn(
            f"The run had callbacks {missing} that resume() was not given: their state (evaluations, counters) "
            f"is not restored. Pass the same callbacks as the interrupted run (saved: {sorted(states)})."
        )
    for key, callback in zip(keys, callbacks, strict=True):
        if key not in states:
            continue
        state = states[key]
        _set_callback_state(callback, state)
        if isinstance(callback, EvalCallback):
            # Evaluation files as they were at the checkpoint: later evaluations of the killed run are redone.
            for role, target in _eval_files(callback).items():
                saved = state.get("eval_files", {}).get(role)
                if saved is not None:
                    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
                    _copy_atomically(checkpoint / saved, Path(target))
                elif os.path.exists(target):
                    os.remove(target)
