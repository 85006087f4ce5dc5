"""Crash-safe checkpoints that resume an off-policy run exactly (docs/guide/checkpoints.md).

SB3's ``CheckpointCallback`` saves the model, and optionally the replay buffer and ``VecNormalize`` statistics, as
loose files that a kill can leave half-written, and nothing restores the rest of a run: the RNG states, the
environments, the callbacks' counters and evaluations. :class:`ResumableCheckpointCallback` writes all of it into
one folder per checkpoint, atomically, and :func:`resume` continues the run from the newest complete one:

- the model (``model.save``: networks, target networks, the optimizers' states, the temperature and its optimizer,
  ``num_timesteps``, ``_n_updates``, ``_episode_num``, the episode-info buffers), the replay buffer
  (``model.save_replay_buffer``) and the ``VecNormalize`` / :class:`~sb3_vsimba.vec_env.VecReturnScaling`
  statistics (``VecNormalize.save``: running mean/variance of the return, ``G_abs_max``; plus the per-env running
  returns, which SB3 leaves out of its pickle);
- the RNG states of Python's ``random``, NumPy's global generator, torch (CPU and CUDA) and the model's action
  space (it draws the warm-up actions);
- the state of the callbacks passed to ``learn``: every callback's ``n_calls`` (the evaluation schedule), an
  ``EvalCallback``'s evaluations so far (every ``evaluations_*`` list, best and last mean reward) and its files
  (``evaluations.npz``, ``evaluations.csv`` of :class:`~sb3_vsimba.callbacks.VSimbaEvalCallback`,
  ``best_model.zip``), ``StopTrainingOnNoModelImprovement`` / ``StopTrainingOnMaxEpisodes`` counters; any other
  callback can take part by defining ``get_checkpoint_state() -> dict`` and ``set_checkpoint_state(state)``.

Environments. A VecEnv cannot export its envs' states (a MuJoCo episode in flight, a worker process's RNG), so a
checkpoint *restarts the episodes*: it waits (up to ``episode_end_wait`` agent steps) for a step at which every env
has just finished an episode, then reseeds the training envs and every ``EvalCallback``'s envs with seeds derived
from ``(seed, num_timesteps)`` and resets them. The uninterrupted run does exactly what a resumed run does, so a
run continues the same way whether or not it is resumed from that checkpoint. At the episode boundary no
transition is lost (the new episodes had not started); if the wait runs out, the episodes in flight are cut, and
their last stored transitions marked as truncated (bootstrapped, never crossed by n-step windows).

What a resumed run appends to rather than restarts: ``num_timesteps`` (the x-axis), the learning-rate schedule's
progress, the tensorboard run (its own folder, recorded in the checkpoint: SB3's ``reset_num_timesteps=False``
alone would continue the newest ``<tb_log_name>_<N>`` folder, another run's if runs share one) and the
evaluations. Points logged between the checkpoint and the kill are logged again by the resumed run, and their
first copies are purged (:class:`TensorboardPurge`, SummaryWriter's ``purge_step``). ``Monitor`` CSV files are
the env builder's business (SB3's ``Monitor`` rewrites them unless built with ``override_existing=False``).

Writing: a snapshot on the training thread, then by a writer thread while training goes on, into
``save_path/.tmp-checkpoint_<steps>_steps-<pid>``: the replay rows added since the previous checkpoint as chunk files
in ``save_path/replay_chunks`` (:mod:`~sb3_vsimba.checkpoints.store`), every file and the folder fsync'ed, a
``manifest.json`` listing the files and chunks with their sizes and SHA-256 checksums written last, then renamed to
``save_path/checkpoint_<steps>_steps`` (an atomic rename) and the last ``keep_last`` kept. Resume verifies the
checksums and falls back to the previous complete checkpoint past a damaged one. Before the first
checkpoint the free disk space is checked against ``keep_last + 1`` checkpoints of the replay buffer's
full-capacity size (a pickled buffer always has that size); before each one, against one more. A checkpoint is
refused with ``FloatingPointError`` if a parameter, an optimizer state, the reward-scaling statistics or the
stored rewards / actions are non-finite, so the last good checkpoint is the newest one on disk.

The package's modules, each importing only those before it: :mod:`~sb3_vsimba.checkpoints.layout` (the folder
layout, the size estimate, atomic file operations), :mod:`~sb3_vsimba.checkpoints.callback_state` (the callbacks'
states), :mod:`~sb3_vsimba.checkpoints.rng` (episode restarts, RNG states), :mod:`~sb3_vsimba.checkpoints.preemption`
(SIGTERM / SIGUSR1: a checkpoint of the current step, then exit status 75), :mod:`~sb3_vsimba.checkpoints.callback`
(:class:`ResumableCheckpointCallback`, which also imports :mod:`~sb3_vsimba.checkpoints.store`, the chunk store) and
:mod:`~sb3_vsimba.checkpoints.resuming` (:func:`load_checkpoint`, :func:`resume`).
"""

from sb3_vsimba.checkpoints.callback import ResumableCheckpointCallback, check_finite
from sb3_vsimba.checkpoints.callback_state import (
    CALLBACK_ATTRIBUTES,
    TensorboardPurge,
    callback_tree,
    resume_callbacks,
    tensorboard_dirs,
)
from sb3_vsimba.checkpoints.layout import (
    CHECKPOINT_PATTERN,
    FORMAT_VERSION,
    MANIFEST,
    MODEL_FILE,
    REPLAY_BUFFER_FILE,
    RETURNS_FILE,
    STATE_FILE,
    TMP_PREFIX,
    VEC_NORMALIZE_FILE,
    Checkpoint,
    CheckpointFolderInUseError,
    CheckpointSize,
    InsufficientDiskSpaceError,
    check_disk_space,
    checkpoint_size,
    find_checkpoints,
    latest_checkpoint,
)
from sb3_vsimba.checkpoints.preemption import (
    PREEMPTED_EXIT_CODE,
    PREEMPTION_SIGNALS,
    PreemptionSignals,
    TrainingPreempted,
)
from sb3_vsimba.checkpoints.resuming import load_checkpoint, resume
from sb3_vsimba.checkpoints.rng import episode_seeds, restart_episodes, rng_states, set_rng_states
from sb3_vsimba.checkpoints.store import CorruptCheckpointError, read_replay_buffer

__all__ = [
    "CALLBACK_ATTRIBUTES",
    "CHECKPOINT_PATTERN",
    "FORMAT_VERSION",
    "MANIFEST",
    "MODEL_FILE",
    "PREEMPTED_EXIT_CODE",
    "PREEMPTION_SIGNALS",
    "REPLAY_BUFFER_FILE",
    "RETURNS_FILE",
    "STATE_FILE",
    "TMP_PREFIX",
    "VEC_NORMALIZE_FILE",
    "Checkpoint",
    "CheckpointFolderInUseError",
    "CheckpointSize",
    "CorruptCheckpointError",
    "InsufficientDiskSpaceError",
    "PreemptionSignals",
    "ResumableCheckpointCallback",
    "TensorboardPurge",
    "TrainingPreempted",
    "callback_tree",
    "check_disk_space",
    "check_finite",
    "checkpoint_size",
    "episode_seeds",
    "find_checkpoints",
    "latest_checkpoint",
    "load_checkpoint",
    "read_replay_buffer",
    "restart_episodes",
    "resume",
    "resume_callbacks",
    "rng_states",
    "set_rng_states",
    "tensorboard_dirs",
]
