"""The parts of ``learn()`` that run beside one another (docs/guide/speed.md): env steps overlapped with the updates,
replay batches prefetched during the updates, and replay loading that never holds two buffers.

SB3's off-policy loop runs one thing at a time: choose an action, step the envs (physics and rendering), store the
transition, sample a batch, update. :class:`PipelineMixin` adds to an off-policy algorithm

- ``overlap_env``: the step is sent to the VecEnv (``step_async``), the update that follows it in SB3's loop runs
  while the env workers simulate and render, then the loop waits for the step (``step_wait``) and goes on as SB3's
  does. An update therefore does not see the transition in flight (nor its effect on reward-scaling statistics);
  everything else is as in SB3's loop (see :meth:`PipelineMixin.collect_rollouts_overlapped`). ``"auto"``
  (``VSimbaSAC``'s default) overlaps where the envs step in ``SubprocVecEnv`` workers, where it was measured to
  win (benchmarks/README.md), and runs SB3's loop otherwise;
- ``prefetch``: while update ``k`` of a ``train()`` call runs, a background thread samples batch ``k + 1`` (on
  CUDA on its own stream, through pinned memory with non-blocking copies). Batches are drawn by the buffer's own
  ``sample`` from NumPy's global RNG in the same order as without prefetching, so the batches, and the run, are
  bitwise the same. Batches are never prefetched across ``train()`` calls: the replay buffer and the reward
  statistics change between them.
"""

from __future__ import annotations

import io
import pathlib
import warnings
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal, TypeVar

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.type_aliases import (
    MaybeCallback,
    ReplayBufferSamples,
    RolloutReturn,
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_vsimba.errors import InvalidValueError, check_auto_or_bool

SelfPipeline = TypeVar("SelfPipeline", bound="PipelineMixin")

#: What ``overlap_env="auto"`` does, as error messages say it.
AUTO_OVERLAP = "overlap where the envs step in SubprocVecEnv workers"


class PipelineMixin(OffPolicyAlgorithm):
    """
    ``learn()`` with env steps overlapped with the updates (``self.overlap_env``) and prefetched replay batches
    (``self.prefetch``), for an off-policy algorithm whose ``train`` draws its batches from :meth:`replay_batches`.
    Both attributes are set by the algorithm's ``__init__`` (``VSimbaSAC(..., overlap_env=..., prefetch=...)``) and
    saved with the model.
    """

    overlap_env: bool | Literal["auto"] = False
    prefetch: bool = False
    #: The background thread's sampling of the next batch, while one runs (:meth:`wait_for_prefetch`).
    _prefetching: Future[Any] | None = None

    def _excluded_save_params(self) -> list[str]:
        excluded = ["_prefetch_executor", "_prefetching", "_overlap_reported", "_nothing_overlaps_env"]
        return [*super()._excluded_save_params(), *excluded]

    def overlaps_env_steps(self) -> bool:
        """
        Whether ``learn()`` overlaps the env steps with the updates on the current env.

        ``overlap_env=True`` / ``False`` decide alone. ``"auto"`` overlaps when the envs step in ``SubprocVecEnv``
        workers (``env.unwrapped``), ``train_freq`` counts steps (the overlap needs to know in advance which step
        ends a rollout) and the replay buffer is not a ``HerReplayBuffer`` (which calls the envs while sampling,
        when the overlapped update would find them busy with the step in flight).

        :return: ``True`` for the overlapped loop, ``False`` for SB3's
        """
        return self._overlap_decision()[0]

    def _overlap_decision(self) -> tuple[bool, str]:
        # Checked here too: load(path, overlap_env=...) sets attributes without __init__.
        setting = check_auto_or_bool("overlap_env", self.overlap_env, AUTO_OVERLAP)
        if setting != "auto":
            return bool(setting), f"overlap_env={setting}"
        assert isinstance(self.train_freq, TrainFreq)
        if self.env is None or not isinstance(self.env.unwrapped, SubprocVecEnv):
            return False, "no SubprocVecEnv workers"
        if self.train_freq.unit != TrainFrequencyUnit.STEP:
            return False, "train_freq counts episodes"
        if isinstance(self.replay_buffer, HerReplayBuffer):
            return False, "HerReplayBuffer samples through the envs"
        return True, "SubprocVecEnv workers"

    def _report_overlap(self, overlap: bool, reason: str) -> None:
        said = (overlap, reason)
        if self.verbose < 1 or self.overlap_env != "auto" or getattr(self, "_overlap_reported", None) == said:
            return
        self._overlap_reported = said
        if overlap:
            print(
                f"{type(self).__name__}: env steps overlapped with the updates ({reason}; overlap_env=False for "
                "SB3's sequential loop)."
            )
        else:
            print(f"{type(self).__name__}: env steps and updates in sequence, as in SB3 ({reason}).")

    # ----------------------------------------------------------------------------------------------- prefetching

    def prefetches(self, n_batches: int) -> bool:
        """Whether :meth:`replay_batches` of ``n_batches`` samples in a background thread: with ``prefetch`` and at
        least two batches (with one there is nothing to sample ahead).

        :param n_batches: batches of the ``train()`` call
        """
        return bool(self.prefetch) and n_batches >= 2

    def wait_for_prefetch(self) -> None:
        """Wait until the batch that the background thread of :meth:`replay_batches` is sampling, if any, is sampled:
        the thread then makes no call until the caller takes its next batch (``compile="update"`` records its CUDA
        graph so, sharing the device with no other thread). Its error, if any, is raised when the batch is taken."""
        future = getattr(self, "_prefetching", None)
        if future is not None:
            future.exception()

    def replay_batches(self, n_batches: int, batch_size: int, env: Any = None) -> Iterator[ReplayBufferSamples]:
        """
        The ``n_batches`` replay batches of one ``train()`` call, ``replay_buffer.sample(batch_size, env=env)`` each.

        With ``prefetch``, batch ``k + 1`` is sampled in a background thread while the caller uses batch ``k``.
        The buffer draws the indices from NumPy's global RNG, in the same order as without prefetching, so the
        batches are bitwise the same, provided nothing else draws from NumPy's global RNG during the call (the
        update draws from torch's RNG only) and the buffer and ``env``'s statistics do not change in it.

        :param n_batches: Number of batches (gradient steps)
        :param batch_size: Transitions per batch
        :param env: What ``sample`` gets as ``env`` (the reward / observation normaliser)
        """
        buffer = self.replay_buffer
        assert buffer is not None
        if not self.prefetches(n_batches):
            for _ in range(n_batches):
                yield buffer.sample(batch_size, env=env)  # type: ignore[arg-type]
            return
        executor = getattr(self, "_prefetch_executor", None)
        if executor is None:
            executor = self._prefetch_executor = ThreadPoolExecutor(1, thread_name_prefix="replay-prefetch")
        cuda = self.device.type == "cuda"
        stream = th.cuda.Stream(self.device) if cuda else None
        # The buffer's frames were written on the current stream (replay insertion on the GPU): sample after those.
        written = th.cuda.current_stream(self.device).record_event() if cuda else None

        def sample() -> tuple[ReplayBufferSamples, th.cuda.Event | None]:
            if stream is None:
                return buffer.sample(batch_size, env=env), None  # type: ignore[arg-type]
            with th.cuda.stream(stream):
                stream.wait_event(written)
                batch = buffer.sample(batch_size, env=env)  # type: ignore[arg-type]
                return batch, stream.record_event()

        future = self._prefetching = executor.submit(sample)
        try:
            for k in range(n_batches):
                batch, sampled = future.result()
                future = self._prefetching = executor.submit(sample) if k + 1 < n_batches else None
                if sampled is not None:
                    current = th.cuda.current_stream(self.device)
                    current.wait_event(sampled)
                    for tensor in _tensors(batch):
                        tensor.record_stream(current)  # allocated on the prefetch stream, used on this one
                yield batch
        finally:
            self._prefetching = None
            if future is not None:  # the caller stopped early (an exception): let the sampling finish first
                future.exception()

    # ----------------------------------------------------------------------------------------- overlapped steps

    def learn(
        self: SelfPipeline,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPipeline:
        """SB3's ``learn``; with ``overlap_env``, the same loop with :meth:`collect_rollouts_overlapped`, which runs
        the updates itself."""
        overlap, reason = self._overlap_decision()
        if self.env is not None:
            self._report_overlap(overlap, reason)
        if not overlap:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        assert isinstance(self.train_freq, TrainFreq)
        if self.train_freq.unit != TrainFrequencyUnit.STEP:
            raise InvalidValueError(
                f"overlap_env=True needs train_freq counted in steps, got {self.train_freq}: the update runs while "
                "the step that ends the rollout is in flight, which is only known in advance for steps. Use "
                "train_freq=(n, 'step') or overlap_env=False."
            )
        if isinstance(self.replay_buffer, HerReplayBuffer):
            raise InvalidValueError(
                "overlap_env=True cannot run with a HerReplayBuffer: it calls the envs (compute_reward) while "
                "sampling, and during the overlapped update they are busy with the step in flight. Use "
                "overlap_env=False or 'auto'."
            )
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._warn_if_nothing_overlaps()
        callback.on_training_start(locals(), globals())
        assert self.env is not None, "You must set the environment before calling learn()"
        while self.num_timesteps < total_timesteps:
            rollout = self.collect_rollouts_overlapped(
                self.env,
                callback=callback,
                train_freq=self.train_freq,
                replay_buffer=self.replay_buffer,  # type: ignore[arg-type]
                action_noise=self.action_noise,
                learning_starts=self.learning_starts,
                log_interval=log_interval,
            )
            if not rollout.continue_training:
                break
        callback.on_training_end()
        return self

    def _warn_if_nothing_overlaps(self) -> None:
        """Warn that a ``DummyVecEnv`` overlaps nothing, once per model and env: not at every ``learn()`` call."""
        assert self.env is not None
        if isinstance(self.env.unwrapped, DummyVecEnv) and getattr(self, "_nothing_overlaps_env", None) is not self.env:
            self._nothing_overlaps_env = self.env
            warnings.warn(
                "overlap_env=True with a DummyVecEnv: its envs step inside step_wait, after the update, so nothing "
                "overlaps (the run is still correct). Use SubprocVecEnv (e.g. make_vsimba_env(..., "
                "vec_env_cls=SubprocVecEnv)) for the envs to step while the update runs.",
                stacklevel=3,
            )

    def collect_rollouts_overlapped(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """
        SB3's ``collect_rollouts`` followed by the update ``learn()`` runs after it, with that update moved into the
        rollout's last step: between ``step_async`` and ``step_wait``.

        SB3's loop, per rollout of ``train_freq`` steps: ``[act, step, callbacks, store] x n``, then update. Here:
        ``[act, step, callbacks, store] x (n - 1)``, then ``act, step_async, update, step_wait, callbacks, store``.
        The update is decided and run with the counters SB3's would see (``num_timesteps`` and the learning-rate
        progress after the step; ``gradient_steps=-1`` counts the rollout's steps) and draws from the same RNG
        streams in the same order. What differs, and only while learning:

        - the update does not see the transition in flight: it is not in the replay buffer yet, and the reward
          statistics (``VecNormalize`` / ``VecReturnScaling``, updated in ``step_wait``, or the algorithm's scaler,
          updated at storage) do not include it;
        - the callbacks called during that step after ``step_wait`` (``on_step``, ``on_rollout_end``) see the
          model after the update rather than before it: an ``EvalCallback`` at step ``t`` evaluates the policy that
          acts at ``t + 1``, one update later than in SB3's loop; a callback that stops training at that step stops
          it after the update, not before.

        Actions, stored transitions, the steps of callbacks, evaluations, logs and checkpoints, and ``num_timesteps``
        are as in SB3's loop; the action at step ``t + 1`` comes from the parameters after update ``t``. What the
        update records in the logger is recorded at its place in SB3's loop, after the step, so a log dump during
        the step (an episode's end, an evaluation) shows the previous update's ``train/`` values, as there. Where
        the replay buffer is still empty at that point (``learning_starts=0``, first step), the update runs after
        the store, as in SB3's loop.

        :param env: The training VecEnv
        :param callback: Callback called at each step and at the start and end of the rollout
        :param train_freq: Steps per rollout (``TrainFrequencyUnit.STEP``)
        :param replay_buffer: The replay buffer
        :param action_noise: Optional exploration noise
        :param learning_starts: Steps of uniformly random actions before learning
        :param log_interval: Log every ``log_interval`` episodes
        """
        self.policy.set_training_mode(False)
        num_collected_steps, num_collected_episodes = 0, 0
        assert isinstance(env, VecEnv), "You must pass a VecEnv"
        assert train_freq.frequency > 0, "Should at least collect one step or episode."
        if self.use_sde:
            self.actor.reset_noise(env.num_envs)  # type: ignore[operator]

        callback.on_rollout_start()
        continue_training = True
        while should_collect_more_steps(train_freq, num_collected_steps, num_collected_episodes):
            if self.use_sde and self.sde_sample_freq > 0 and num_collected_steps % self.sde_sample_freq == 0:
                self.actor.reset_noise(env.num_envs)  # type: ignore[operator]
            actions, buffer_actions = self._sample_action(learning_starts, action_noise, env.num_envs)
            env.step_async(actions)
            num_collected_steps += 1
            update_pending = num_collected_steps == train_freq.frequency
            records = None
            if update_pending and replay_buffer.size() > 0:
                try:
                    records = self._update_after_step(env.num_envs, num_collected_steps, defer_records=True)
                except BaseException:
                    self._finish_step_in_flight(env, replay_buffer, buffer_actions)
                    raise
                update_pending = False
            new_obs, rewards, dones, infos = env.step_wait()

            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(
                    num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False
                )
            self._update_info_buffer(infos, dones)
            self._store_transition(replay_buffer, buffer_actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            self._on_step()
            for idx, done in enumerate(dones):
                if done:
                    num_collected_episodes += 1
                    self._episode_num += 1
                    if action_noise is not None:
                        kwargs = dict(indices=[idx]) if env.num_envs > 1 else {}
                        action_noise.reset(**kwargs)
                    if log_interval is not None and self._episode_num % log_interval == 0:
                        self.dump_logs()
            if update_pending:
                self._update_after_step(0, num_collected_steps)
            if records is not None:
                _replay_records(self.logger, records)
        callback.on_rollout_end()
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training)

    def _finish_step_in_flight(self, env: VecEnv, replay_buffer: ReplayBuffer, buffer_actions: Any) -> None:
        """After the overlapped update raised (an error, a NaN guard, Ctrl-C): receive the step sent before it and
        store its transition, as SB3's loop has before its update. Otherwise the VecEnv stays waiting (its
        ``close()`` would wait for workers that may be gone) and a later ``learn()`` would take this step's result
        for the next step's, pairing every action with the previous step's outcome. Workers that died with the
        interrupt (Ctrl-C reaches the whole process group) have no result to give: the VecEnv is then closed, as
        its own ``close()`` would fail on their pipes (and rl-zoo, which only tolerates ``EOFError`` there, would
        not save the interrupted model)."""
        try:
            new_obs, rewards, dones, infos = env.step_wait()
        except Exception:
            workers = env.unwrapped
            if isinstance(workers, SubprocVecEnv):
                _close_dead_workers(workers)
            return
        self.num_timesteps += env.num_envs
        self._update_info_buffer(infos, dones)
        self._store_transition(replay_buffer, buffer_actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]

    def _update_after_step(
        self, in_flight: int, num_collected_steps: int, defer_records: bool = False
    ) -> _Records | None:
        """The update SB3's ``learn()`` runs after the rollout, with the counters of after its last step (of which
        ``in_flight`` env transitions are not counted yet).

        :param defer_records: keep what the update records in the logger aside and return it, so that a log dump
            before the update's place in SB3's loop (an episode's end, an evaluation) dumps the previous update's
            values, as there; :func:`_replay_records` records them at that place
        """
        steps = self.num_timesteps + in_flight
        if not (steps > 0 and steps > self.learning_starts):
            return None
        assert self.env is not None
        gradient_steps = self.gradient_steps if self.gradient_steps >= 0 else num_collected_steps * self.env.num_envs
        if gradient_steps <= 0:
            return None
        counted = self.num_timesteps
        self.num_timesteps = steps
        self._update_current_progress_remaining(steps, self._total_timesteps)
        logger = self.logger
        kept = (logger.name_to_value, logger.name_to_count, logger.name_to_excluded)
        if defer_records:
            logger.name_to_value, logger.name_to_count, logger.name_to_excluded = (
                defaultdict(float),
                defaultdict(int),
                {},
            )
        try:
            self.train(batch_size=self.batch_size, gradient_steps=gradient_steps)
        finally:
            self.num_timesteps = counted
            records = (logger.name_to_value, logger.name_to_count, logger.name_to_excluded)
            logger.name_to_value, logger.name_to_count, logger.name_to_excluded = kept
        self.policy.set_training_mode(False)  # as the next step's action selection in SB3's loop
        return records if defer_records else None

    # ------------------------------------------------------------------------------------------- replay loading

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``, releasing the current buffer before the new one is read (SB3 reads it while
        the old one is still held: two frame stores in GPU memory, or in RAM). The file is opened first, so a wrong
        path raises before the current buffer is released.

        :param path: Path to the pickled replay buffer
        :param truncate_last_traj: As in SB3 (``HerReplayBuffer``)
        """
        file = open_path(path, "r", verbose=self.verbose, suffix="pkl")
        try:
            self.replay_buffer = None
            if th.cuda.is_available():
                # Hand the old store's memory back to the driver: storage_device="auto" decides from the free memory.
                th.cuda.empty_cache()
            super().load_replay_buffer(file, truncate_last_traj)
        finally:
            if not isinstance(path, io.BufferedIOBase):
                file.close()


_Records = tuple[dict[str, Any], dict[str, int], dict[str, tuple[str, ...]]]


def _close_dead_workers(workers: SubprocVecEnv) -> None:
    """``SubprocVecEnv.close`` for workers of which some are gone: no result is awaited and nothing is sent. The
    live ones are killed: ``SignalSafeSubprocVecEnv``'s workers ignore ``SIGTERM``, and a join would wait for ever."""
    for process in workers.processes:
        if process.is_alive():
            process.kill()
        process.join()
    for remote in workers.remotes:
        remote.close()
    workers.waiting = False
    workers.closed = True


def _replay_records(logger: Logger, records: _Records) -> None:
    """Record in ``logger`` what an update recorded aside (values, mean counts, excluded formats)."""
    values, counts, excluded = records
    for key, value in values.items():
        logger.name_to_value[key] = value
        logger.name_to_excluded[key] = excluded.get(key, ("",))
        if key in counts:
            logger.name_to_count[key] = counts[key]


def _tensors(batch: ReplayBufferSamples) -> Iterator[th.Tensor]:
    for field in batch:
        if isinstance(field, th.Tensor):
            yield field
        elif isinstance(field, dict):
            yield from (value for value in field.values() if isinstance(value, th.Tensor))
