"""Incremental replay checkpoints (docs/guide/checkpoints.md): the chunks rebuild the buffer bitwise as its full
pickle, each checkpoint writes only the rows added since the previous one, the background writer never races an add,
damaged checkpoints are skipped for the previous one, a full disk stops training with one line and leaves the
previous checkpoints intact, and checkpoints of today's full-pickle layout still resume."""

from __future__ import annotations

import errno
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import DummyVecEnv
from test_checkpoints import (
    EVAL_FREQ,
    StopAt,
    assert_same,
    buffer_data,
    evaluations,
    make_callbacks,
    make_env,
    make_model,
    snapshot,
    train_run,
)

from sb3_vsimba.buffers import MemoryEfficientNStepReplayBuffer
from sb3_vsimba.checkpoints import (
    FORMAT_VERSION,
    CheckpointFolderInUseError,
    InsufficientDiskSpaceError,
    ResumableCheckpointCallback,
    find_checkpoints,
    latest_checkpoint,
    load_checkpoint,
    read_replay_buffer,
    resume_callbacks,
    store,
)

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
    pytest.mark.filterwarnings("ignore:The run had callbacks"),
]


class RecordingPickles(ResumableCheckpointCallback):
    """Pickles the live buffer with ``save_replay_buffer`` right after each snapshot, while the writer thread writes
    the checkpoint: the reference that the chunks must rebuild."""

    def save_checkpoint(self, block: bool = True) -> Path:
        path = super().save_checkpoint(block)
        self.model.save_replay_buffer(self.save_path.parent / f"pickle-{path.name}.pkl")
        return path


def pickled(tmp_path: Path, checkpoint: Any) -> Any:
    """The live buffer that :class:`RecordingPickles` pickled right after the snapshot of ``checkpoint``."""
    return load_from_pkl(tmp_path / f"pickle-{checkpoint.path.name}.pkl")


def new_chunks(checkpoints: list[Any], ring: str) -> list[int]:
    """Rows of ``ring`` in the chunks that each checkpoint wrote (those the previous one does not name)."""
    rows, seen = [], set()
    for checkpoint in checkpoints:
        names = set(checkpoint.manifest["chunks"]) - seen
        seen |= set(checkpoint.manifest["chunks"])
        rows.append(
            sum(
                int(n.split("-")[2]) - int(n.split("-")[1]) for n in names if n.startswith(f"{store.CHUNK_DIR}/{ring}-")
            )
        )
    return rows


def digest(paths: list[Path]) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def checkpoint_files(checkpoint: Any) -> list[Path]:
    return sorted(checkpoint.path.iterdir()) + [
        checkpoint.path.parent / name for name in checkpoint.manifest.get("chunks", {})
    ]


def pendulums(n_envs: int) -> DummyVecEnv:
    return DummyVecEnv([lambda: gym.make("Pendulum-v1", max_episode_steps=25) for _ in range(n_envs)])


def frame_stack_model() -> Any:
    return make_model(make_env(), buffer_size=40)


def frame_stack_tensor_model() -> Any:
    """Frames in torch tensors (``storage_device``), as on a GPU; here on the CPU."""
    return make_model(make_env(), buffer_size=40, replay_buffer_kwargs=dict(storage_device="cpu"))


def sb3_model() -> Any:
    return SAC(
        "MlpPolicy",
        pendulums(2),
        buffer_size=80,  # 40 rows of 2 envs
        learning_starts=20,
        batch_size=8,
        policy_kwargs=dict(net_arch=[8]),
        seed=1,
    )


def memory_efficient_model() -> Any:
    return SAC(
        "MlpPolicy",
        pendulums(1),
        buffer_size=40,
        learning_starts=20,
        batch_size=8,
        policy_kwargs=dict(net_arch=[8]),
        optimize_memory_usage=True,
        replay_buffer_class=MemoryEfficientNStepReplayBuffer,
        replay_buffer_kwargs=dict(handle_timeout_termination=False, n_steps=3),
        seed=2,
    )


@pytest.mark.parametrize(
    "build, background",
    [(frame_stack_model, False), (frame_stack_tensor_model, True), (sb3_model, True), (memory_efficient_model, True)],
    ids=["frame-stack", "frame-stack-tensors-background", "sb3-replay-buffer", "memory-efficient-n-step"],
)
def test_chunks_rebuild_the_full_pickle_bitwise_and_hold_only_the_added_rows(tmp_path, monkeypatch, build, background):
    blocked = []
    if background:
        # Every array written from the live buffer in chunks of a few rows, slowly: the buffer (40 slots, a checkpoint
        # every 30 adds) wraps onto rows still being written unless the adds are held back.
        monkeypatch.setattr(store, "COPY_BYTES", 0)
        monkeypatch.setattr(store, "CHUNK_BYTES", 4096)
        write_file = store.write_file
        monkeypatch.setattr(store, "write_file", lambda path, data: (time.sleep(0.05), write_file(path, data))[1])
        wait_for_adds = store.ReplaySnapshot.wait_for_adds

        def timed(self: Any, adds: int) -> None:
            start = time.perf_counter()
            wait_for_adds(self, adds)
            blocked.append(time.perf_counter() - start)

        monkeypatch.setattr(store.ReplaySnapshot, "wait_for_adds", timed)
    model = build()
    callback = RecordingPickles(30 * model.n_envs, tmp_path / "checkpoints", keep_last=3, episode_end_wait=0)
    model.learn(200 * model.n_envs, callback=callback)
    checkpoints = find_checkpoints(tmp_path / "checkpoints")
    assert [c.num_timesteps // model.n_envs for c in checkpoints] == [120, 150, 180]
    for checkpoint in checkpoints:
        rebuilt = read_replay_buffer(checkpoint.path)
        assert_same(buffer_data(rebuilt), buffer_data(load_from_pkl(tmp_path / f"pickle-{checkpoint.path.name}.pkl")))
        assert checkpoint.manifest["format_version"] == FORMAT_VERSION == 3 and set(
            checkpoint.manifest["sha256"]
        ) == set(checkpoint.manifest["files"])
    # Only the chunks that the kept checkpoints name are left.
    named = {name for c in checkpoints for name in c.manifest["chunks"]}
    assert {f"{store.CHUNK_DIR}/{p.name}" for p in (tmp_path / "checkpoints" / store.CHUNK_DIR).iterdir()} == named
    if background:
        # Each checkpoint wrote the rows of the 30 adds since the previous one, plus the rows beside the head.
        ring = "frames" if build is frame_stack_tensor_model else "actions"
        margin = 0 if ring == "frames" else 2
        assert new_chunks(checkpoints, ring)[1:] == [30 + margin, 30 + margin]
        assert max(blocked) > 0.005, "the slow writer never held an add back: the wrap guard was not exercised"


def test_a_resumed_run_writes_only_what_it_adds_and_a_non_blocking_save_completes_on_wait(tmp_path, monkeypatch):
    model = make_model(make_env(), buffer_size=200)
    model.learn(100, callback=[ResumableCheckpointCallback(30, tmp_path, keep_last=3, episode_end_wait=0), StopAt(100)])
    assert latest_checkpoint(tmp_path).num_timesteps == 90
    resumed, _ = load_checkpoint(tmp_path, make_env())
    callback = ResumableCheckpointCallback(30, tmp_path, keep_last=3, episode_end_wait=0)
    resumed.learn(31, callback=callback, reset_num_timesteps=False)
    first_after_resume = find_checkpoints(tmp_path)[-1]
    assert first_after_resume.num_timesteps == 120
    assert new_chunks(find_checkpoints(tmp_path), "frames")[-1] == 30  # not the whole buffer again

    write_file = store.write_file
    monkeypatch.setattr(store, "write_file", lambda path, data: (time.sleep(0.05), write_file(path, data))[1])
    pending = callback.save_checkpoint(block=False)
    assert not pending.exists() and latest_checkpoint(tmp_path) == first_after_resume
    assert callback.wait() == pending and latest_checkpoint(tmp_path).path == pending
    assert callback.wait() is None


def test_today_s_full_pickle_checkpoints_still_resume_bitwise(tmp_path):
    total, crash = 140, 110
    reference, _ = train_run(tmp_path / "ref", total)
    train_run(tmp_path / "run", total, stop_at=crash, incremental=False)
    newest = latest_checkpoint(tmp_path / "run" / "checkpoints")
    # The layout the package wrote before checksums and chunks: format 1, sizes only, replay_buffer.pkl.
    manifest = json.loads((newest.path / "manifest.json").read_text())
    assert "replay_buffer.pkl" in manifest["files"] and "chunks" not in manifest
    del manifest["sha256"]
    manifest["format_version"] = 1
    (newest.path / "manifest.json").write_text(json.dumps(manifest))
    resumed, _ = train_run(tmp_path / "run", total, resumed=True)
    assert_same(snapshot(resumed), snapshot(reference))
    assert_same(evaluations(tmp_path / "run"), evaluations(tmp_path / "ref"))


def _flip(path: Path, offset: int = 100, length: int = 64) -> None:
    """Invert ``length`` bytes of a file in place, at its size: sizes alone do not see it."""
    with open(path, "r+b") as file:
        file.seek(offset)
        block = file.read(length)
        file.seek(offset)
        file.write(bytes(255 - b for b in block))


def test_one_flipped_bit_in_a_chunk_both_kept_checkpoints_share_is_rebuilt_and_the_run_ends_bitwise(tmp_path):
    """The frames that both kept checkpoints name have no second copy: one bit flipped in one of their chunks would
    fail both. Its parity group rebuilds it, the rebuilt file is written back, and the run resumes from the newest
    checkpoint to the uninterrupted run's end."""
    total, crash = 170, 150
    reference, _ = train_run(tmp_path / "ref", total)
    train_run(tmp_path / "run", total, stop_at=crash)
    folder = tmp_path / "run" / "checkpoints"
    *_, previous, newest = find_checkpoints(folder)
    shared = sorted(n for n in set(newest.manifest["chunks"]) & set(previous.manifest["chunks"]) if "/frames-" in n)
    assert shared, "the two kept checkpoints share no frame chunk: nothing to test"
    original = (folder / shared[0]).read_bytes()
    with open(folder / shared[0], "r+b") as file:
        file.seek(1234)
        byte = file.read(1)[0]
        file.seek(1234)
        file.write(bytes([byte ^ 0x10]))
    assert latest_checkpoint(folder) == newest  # sizes alone do not see it
    with pytest.warns(UserWarning, match=rf"{newest.path.name}: {shared[0]} does not match its SHA-256 .* rebuilt"):
        resumed, _ = train_run(tmp_path / "run", total, resumed=True)
    assert (folder / shared[0]).read_bytes() == original or not (folder / shared[0]).exists()  # rotated away later
    assert_same(snapshot(resumed), snapshot(reference))
    assert_same(evaluations(tmp_path / "run"), evaluations(tmp_path / "ref"))


def test_a_chunk_missing_is_rebuilt_and_two_damaged_files_of_a_group_fall_back_to_the_previous_checkpoint(tmp_path):
    total, crash = 170, 150
    reference, _ = train_run(tmp_path / "ref", total)
    train_run(tmp_path / "run", total, stop_at=crash)
    folder = tmp_path / "run" / "checkpoints"
    *_, previous, newest = find_checkpoints(folder)
    # A deleted chunk is a complete checkpoint still: its group rebuilds it.
    (chunk,) = [n for n in sorted(newest.manifest["chunks"]) if "/frames-" in n][:1]
    data = (folder / chunk).read_bytes()
    (folder / chunk).unlink()
    assert latest_checkpoint(folder) == newest
    with pytest.warns(UserWarning, match=rf"{chunk} cannot be read .*; rebuilt from its parity group"):
        assert store.read_chunk(newest.path, newest.manifest, chunk) == data
    assert (folder / chunk).read_bytes() == data

    # Two files of one group that only the newest checkpoint names: it is skipped for the previous one.
    own = set(newest.manifest["chunks"]) - set(previous.manifest["chunks"])
    group, members = next((g, m) for g, m in newest.manifest["parity"].items() if g in own and "frames" in g)
    _flip(folder / group)
    _flip(folder / members[0])
    with pytest.warns(UserWarning, match=rf"damaged checkpoint .*{newest.path.name}: .*parity group cannot rebuild"):
        resumed, _ = train_run(tmp_path / "run", total, resumed=True)
    assert_same(snapshot(resumed), snapshot(reference))
    assert_same(evaluations(tmp_path / "run"), evaluations(tmp_path / "ref"))

    # Every checkpoint's state file damaged at its size: none left, the error names the folder.
    for checkpoint in find_checkpoints(folder):
        _flip(checkpoint.path / "state.pkl", 0, (checkpoint.path / "state.pkl").stat().st_size)
    with (
        pytest.warns(UserWarning, match="state.pkl does not match"),
        pytest.raises(FileNotFoundError, match=rf"No intact checkpoint in {folder}"),
    ):
        load_checkpoint(folder, make_env())


class Arm(BaseCallback):
    """From step ``step`` on, every write of a checkpoint file fails with ``ENOSPC``; records the complete checkpoints'
    bytes at that moment."""

    def __init__(self, step: int, folder: Path) -> None:
        super().__init__()
        self.step, self.folder, self.armed, self.before = step, folder, False, {}

    def _on_step(self) -> bool:
        if not self.armed and self.num_timesteps >= self.step:
            self.armed = True
            self.before = digest([p for c in find_checkpoints(self.folder) for p in checkpoint_files(c)])
        return True


@pytest.mark.parametrize("incremental", [True, False], ids=["chunks", "full-pickle"])
def test_a_full_disk_stops_training_with_one_line_and_keeps_the_previous_checkpoints(
    tmp_path, monkeypatch, incremental
):
    folder = tmp_path / "checkpoints"
    arm = Arm(50, folder)

    def full(*args: Any, **kwargs: Any) -> Any:
        raise OSError(errno.ENOSPC, "No space left on device")

    write_file, hashing_write = store.write_file, store.HashingWriter.write
    monkeypatch.setattr(store, "write_file", lambda *a: full() if arm.armed else write_file(*a))
    monkeypatch.setattr(store.HashingWriter, "write", lambda self, d: full() if arm.armed else hashing_write(self, d))
    model = make_model(make_env())
    callback = ResumableCheckpointCallback(20, folder, keep_last=2, episode_end_wait=0, incremental=incremental)
    with pytest.raises(InsufficientDiskSpaceError) as error:
        model.learn(100, callback=[callback, arm])
    message = str(error.value)
    assert "\n" not in message and "checkpoint_60_steps was not written" in message
    assert "checkpoint_40_steps, is intact" in message and str(folder) in message and "keep_last" in message
    assert model.num_timesteps <= 62  # stopped at the checkpoint (or the next step, for the background writer)
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [20, 40]
    assert not list(folder.glob(".tmp-*"))
    kept = find_checkpoints(folder)
    assert digest([p for c in kept for p in checkpoint_files(c)]) == arm.before
    if incremental:  # no partial chunk left behind
        named = {name for c in kept for name in c.manifest["chunks"]}
        assert {f"{store.CHUNK_DIR}/{p.name}" for p in (folder / store.CHUNK_DIR).iterdir()} == named
    monkeypatch.undo()
    resumed, state = load_checkpoint(folder, make_env())
    assert state["num_timesteps"] == resumed.num_timesteps == 40


def test_rotation_keeps_the_disk_near_one_buffer_plus_an_eighth_of_parity(tmp_path, monkeypatch):
    """K=2 kept checkpoints of a full buffer take one buffer plus the rows the newest overwrote (plus the models),
    and their parity files 1/8 of that, give or take the groups kept whole for a chunk still named."""
    # This run's checkpoints write kilobytes: split them as a paper run's gigabytes are, into stripes of 8 chunks.
    monkeypatch.setattr(store, "MIN_CHUNK_BYTES", 0)
    model = make_model(make_env(), buffer_size=200, learning_starts=400)  # no updates: the buffer is what counts
    callback = ResumableCheckpointCallback(20, tmp_path, keep_last=2, episode_end_wait=0)
    model.learn(400, callback=callback)
    model.save_replay_buffer(tmp_path / "full.pkl")
    files = list((tmp_path / store.CHUNK_DIR).iterdir())
    parity = sum(p.stat().st_size for p in files if p.name.startswith("parity-"))
    chunks = sum(p.stat().st_size for p in files) - parity
    full = (tmp_path / "full.pkl").stat().st_size
    # The buffer holds 200 of 203 frame rows plus the episode starts; the rows of the 20 adds between the two
    # checkpoints are kept twice: 1.1x.
    assert chunks <= 1.12 * full
    assert parity <= 1.5 * chunks / store.PARITY_GROUP
    assert len(find_checkpoints(tmp_path)) == 2


def test_a_new_run_refuses_a_folder_with_another_run_s_later_checkpoints(tmp_path):
    """Run A leaves checkpoints at 60 and 80; a new run B on the same folder would have its own checkpoints mixed
    with them (and rotated away), and a resume would continue A: it refuses at once, on one line."""
    folder = tmp_path / "checkpoints"
    model = make_model(make_env())
    model.learn(81, callback=ResumableCheckpointCallback(20, folder, keep_last=2, episode_end_wait=0))
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [60, 80]
    with pytest.raises(CheckpointFolderInUseError) as error:
        make_model(make_env()).learn(40, callback=ResumableCheckpointCallback(20, folder, episode_end_wait=0))
    message = str(error.value)
    assert "\n" not in message and str(folder) in message and "checkpoint_80_steps" in message
    assert "--resume" in message and "--checkpoint-folder" in message
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [60, 80]


def test_a_run_resumed_from_an_older_checkpoint_keeps_its_own_newest_checkpoints(tmp_path):
    """Resumed from 60 with keep_last=1 after checkpoints at 60 and 80: the checkpoint it writes at 70 is the
    newest, so rotation keeps it (by steps it would keep 80 and delete 70, the base of the next one), a resume
    continues it, and the next one builds on it."""
    folder = tmp_path / "checkpoints"
    make_model(make_env()).learn(81, callback=RecordingPickles(20, folder, keep_last=2, episode_end_wait=0))
    callback = RecordingPickles(10, folder, keep_last=1, episode_end_wait=0)
    model, _ = load_checkpoint(folder / "checkpoint_60_steps", make_env(), callback=callback)
    model.learn(20, callback=callback, reset_num_timesteps=False)
    (written,) = find_checkpoints(folder)
    assert written.num_timesteps == 70 and latest_checkpoint(folder) == written
    assert_same(buffer_data(read_replay_buffer(written.path)), buffer_data(pickled(tmp_path, written)))
    model.learn(11, callback=callback, reset_num_timesteps=False)
    (kept,) = find_checkpoints(folder)  # built on the one at 70
    assert kept.num_timesteps == 81 and kept.sequence > written.sequence
    assert_same(buffer_data(read_replay_buffer(kept.path)), buffer_data(pickled(tmp_path, kept)))


def test_learn_twice_with_reset_num_timesteps_stores_the_live_sb3_buffer_in_every_checkpoint(tmp_path):
    """SB3's ReplayBuffer of 40 rows, learn(80) then learn(100, reset_num_timesteps=True) with the same callback:
    num_timesteps restarts while the buffer goes on, and the first call's 80 adds are a multiple of its size. Each
    kept checkpoint's replay is the live buffer at its snapshot (a count from num_timesteps wrote only the newest
    rows and restored the rest stale)."""
    model = SAC(
        "MlpPolicy",
        pendulums(1),
        buffer_size=40,
        learning_starts=20,
        batch_size=8,
        policy_kwargs=dict(net_arch=[8]),
        seed=3,
    )
    callback = RecordingPickles(20, tmp_path / "checkpoints", keep_last=2, episode_end_wait=0)
    model.learn(80, callback=callback)
    model.learn(100, callback=callback, reset_num_timesteps=True)
    kept = find_checkpoints(tmp_path / "checkpoints")
    assert [c.num_timesteps for c in kept] == [60, 80]
    assert kept[-1].sequence > kept[0].sequence
    for checkpoint in kept:
        assert_same(buffer_data(read_replay_buffer(checkpoint.path)), buffer_data(pickled(tmp_path, checkpoint)))


def test_a_replay_damaged_beyond_repair_in_every_checkpoint_resumes_without_it(tmp_path):
    """Every file of a parity group that both kept checkpoints name damaged: no checkpoint can be read and the error
    names the way on, --without-replay; without the replay the newest one resumes with everything else restored, an
    empty buffer refilled by learning_starts random steps, and the run goes on to its end with each evaluation
    once."""
    total, crash = 170, 150
    train_run(tmp_path / "run", total, stop_at=crash)
    folder = tmp_path / "run" / "checkpoints"
    *_, previous, newest = find_checkpoints(folder)
    group = next(g for g in sorted(set(newest.manifest["parity"]) & set(previous.manifest["parity"])) if "frames" in g)
    for name in (group, *newest.manifest["parity"][group]):
        _flip(folder / name, 0, 64)
    with (
        pytest.warns(UserWarning, match="parity group cannot rebuild"),
        pytest.raises(FileNotFoundError, match=r"--resume RUN_DIR --without-replay"),
    ):
        load_checkpoint(folder, make_env())

    callbacks = make_callbacks(tmp_path / "run")
    with pytest.warns(UserWarning, match=r"without its replay buffer: the \d+ transitions it held are lost"):
        model, state = load_checkpoint(folder, make_env(), callback=callbacks, without_replay=True)
    saved = make_model(make_env()).load(newest.path / "model.zip")
    assert model.num_timesteps == newest.num_timesteps == state["num_timesteps"]
    assert_same(model.get_parameters(), saved.get_parameters())
    assert model.replay_buffer.size() == 0 and model.learning_starts == newest.num_timesteps + 30
    updates = model._n_updates
    model.learn(
        total - model.num_timesteps,
        callback=resume_callbacks(callbacks, model.num_timesteps, state["tensorboard_dirs"]),
        reset_num_timesteps=False,
    )
    assert model.num_timesteps == total and model._n_updates == updates + total - (newest.num_timesteps + 30)
    assert list(evaluations(tmp_path / "run")["timesteps"]) == list(range(EVAL_FREQ, total + 1, EVAL_FREQ))


def test_rotation_makes_its_renames_durable_before_it_deletes_anything(tmp_path, monkeypatch):
    """A power cut must never bring back an old checkpoint's name without its files or chunks: the old folders are
    renamed out, the folder fsync'ed, and only then their files and unused chunks deleted."""
    folder = tmp_path / "checkpoints"
    model = make_model(make_env(), buffer_size=30)  # wraps: the rows of the first checkpoint get overwritten
    callback = ResumableCheckpointCallback(20, folder, keep_last=1, episode_end_wait=0)
    model.learn(41, callback=callback)  # checkpoints at 20 and 40: the one at 20 is rotated away
    events: list[str] = []
    from sb3_vsimba.checkpoints import layout

    rename, rmtree, fsync, unlink = layout.os.rename, layout.shutil.rmtree, layout._fsync, Path.unlink
    monkeypatch.setattr(layout.os, "rename", lambda a, b: (events.append(f"rename {Path(a).name}"), rename(a, b))[1])
    monkeypatch.setattr(layout.shutil, "rmtree", lambda p, **k: (events.append("rmtree"), rmtree(p, **k))[1])
    monkeypatch.setattr(layout, "_fsync", lambda p: (events.append(f"fsync {Path(p).name}"), fsync(p))[1])
    monkeypatch.setattr(store, "_fsync", lambda p: (events.append(f"fsync {Path(p).name}"), fsync(p))[1])
    monkeypatch.setattr(Path, "unlink", lambda p, **k: (events.append("unlink chunk"), unlink(p, **k))[1])
    model.learn(20, callback=callback, reset_num_timesteps=False)  # writes the one at 60, rotates 40 away
    rotation = events[events.index("rename checkpoint_40_steps") :]
    assert rotation[1] == "fsync checkpoints", rotation
    assert rotation.index("rmtree") > 1 and rotation.index("unlink chunk") > rotation.index("rmtree")
    assert rotation[-1] == f"fsync {store.CHUNK_DIR}"
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [60]


def test_a_second_learn_continues_the_add_count_of_sb3_s_buffers(tmp_path):
    """The add after the last step of a learn() is counted at its rollout's end, so the next learn() (the same run
    going on) finds the buffer as the count left it: its first checkpoint writes the rows added since the previous
    one, not every row again."""
    model = SAC(
        "MlpPolicy", pendulums(1), buffer_size=40, learning_starts=10, batch_size=8, policy_kwargs=dict(net_arch=[8]),
        seed=4,
    )  # fmt: skip
    callback = ResumableCheckpointCallback(20, tmp_path, keep_last=3, episode_end_wait=0)
    model.learn(21, callback=callback)
    model.learn(20, callback=callback, reset_num_timesteps=False)
    checkpoints = find_checkpoints(tmp_path)
    assert [c.num_timesteps for c in checkpoints] == [20, 40]
    assert new_chunks(checkpoints, "actions")[1] == 20 + 2  # the 20 adds and the rows beside the head


def test_a_one_row_sb3_buffer_is_written_whole_at_each_checkpoint(tmp_path):
    """Each add of a 1-row buffer rewrites its only row without moving pos: no count of adds can follow it, and
    each checkpoint holds the row as it was at its snapshot."""
    model = SAC(
        "MlpPolicy", pendulums(1), buffer_size=1, learning_starts=5, batch_size=1, policy_kwargs=dict(net_arch=[8]),
        seed=5,
    )  # fmt: skip
    callback = RecordingPickles(10, tmp_path / "checkpoints", keep_last=3, episode_end_wait=0)
    model.learn(31, callback=callback)
    kept = find_checkpoints(tmp_path / "checkpoints")
    assert [c.num_timesteps for c in kept] == [10, 20, 30]
    for checkpoint in kept:
        assert_same(buffer_data(read_replay_buffer(checkpoint.path)), buffer_data(pickled(tmp_path, checkpoint)))


def test_a_checkpoint_that_cannot_be_read_for_a_moment_is_not_rotated_away_with_its_chunks(tmp_path, monkeypatch):
    """Rotation lists the folder again after the commit: a read of the new checkpoint that fails for a moment (an
    EIO, an NFS hiccup) must not drop it from the kept ones, whose chunks alone survive the clean-up; at the next
    start, a manifest that cannot be read spares every chunk."""
    from sb3_vsimba.checkpoints import layout

    folder = tmp_path / "checkpoints"
    check, flaky = layout._check_manifest, {"name": "checkpoint_40_steps"}

    def failing_once(path: Path, replay: bool = True) -> Any:
        if path.name == flaky.get("name"):
            flaky.clear()
            return None, "manifest.json cannot be read ([Errno 5] Input/output error)"
        return check(path, replay)

    monkeypatch.setattr(layout, "_check_manifest", failing_once)
    model = make_model(make_env())
    model.learn(41, callback=ResumableCheckpointCallback(20, folder, keep_last=1, episode_end_wait=0))
    assert not flaky, "the listing was not made to fail"
    (kept,) = find_checkpoints(folder)
    assert kept.num_timesteps == 40
    assert read_replay_buffer(kept.path).pos == 40  # every chunk it names is there

    (kept.path / "manifest.json").rename(kept.path / "manifest.moved")  # unreadable at the next start
    chunks = sorted((folder / store.CHUNK_DIR).iterdir())
    callback = ResumableCheckpointCallback(20, folder, keep_last=1, episode_end_wait=0)
    make_model(make_env()).learn(1, callback=callback)
    assert sorted((folder / store.CHUNK_DIR).iterdir()) == chunks


def test_without_replay_a_truncated_replay_file_stops_no_resume_and_other_damage_gets_no_such_advice(tmp_path):
    """The replay's own files (the chunked buffer's state, or a full pickle) truncated in every kept checkpoint:
    the checkpoints are incomplete with the replay, complete without it. A model.zip damaged in every one is not
    something --without-replay mends, and the error does not offer it."""
    train_run(tmp_path / "run", 170, stop_at=150)
    folder = tmp_path / "run" / "checkpoints"
    kept = find_checkpoints(folder)
    for checkpoint in kept:
        with open(checkpoint.path / store.REPLAY_STATE_FILE, "r+b") as file:
            file.truncate(10)
    assert find_checkpoints(folder, warn=False) == []
    with pytest.warns(UserWarning, match="without its replay buffer: all its stored transitions are lost"):
        model, _ = load_checkpoint(folder, make_env(), callback=make_callbacks(tmp_path / "run"), without_replay=True)
    assert model.num_timesteps == kept[-1].num_timesteps and model.replay_buffer.size() == 0

    train_run(tmp_path / "other", 170, stop_at=150)
    for checkpoint in find_checkpoints(tmp_path / "other" / "checkpoints"):
        _flip(checkpoint.path / "model.zip")
    with pytest.warns(UserWarning, match="Skipping the damaged checkpoint"), pytest.raises(FileNotFoundError) as error:
        load_checkpoint(tmp_path / "other" / "checkpoints", make_env())
    assert "model.zip does not match" in str(error.value) and "--without-replay" not in str(error.value)


def test_an_older_kept_checkpoint_that_cannot_be_read_for_a_moment_keeps_its_folder_and_chunks(tmp_path, monkeypatch):
    """At the third commit (keep_last=2), the kept checkpoint at 40 cannot be read for a moment: rotation neither
    deletes its folder nor the clean-up its chunks, and it is whole once it can be read again."""
    from sb3_vsimba.checkpoints import callback as callback_module

    folder = tmp_path / "checkpoints"
    flaky, read_text, rotate = {"on": False}, Path.read_text, callback_module.rotate

    def failing_read(path: Path, *args: Any, **kwargs: Any) -> str:
        if flaky["on"] and path.parent.name == "checkpoint_40_steps":
            raise OSError(errno.EIO, "Input/output error")
        return read_text(path, *args, **kwargs)

    def rotate_while_40_fails(save_path: Path, keep_last: int, newest: Any) -> Any:
        flaky["on"] = newest.num_timesteps == 60
        try:
            return rotate(save_path, keep_last, newest)
        finally:
            flaky["on"] = False

    monkeypatch.setattr(Path, "read_text", failing_read)
    monkeypatch.setattr(callback_module, "rotate", rotate_while_40_fails)
    model = make_model(make_env())
    model.learn(61, callback=ResumableCheckpointCallback(20, folder, keep_last=2, episode_end_wait=0))
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [20, 40, 60]
    assert read_replay_buffer(folder / "checkpoint_40_steps").pos == 40  # every chunk it names is there


def test_missing_chunks_and_parity_files_are_rebuilt_when_training_starts(tmp_path):
    """A chunk or a parity file gone from a kept checkpoint halves its group's redundancy: it is rebuilt from the
    group, with a warning, when training starts on the folder, not only when a resume happens to read it."""
    folder = tmp_path / "checkpoints"
    model = make_model(make_env())
    callback = ResumableCheckpointCallback(20, folder, keep_last=2, episode_end_wait=0)
    model.learn(41, callback=callback)
    newest = find_checkpoints(folder)[-1]
    group, members = next((g, m) for g, m in sorted(newest.manifest["parity"].items()) if "frames" in g)
    other_group = next(g for g in sorted(newest.manifest["parity"]) if g != group)
    gone = {name: (folder / name).read_bytes() for name in (members[0], other_group)}
    for name in gone:
        (folder / name).unlink()
    with pytest.warns(UserWarning, match="rebuilt from its parity group") as warned:
        model.learn(1, callback=callback, reset_num_timesteps=False)
    assert len([w for w in warned if "rebuilt" in str(w.message)]) == 2
    for name, data in gone.items():
        assert (folder / name).read_bytes() == data


def test_a_run_resumed_from_a_layout_2_checkpoint_goes_on_writing_only_what_it_adds(tmp_path):
    """Checkpoints written before the parity files (layout 2: no sequence, no parity) resume bitwise, and the next
    checkpoint builds on their chunks instead of writing every row again, which a preemption right after the resume
    could not fit into its grace period."""
    total, crash = 170, 150
    reference, _ = train_run(tmp_path / "ref", total)
    train_run(tmp_path / "run", total, stop_at=crash)
    folder = tmp_path / "run" / "checkpoints"
    for checkpoint in find_checkpoints(folder):
        manifest = dict(checkpoint.manifest, format_version=2)
        for group in manifest.pop("parity"):
            del manifest["chunks"][group]
            (folder / group).unlink(missing_ok=True)
        del manifest["sequence"]
        (checkpoint.path / "manifest.json").write_text(json.dumps(manifest))
    old = find_checkpoints(folder)[-1]
    resumed, _ = train_run(tmp_path / "run", total, resumed=True)
    assert_same(snapshot(resumed), snapshot(reference))
    written = [c for c in find_checkpoints(folder) if c.num_timesteps > old.num_timesteps]
    assert written and set(written[0].manifest["chunks"]) & set(old.manifest["chunks"]), "every row written again"
