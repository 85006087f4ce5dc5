"""`sb3-vsimba sweep` with real Ray (a local Ray started by the sweep, nothing mocked) on tiny DMC runs.

Runs use action repeat 8 (episodes of 125 agent steps), 32x32 frames, batch 8 and a 200-transition buffer, so a
run is mostly the start of its process. The grid, SIGKILL and overhead tests are `slow`; one end-to-end sweep
(two variants, then a second invocation that starts no run) stays in the default suite.
"""

import contextlib
import errno
import fcntl
import io
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from rl_zoo3.utils import StoreDict

from sb3_vsimba import VSimbaSAC, buffers
from sb3_vsimba.baselines import DrQv2Policy
from sb3_vsimba.buffers import GPU_SHARE_ENV, estimate_memory
from sb3_vsimba.cli import plot
from sb3_vsimba.envs import PAPER_TASKS
from sb3_vsimba.sweep import VARIANTS, RunSpec, engine, keeper, plan_runs, run_sweep, sweep_status
from sb3_vsimba.sweep.cli import sweep
from sb3_vsimba.sweep.engine import RunFailed, train_environment, train_task
from sb3_vsimba.sweep.grid import PROCESS_MARGIN, parse_bytes, parse_seeds, parse_tasks
from sb3_vsimba.sweep.keeper import newest_checkpoint_steps
from sb3_vsimba.sweep.state import DONE_FILE, LOG_FILE, RUN_FILE, read_json, run_status, status_table, write_json
from sb3_vsimba.train import VSimbaExperimentManager, train
from sb3_vsimba.vec_env import VecReturnScaling

TASKS = ["dmc-cartpole-balance", "dmc-cup-catch"]
#: Train options of every test run: tiny and fast.
TINY = [
    "--env-kwargs",
    "action_repeat:8",
    "image_size:32",
    "shadows:False",
    "--hyperparams",
    "buffer_size:200",
    "learning_starts:100",
    "batch_size:8",
]
EVAL = ["--eval-freq", "80", "--eval-episodes", "1"]


@pytest.fixture
def ray_tmpdir(tmp_path_factory, monkeypatch):
    """Ray's session files under pytest's temporary folder (a short path: Ray's socket paths are limited)."""
    path = tmp_path_factory.mktemp("r")
    monkeypatch.setenv("RAY_TMPDIR", str(path))
    monkeypatch.setenv("MUJOCO_GL", "egl")
    return path


def sweep_args(storage: Path, *extra: str, tasks=TASKS[:1], seeds=("0",), variants=("vsimba", "no-ln")) -> list[str]:
    return [
        "--tasks",
        *tasks,
        "--seeds",
        *seeds,
        "--variants",
        *variants,
        "--storage",
        str(storage),
        "-n",
        "160",
        *TINY,
        *EVAL,
        "--status-interval",
        "5",
        *extra,
    ]


# Grid, commands and estimates: no Ray.


def test_tasks_seeds_and_variants():
    assert parse_tasks(["dmc-medium"]) == list(PAPER_TASKS["dmc-medium"])
    paper = parse_tasks(["paper"])
    assert len(paper) == 29 and set(paper) == {env_id for ids in PAPER_TASKS.values() for env_id in ids}
    # Short ids, full ids and benchmarks mix; duplicates are dropped.
    assert parse_tasks(["dmc-cheetah-run", "vsimba/dmc-cheetah-run-v0", "adroit"]) == [
        "vsimba/dmc-cheetah-run-v0",
        *PAPER_TASKS["adroit"],
    ]
    assert parse_seeds(["0-4"]) == [0, 1, 2, 3, 4]
    assert parse_seeds(["0", "1", "2"]) == [0, 1, 2]
    assert parse_seeds(["3", "1-2", "2"]) == [3, 1, 2]
    assert parse_bytes("12G") == 12 * 2**30 and parse_bytes("500MiB") == 500 * 2**20 and parse_bytes(1024) == 1024
    assert set(VARIANTS) >= {
        "vsimba",
        "sac",
        "drqv2",
        "impala",
        "no-ln",
        "no-input-norm",
        "ln-no-affine",
        "no-residual",
        "no-wd",
        "mse-critic",
        "no-reward-scaling",
    }


def test_plan_runs_commands_and_estimates(tmp_path):
    runs = plan_runs(
        tmp_path,
        ["dmc-cheetah-run", "metaworld-assembly"],
        ["0-1"],
        ["vsimba", "sac", "no-ln"],
        hyperparams=["policy_kwargs:dict(n_critics=2)"],
        train_options=["--eval-freq", "10000"],
    )
    assert len(runs) == 2 * 2 * 3
    assert len({run.folder for run in runs}) == len(runs)
    # Each command is `train`'s own command line: rl-zoo's parser reads the variant's and the user's values back.
    no_ln = next(run for run in runs if run.variant == "no-ln" and run.seed == 1)
    args = shlex.split(shlex.join(no_ln.command(threads=2)))
    assert args[:2] == ["sb3-vsimba", "train"]
    index = args.index("--hyperparams")
    parsed = StoreDict(["--hyperparams"], "hyperparams", nargs="+")
    namespace = type("Namespace", (), {})()
    parsed(None, namespace, args[index + 1 : args.index("--eval-freq")])
    assert namespace.hyperparams == {"policy_kwargs": {"use_layer_norm": False, "n_critics": 2}}
    assert args[args.index("--seed") + 1] == "1" and args[args.index("--num-threads") + 1] == "2"
    assert args[args.index("--algo") + 1] == "vsimba_sac"
    assert next(run for run in runs if run.variant == "sac").algo == "sac"
    # 500k agent steps of 84x84 RGB, frame stack 3: the buffer's own estimate, written out.
    frames = (500_000 + 3 + math.ceil(500_000 / 100) + 3) * 3 * 84 * 84
    assert no_ln.replay_bytes == sum(estimate_memory(500_000, (3, 84, 84), 38)) and no_ln.replay_bytes > frames
    assert no_ln.replay_bytes - frames < 500_000 * 200
    # Checkpoints are on for 500k-step runs: two kept, each with the replay buffer.
    assert 2 * no_ln.replay_bytes < no_ln.disk_bytes < 2 * no_ln.replay_bytes + 10 * 10**9


def test_a_user_policy_kwarg_that_the_variant_also_sets_wins(tmp_path):
    """A variant's policy_kwargs and the user's share a key: the plan takes the user's value (rl-zoo's parser reads
    it back from the command line) instead of failing on the repeated keyword."""
    (run,) = plan_runs(
        tmp_path,
        ["dmc-cheetah-run"],
        ["0"],
        ["no-ln"],
        hyperparams=["policy_kwargs:dict(use_layer_norm=True, n_critics=2)"],
    )
    args = run.train_args
    parsed = StoreDict(["--hyperparams"], "hyperparams", nargs="+")
    namespace = type("Namespace", (), {})()
    parsed(None, namespace, list(args[args.index("--hyperparams") + 1 :]))
    assert namespace.hyperparams == {"policy_kwargs": {"use_layer_norm": True, "n_critics": 2}}


def test_dry_run_prints_every_run_and_starts_nothing(tmp_path, capsys):
    storage = tmp_path / "sweep"
    result = sweep(sweep_args(storage, "--dry-run", "--gpus-per-run", "0.25", tasks=TASKS, seeds=("0-1",)))
    out = capsys.readouterr().out
    assert out.startswith("8 runs: 2 tasks x 2 seeds x 2 variants")
    commands = [line.strip() for line in out.splitlines() if line.strip().startswith("sb3-vsimba train")]
    assert commands == [shlex.join(run.command(1)) for run in result.runs]
    assert "0.25 GPU" in out and "Total: 8 runs" in out and "2 GPUs" in out
    ram = (result.runs[0].replay_bytes + PROCESS_MARGIN) / 2**30
    assert f"RAM {ram:.1f} GiB" in out
    assert not storage.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--tasks", "dmc-cheetah-rnu"],
            r"Unknown task or benchmark 'dmc-cheetah-rnu'\. Did you mean: dmc-cheetah-run",
        ),
        (["--tasks", "dmc-meduim"], r"Unknown task or benchmark 'dmc-meduim'\. Did you mean: dmc-medium"),
        (["--tasks", "dmc-cheetah-run", "--variants", "no-lnn"], r"Unknown variant 'no-lnn'\. Did you mean: no-ln"),
        (["--tasks", "dmc-cheetah-run", "--seeds", "4-0"], "the first seed must not exceed the last"),
        (["--tasks", "dmc-cheetah-run", "-f", "logs"], "-f cannot be passed to a sweep's runs"),
        (["--tasks", "dmc-cheetah-run", "--env", "vsimba/dmc-cheetah-run-v0"], "--env cannot be passed.*use --tasks"),
        (["--tasks", "dmc-cheetah-run", "--checkpoint-folder", "c"], "--checkpoint-folder cannot be passed.*its own"),
        (["--tasks", "dmc-cheetah-run", "--without-replay"], "--without-replay cannot be passed.*--without-replay`"),
        (["--tasks", "dmc-cheetah-run", "--hyperparams", "policy:DrQv2"], "Quote strings inside the value"),
        (["--tasks", "dmc-cheetah-run", "--address", "127.0.0.1:1"], "No Ray cluster answers at --address 127.0.0.1:1"),
        (
            ["--tasks", "dmc-cheetah-run", "--address", "ray://127.0.0.1:1"],
            "No Ray cluster answers at --address ray://",
        ),
    ],
)
def test_bad_inputs_fail_before_any_run(tmp_path, argv, message):
    storage = tmp_path / "sweep"
    with pytest.raises((ValueError, ConnectionError), match=message):
        sweep([*argv, "--storage", str(storage)])
    assert not list(storage.rglob(LOG_FILE))


def test_memory_larger_than_any_node_fails_before_any_run(tmp_path, ray_tmpdir):
    storage = tmp_path / "sweep"
    with pytest.raises(ValueError, match=r"more than any node of the Ray cluster has .*--memory-per-run"):
        sweep(sweep_args(storage, "--memory-per-run", "64T"))
    assert not list(storage.rglob(LOG_FILE))


@pytest.mark.usefixtures("one_torch_thread")
def test_variants_reach_the_model(tmp_path, monkeypatch):
    """Each variant's train command builds the model it names (rl-zoo builds it; training is skipped)."""
    built = {}
    monkeypatch.setattr(VSimbaExperimentManager, "learn", lambda self, model: built.update(model=model))
    monkeypatch.setattr(VSimbaExperimentManager, "save_trained_model", lambda self, model: None)
    runs = plan_runs(
        tmp_path, TASKS[:1], ["0"], ["vsimba", "drqv2", "no-wd", "no-reward-scaling"], 160, TINY[5:], TINY[1:4]
    )
    models = {}
    for run in runs:
        train([*run.train_args, "--eval-freq", "-1"])
        models[run.variant] = built.pop("model")
    assert isinstance(models["drqv2"].policy, DrQv2Policy)
    assert models["no-wd"].critic.optimizer.defaults["weight_decay"] == 0.0
    assert models["vsimba"].critic.optimizer.defaults["weight_decay"] == pytest.approx(1e-2)
    assert isinstance(models["vsimba"].get_vec_normalize_env(), VecReturnScaling)
    assert models["no-reward-scaling"].get_vec_normalize_env() is None


# With Ray.


def test_failed_run_shows_its_error_and_last_log_lines(tmp_path, ray_tmpdir, capsys):
    storage = tmp_path / "sweep"
    # rl-zoo evaluates the value; the policy rejects the keyword when the run builds its model.
    argv = sweep_args(storage, "--max-failures", "0", variants=("vsimba",))
    argv[argv.index("--hyperparams") + 1 : argv.index("--hyperparams") + 1] = ["policy_kwargs:dict(bogus_kwarg=1)"]
    with pytest.raises(SystemExit, match="1"):
        sweep(argv)
    capsys.readouterr()
    sweep(["--status", str(storage)])
    out = capsys.readouterr().out
    assert "1 runs: 0 queued, 0 running, 0 done, 1 failed" in out
    assert "FAILED vsimba/vsimba-dmc-cartpole-balance-v0/seed_0" in out and "train exited with code 1" in out
    assert "bogus_kwarg" in out.split("FAILED")[1]  # the traceback's last lines


def test_sweep_end_to_end_and_rerun_starts_nothing(tmp_path, ray_tmpdir, capsys):
    storage = tmp_path / "sweep"
    command = dict(n_timesteps=160, hyperparams=TINY[5:], env_kwargs=TINY[1:4], train_options=EVAL)
    result = run_sweep(TASKS[:1], ["0"], ["vsimba", "no-ln"], storage, **command, status_interval=5)
    assert sorted(result.started) == sorted(run.key for run in result.runs) and len(result.runs) == 2
    assert [status.state for status in result.statuses] == ["done", "done"]
    for run in result.runs:
        # The layout of `sb3-vsimba train -f FOLDER`, one thread per run.
        model = VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip")
        assert model.num_timesteps == 160
        with np.load(run.run_dir / "evaluations.npz") as data:
            np.testing.assert_array_equal(data["env_steps"], [80 * 8, 160 * 8])
        assert shlex.join(run.command(1)[2:]) in (run.folder / LOG_FILE).read_text()
        assert (run.folder / DONE_FILE).is_file() and any((run.folder / "tb").iterdir())
    no_ln = VSimbaSAC.load(result.runs[1].run_dir / "vsimba-dmc-cartpole-balance-v0.zip")
    assert no_ln.policy_kwargs["use_layer_norm"] is False

    written = plot([str(storage), "--out", str(tmp_path / "figures"), "--reps", "50", "--no-progress"])
    assert {path.name for path in written} == {"tasks_other.png", "scores.md", "curves.csv"}
    assert "| Task | (a) no LayerNorm | V-Simba |" in (tmp_path / "figures" / "scores.md").read_text()

    # The same command again: every run has finished, nothing starts (not even Ray).
    capsys.readouterr()
    again = run_sweep(TASKS[:1], ["0"], ["vsimba", "no-ln"], storage, **command)
    assert again.started == [] and "2 of 2 runs have finished already" in capsys.readouterr().out
    assert [status.state for status in sweep_status(storage)] == ["done", "done"]
    # Another configuration in the same storage is refused instead of mixing results.
    with pytest.raises(ValueError, match="made with other train arguments"):
        run_sweep(TASKS[:1], ["0"], ["vsimba"], storage, n_timesteps=100, hyperparams=TINY[5:], env_kwargs=TINY[1:4])


@pytest.mark.slow
def test_grid_of_two_tasks_two_seeds_two_variants(tmp_path, ray_tmpdir, capsys):
    storage = tmp_path / "sweep"
    start = time.monotonic()
    result = sweep(sweep_args(storage, tasks=TASKS, seeds=("0-1",)))
    print(f"8 runs in {time.monotonic() - start:.0f} s", file=sys.stderr)
    assert len(result.started) == 8 and {status.state for status in result.statuses} == {"done"}
    written = plot([str(storage), "--out", str(tmp_path / "figures"), "--reps", "50", "--no-progress"])
    scores = (tmp_path / "figures" / "scores.md").read_text()
    assert "| Task | (a) no LayerNorm | V-Simba |" in scores
    assert "| cartpole-balance |" in scores and "| cup-catch |" in scores and "(2) |" in scores
    assert len(written) == 3
    sweep(["--status", str(storage)])
    assert "8 runs: 0 queued, 0 running, 8 done, 0 failed" in capsys.readouterr().out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A killed child stays a zombie until its parent reaps it.
    try:
        with open(f"/proc/{pid}/stat") as file:
            return file.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _checkpoint_written(run, steps: int) -> bool:
    return (run.run_dir / "checkpoints" / f"checkpoint_{steps}_steps" / "manifest.json").is_file()


def _wait(condition, process: subprocess.Popen, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, process.stdout.read()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _tiny_sweep(storage: Path, *extra: str) -> tuple[list[str], RunSpec]:
    """A one-run sweep of 300 agent steps with checkpoints at the episode ends after 100 and 200 (125, 250)."""
    argv = sweep_args(storage, "--checkpoint-freq", "100", *extra, variants=("vsimba",))
    argv[argv.index("-n") + 1] = "300"
    train_options = [*EVAL, "--checkpoint-freq", "100"]
    (run,) = plan_runs(storage.resolve(), TASKS[:1], ["0"], ["vsimba"], 300, TINY[5:], TINY[1:4], train_options)
    return [sys.executable, "-m", "sb3_vsimba.cli", "sweep", *argv], run


ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.mark.slow
def test_a_sigkilled_worker_stops_its_run_with_a_checkpoint_and_a_sigkilled_train_is_retried(tmp_path, ray_tmpdir):
    """SIGKILL of the Ray worker of a run: its keeper stops the train, which writes a checkpoint and exits 75 (the
    run is preempted), and Ray's retry resumes from that checkpoint once the train has exited. SIGKILL of the
    retried train then: the attempt fails and Ray retries it from the newest checkpoint. The run ends with every
    evaluation once."""
    command, run = _tiny_sweep(tmp_path / "sweep", "--max-failures", "2")
    env = {**os.environ, **ONE_THREAD}
    sweep_process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait(lambda: _checkpoint_written(run, 125), sweep_process)
    first = read_json(run.folder / RUN_FILE)
    os.kill(first["worker_pid"], signal.SIGKILL)
    _wait(lambda: not _alive(first["pid"]), sweep_process, timeout=60)  # the train stopped with a checkpoint
    _wait(lambda: read_json(run.folder / RUN_FILE).get("attempts") == 2, sweep_process)
    second = read_json(run.folder / RUN_FILE)
    preempted_at = int(re.search(r"preempted by SIGTERM at step (\d+)", (run.folder / LOG_FILE).read_text())[1])
    assert second["start_steps"] == preempted_at > 125 and second["worker_pid"] != first["worker_pid"]
    assert second["preemptions"] == 1
    _wait(lambda: newest_checkpoint_steps(run.run_dir) > preempted_at, sweep_process)
    os.kill(second["pid"], signal.SIGKILL)
    output, _ = sweep_process.communicate(timeout=600)
    assert sweep_process.returncode == 0, output

    state = read_json(run.folder / RUN_FILE)
    assert state["attempts"] == 3 and state["start_steps"] > preempted_at and state["state"] == "done"
    attempts = (run.folder / LOG_FILE).read_text().split("=== attempt")[1:]
    commands = [attempt.splitlines()[0] for attempt in attempts]
    assert len(attempts) == 3 and "--resume" not in commands[0]
    assert all(f"--resume {run.run_dir}" in command for command in commands[1:])
    assert "train exited with status -9" in attempts[1]
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps == 300
    with np.load(run.run_dir / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [80, 160, 240])
    assert json.loads((run.folder / DONE_FILE).read_text())["attempts"] == 3


@pytest.fixture
def interruptible_children():
    """Children that turn SIGINT into KeyboardInterrupt. Run as a background job of a non-interactive shell, this
    process ignores SIGINT, and exec passes an ignored signal on to every child; a handled one it resets to the
    default, which the child's Python turns into KeyboardInterrupt."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.slow
@pytest.mark.usefixtures("interruptible_children")
def test_ctrl_c_stops_cleanly_and_the_rerun_resumes(tmp_path, ray_tmpdir, capsys):
    storage = tmp_path / "sweep"
    command, run = _tiny_sweep(storage)
    env = {**os.environ, **ONE_THREAD}
    sweep_process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait(lambda: _checkpoint_written(run, 125), sweep_process)
    pid = read_json(run.folder / RUN_FILE)["pid"]
    sweep_process.send_signal(signal.SIGINT)
    output, _ = sweep_process.communicate(timeout=120)
    assert sweep_process.returncode == 1, output
    assert "Stopped: the runs keep their newest checkpoint" in output
    assert "1 runs: 0 queued, 0 running, 0 done, 0 failed, 1 stopped" in output
    _wait(lambda: not _alive(pid), sweep_process, timeout=30)
    assert not (run.folder / DONE_FILE).exists() and _checkpoint_written(run, 125)

    sweep(command[4:])  # the same command again resumes the run
    attempts = (run.folder / LOG_FILE).read_text().split("=== attempt")[1:]
    assert len(attempts) == 2 and f"--resume {run.run_dir}" in attempts[1]
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps == 300
    assert "1 runs: 0 queued, 0 running, 1 done, 0 failed" in capsys.readouterr().out


# The keeper: outcomes, the run folder's lock.


def test_the_keeper_names_each_exit_of_a_train(tmp_path):
    """What an attempt's exit status means for its run, against the cases one by one."""
    run = _tiny_run(tmp_path / "sweep").to_dict()
    run["attempt"] = 2
    run_dir = Path(run["run_dir"])
    final = run_dir / f"{run_dir.name.rsplit('_', 1)[0]}.zip"

    def outcome(code: int, start: int | None = None) -> dict:
        return keeper.outcome(code, run, start)

    assert outcome(75)["state"] == outcome(-signal.SIGTERM)["state"] == outcome(-signal.SIGUSR1)["state"] == "preempted"
    assert outcome(75)["progress"] is False  # no checkpoint yet
    (run_dir / "checkpoints" / "checkpoint_130_steps").mkdir(parents=True)
    (run_dir / "checkpoints" / "checkpoint_130_steps" / "manifest.json").write_text(json.dumps({"sequence": 0}))
    assert outcome(75, None)["progress"] and outcome(75, 125)["progress"] and not outcome(75, 130)["progress"]
    assert outcome(75)["checkpoint_steps"] == 130
    assert outcome(1)["error"] == "attempt 2: train exited with code 1"
    assert outcome(-signal.SIGKILL)["error"] == "attempt 2: train was killed by SIGKILL"
    assert "ended without writing" in outcome(0)["error"]
    model = VSimbaSAC("MlpPolicy", "Pendulum-v1", buffer_size=10, learning_starts=10)
    model.learn(20)
    model.save(final)
    assert "at 20 of 300 agent steps (an interrupted train saves its model" in outcome(0)["error"]
    model.num_timesteps = 300
    model.save(final)
    assert outcome(0) == {"state": "done", "error": None, "checkpoint_steps": 130, "progress": True}


def test_the_keeper_waits_for_the_lock_and_goes_on_without_one_where_the_filesystem_has_none(tmp_path, monkeypatch):
    log = io.BytesIO()
    held = os.open(tmp_path / keeper.LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(held, fcntl.LOCK_EX)  # the previous attempt's train
    with pytest.raises(BlockingIOError):
        keeper._lock(tmp_path / keeper.LOCK_FILE, log, timeout=0.5)
    assert b"waiting for the previous attempt's train to exit" in log.getvalue()
    with ThreadPoolExecutor(1) as pool:
        waiting = pool.submit(keeper._lock, tmp_path / keeper.LOCK_FILE, log, 30)
        time.sleep(0.5)
        assert not waiting.done()
        os.close(held)  # that train exits
        os.close(waiting.result(timeout=10))

    def no_locks(fd: int, operation: int) -> None:
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(keeper.fcntl, "flock", no_locks)
    os.close(keeper._lock(tmp_path / keeper.LOCK_FILE, log, timeout=30))
    assert b"has no file locks (No locks available): no lock held" in log.getvalue()


def test_a_signal_while_the_keeper_waits_for_the_lock_starts_no_train(tmp_path):
    """A job-wide SIGTERM reaches a keeper that still waits for the previous attempt's train: once it has the lock it
    starts no train (which would only be stopped again) and says why."""
    folder = tmp_path / "run"
    folder.mkdir()
    held = os.open(folder / keeper.LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(held, fcntl.LOCK_EX)  # the previous attempt's train
    spec = {"folder": str(folder), "state_file": str(folder / RUN_FILE), "log_file": str(folder / LOG_FILE)}
    handlers = {
        signum: signal.getsignal(signum) for signum in (*keeper.PREEMPTION_SIGNALS, signal.SIGINT, signal.SIGHUP)
    }

    def preempt_then_exit() -> None:
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)
        os.close(held)  # that train exits

    ours, theirs = socket.socketpair()
    try:
        with ThreadPoolExecutor(1) as pool:
            pool.submit(preempt_then_exit)
            result = keeper.keep({**spec, "lock_timeout": 30}, theirs)
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        ours.close()
        theirs.close()
    assert result == {"state": "queued", "error": "SIGTERM arrived before its train started"}
    log = (folder / LOG_FILE).read_text()
    assert "SIGTERM arrived before the train started: nothing to do" in log and "=== attempt" not in log


def test_the_kubernetes_prestop_hook_of_the_docs_stops_the_trainers_and_waits_for_their_keepers(tmp_path):
    """docs/guide/sweeps.md's preStop hook, as written there, in a PID namespace of its own (pkill and pgrep see its
    processes only) with a stand-in trainer (exits 75 on SIGTERM) and keeper (exits 2 s later): the hook must send
    the trainer SIGTERM, wait for the keeper, and not match its own shell."""
    namespace = ["unshare", "--pid", "--fork", "--mount-proc"]
    if shutil.which("unshare") is None or subprocess.run([*namespace, "true"]).returncode:
        pytest.skip("no PID namespace here (unshare needs root): the hook would signal this machine's processes")
    docs = (Path(__file__).parents[1] / "docs" / "guide" / "sweeps.md").read_text()
    hook = json.loads(re.search(r"command: (\[\"sh\", \"-c\".*\])", docs).group(1))
    trainer = "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(75)); time.sleep(60)"
    python = shlex.quote(sys.executable)
    # A file, not `sh -c`: the script's text would be in that shell's command line, which the patterns match.
    script = tmp_path / "pod.sh"
    script.write_text(
        f"{python} -c {shlex.quote(trainer)} sb3_vsimba.cli train & t=$!\n"
        f"{python} -c 'import time; time.sleep(2)' sb3_vsimba/sweep/keeper.py & k=$!\n"
        "sleep 0.5; start=$(date +%s)\n"
        f'{shlex.join(hook)}; echo "hook $?"; end=$(date +%s)\n'
        'wait $t; echo "trainer $?"\n'
        "kill -0 $k 2>/dev/null || echo 'keeper gone'\n"
        'echo "waited $((end - start))"\n'
    )
    done = subprocess.run([*namespace, "sh", str(script)], capture_output=True, text=True, timeout=60)
    lines = done.stdout.splitlines()
    assert lines[:3] == ["hook 0", "trainer 75", "keeper gone"], done.stdout + done.stderr
    assert int(lines[3].split()[1]) >= 1, "the hook did not wait for the keeper"


def test_a_zombie_keeper_is_not_alive():
    """A keeper that ended but is not reaped yet (its parent the driver, as a container's PID 1) counts as ended."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while Path(f"/proc/{child.pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert not keeper.alive(child.pid) and keeper.alive(os.getpid())
    child.wait()
    assert not keeper.alive(child.pid)


# Preemption, interrupted runs, lost nodes, GPU shares.

#: An environment variable that every process of a test's "job" inherits, as a cgroup holds a Slurm job's processes
#: whatever their session or parent.
JOB_MARK = "SB3_VSIMBA_TEST_JOB"


def _job_processes(mark: str) -> dict[int, str]:
    """The live processes of the job ``mark`` (:data:`JOB_MARK`), with their command lines."""
    found = {}
    for entry in os.listdir("/proc"):
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes()
            command = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError):
            continue
        if f"{JOB_MARK}={mark}".encode() in environ.split(b"\0") and _alive(int(entry)):
            found[int(entry)] = command
    return found


def _preempt_the_job(mark: str, kill_wait: float = 30.0) -> tuple[dict[int, str], dict[int, str]]:
    """Slurm's preemption of the job ``mark``: SIGTERM to every process of it, SIGKILL to those left after
    ``kill_wait`` s (Slurm's default ``KillWait``); return the processes signalled and those killed."""
    signalled = _job_processes(mark)
    for pid in signalled:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + kill_wait
    while _job_processes(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    killed = _job_processes(mark)
    for pid in killed:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return signalled, killed


@pytest.fixture
def job_mark(request):
    """The :data:`JOB_MARK` of the test's job; whatever of the job is left at the end is killed."""
    mark = f"{os.getpid()}-{request.node.name}"
    yield mark
    for pid in _job_processes(mark):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("vec_env", ["dummy", "subproc"])
def test_a_sigterm_to_every_process_of_the_job_checkpoints_the_run_and_the_rerun_resumes_from_it(
    tmp_path, ray_tmpdir, job_mark, vec_env
):
    """A one-run sweep in its own session, as a Slurm job: SIGTERM to all its processes (the driver, Ray's, the
    keeper, the train, its env workers) after the run's first checkpoint, SIGKILL 30 s later. The train writes a
    checkpoint after the signal, every process exits inside the grace period, the run is `preempted` and the driver
    exits 75; the same command again resumes from that checkpoint and ends with every evaluation once."""
    storage = tmp_path / "sweep"
    command, run = _tiny_sweep(storage, "--vec-env", vec_env)
    env = {**os.environ, **ONE_THREAD, JOB_MARK: job_mark}
    sweep_process = subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    _wait(lambda: _checkpoint_written(run, 125), sweep_process)
    signal_time = time.time()
    signalled, killed = _preempt_the_job(job_mark)
    output, _ = sweep_process.communicate(timeout=60)
    commands = list(signalled.values())
    assert any("keeper.py" in c for c in commands) and any("sb3_vsimba.cli train" in c for c in commands)
    assert any("raylet" in c for c in commands) and len(signalled) >= 8, commands
    if vec_env == "subproc":  # the env worker: forked from the train, or from its forkserver
        assert len([c for c in commands if "sb3_vsimba.cli train" in c or "multiprocessing" in c]) >= 2, commands
    assert not killed, f"still alive {time.time() - signal_time:.0f} s after SIGTERM: {killed}"
    assert sweep_process.returncode == 75, output
    assert "1 runs: 0 queued, 0 running, 0 done, 0 failed, 1 preempted" in output, output
    state = read_json(run.folder / RUN_FILE)
    assert state["state"] == "preempted" and state["preemptions"] == 1 and state["keeper_pid"] is None
    log = (run.folder / LOG_FILE).read_text()
    preempted_at = int(re.search(r"preempted by SIGTERM at step (\d+)", log).group(1))
    checkpoint = run.run_dir / "checkpoints" / f"checkpoint_{preempted_at}_steps"
    assert preempted_at > 125 and (checkpoint / "manifest.json").stat().st_mtime > signal_time

    rerun = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    attempts = (run.folder / LOG_FILE).read_text().split("=== attempt")[1:]
    assert len(attempts) == 2 and f"--resume {run.run_dir}" in attempts[1]
    state = read_json(run.folder / RUN_FILE)
    assert state["state"] == "done" and state["start_steps"] == preempted_at
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps == 300
    with np.load(run.run_dir / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [80, 160, 240])


def test_storage_auto_plans_for_the_run_share_of_the_gpu(monkeypatch):
    """Four runs of a sweep with --gpus-per-run 0.25 start together and each sees the whole 80 GB GPU free: each
    plans for its 20 GB share, so 32 GB of frames go to the host, 17 GB (plus the 2 GB margin) to the GPU."""
    gb = 10**9
    monkeypatch.setattr(buffers.th.cuda, "is_available", lambda: True)
    monkeypatch.setattr(buffers.th.cuda, "mem_get_info", lambda device: (80 * gb, 80 * gb))
    env = train_environment(threads=1, gpus=0.25)
    assert env[GPU_SHARE_ENV] == "0.25" and env.get("CUDA_VISIBLE_DEVICES") == os.environ.get("CUDA_VISIBLE_DEVICES")
    monkeypatch.setenv(GPU_SHARE_ENV, env[GPU_SHARE_ENV])
    cuda = th.device("cuda")
    assert buffers.auto_storage_device(cuda, 32 * gb) is None
    assert buffers.auto_storage_device(cuda, 17 * gb) == cuda
    assert buffers.auto_storage_device(cuda, 18 * gb + 1) is None  # 20 GB share - 2 GB margin
    # A whole GPU (or none) sets no share: the free memory decides, as outside a sweep.
    assert GPU_SHARE_ENV not in train_environment(threads=1, gpus=1.0)
    assert train_environment(threads=1, gpus=0)["CUDA_VISIBLE_DEVICES"] == ""
    monkeypatch.delenv(GPU_SHARE_ENV)
    assert buffers.auto_storage_device(cuda, 32 * gb) == cuda
    monkeypatch.setenv(GPU_SHARE_ENV, "1.5")
    with pytest.raises(ValueError, match=f"{GPU_SHARE_ENV}='1.5' must be the share of the GPU"):
        buffers.auto_storage_device(cuda, gb)


def test_a_preempted_run_shows_preempted_beside_its_attempts(tmp_path):
    """The files of a run that was preempted once and waits to start again: the table and the summary say so."""
    run = _tiny_run(tmp_path / "sweep")
    write_json(run.folder / RUN_FILE, {"state": "preempted", "attempts": 2, "preemptions": 1, "error": None})
    (status,) = [run_status(run.to_dict())]
    assert status.state == "preempted" and status.preemptions == 1 and status.attempts == 2
    table = status_table([status])
    row = next(line for line in table.splitlines() if line.startswith(run.key))
    assert row.split()[1:4] == ["preempted", "2", "(1"] and "FAILED" not in table
    assert "1 runs: 0 queued, 0 running, 0 done, 0 failed, 1 preempted; ETA" in table


def _tiny_run(storage: Path) -> RunSpec:
    (run,) = plan_runs(
        storage.resolve(), TASKS[:1], ["0"], ["vsimba"], 300, TINY[5:], TINY[1:4], [*EVAL, "--checkpoint-freq", "100"]
    )
    return run


@pytest.mark.timeout(600)
@pytest.mark.usefixtures("interruptible_children")
def test_an_interrupted_train_that_exits_0_is_retried_not_done(tmp_path, monkeypatch):
    """rl-zoo catches the KeyboardInterrupt of a SIGINT, saves the model and exits 0: the attempt is a failure
    (Ray retries it from the checkpoint), not the end of the run."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    run = _tiny_run(tmp_path / "sweep")
    with ThreadPoolExecutor(1) as pool:
        attempt = pool.submit(train_task, run.to_dict(), 1, 0.0)
        deadline = time.monotonic() + 600
        # In learn() after the checkpoint of step 125, while it trains: an interrupt inside torch.save (the
        # evaluations' best model at 80 and 160) makes torch's zip writer fail, train exit 1, and test nothing.
        while not _checkpoint_written(run, 125):
            assert not attempt.done() and time.monotonic() < deadline, attempt.result()
            time.sleep(0.05)
        pid = read_json(run.folder / RUN_FILE)["pid"]
        # Python drops a KeyboardInterrupt raised inside a weakref callback ("Exception ignored in ..."), and the train
        # goes on: interrupt it again until rl-zoo saves its model.
        while not attempt.done() and "Saving to" not in (run.folder / LOG_FILE).read_text():
            os.kill(pid, signal.SIGINT)
            until = time.monotonic() + 5
            while time.monotonic() < until and "Saving to" not in (run.folder / LOG_FILE).read_text():
                time.sleep(0.05)
        with pytest.raises(RunFailed, match=r"train exited with code 0 at \d+ of 300 agent steps"):
            attempt.result(timeout=120)
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps < 300
    assert not (run.folder / DONE_FILE).exists() and read_json(run.folder / RUN_FILE)["state"] == "queued"


def test_preemptions_before_any_new_checkpoint_count_as_stalled_and_stop_the_requeue(tmp_path, monkeypatch, capsys):
    """A train preempted in its set-up (before the preemption handlers exist) writes no checkpoint: each such
    attempt counts one more stalled preemption in the run's state, and the driver fails the run at
    --max-stalled-preemptions instead of submitting it for ever; a preemption with a new checkpoint resets it."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    run = _tiny_run(tmp_path / "sweep")
    with ThreadPoolExecutor(1) as pool:
        for stalled in (1, 2):
            attempt = pool.submit(train_task, run.to_dict(), 1, 0.0)
            deadline = time.monotonic() + 120
            while read_json(run.folder / RUN_FILE).get("attempts") != stalled:
                assert not attempt.done() and time.monotonic() < deadline, attempt.result()
                time.sleep(0.01)
            os.kill(read_json(run.folder / RUN_FILE)["pid"], signal.SIGTERM)  # during its imports
            result = attempt.result(timeout=120)
            assert result["preempted"] and result["stalled"] == stalled and result["resumed_from"] is None
    state = read_json(run.folder / RUN_FILE)
    assert state["state"] == "preempted" and state["preemptions"] == state["stalled"] == 2
    assert state["keeper_pid"] is None and "train exited with status -15" in (run.folder / LOG_FILE).read_text()

    class Ray:  # the driver's view of Ray: each task returns its outcome at once
        def __init__(self, outcomes: dict[str, dict]) -> None:
            self.outcomes = outcomes

        def wait(self, refs: list, num_returns: int, timeout: float) -> tuple[list, list]:
            return refs, []

        def get(self, ref: str) -> dict:
            return self.outcomes[ref]

    other = _tiny_run(tmp_path / "other")
    outcomes = {
        "stalled": {"preempted": True, "stalled": 3, "attempt": 3},
        "progressed": {"preempted": True, "stalled": 0, "attempt": 1},
    }
    pending = {"stalled": engine._Task(run, 3, 2), "progressed": engine._Task(other, 3, 0)}
    submitted = []
    stop = SimpleNamespace(received=None)
    engine._drive(Ray(outcomes), pending, [run, other], 1e9, lambda r, n: submitted.append((r.key, n)), stop, 3)
    assert submitted == [(other.key, 3)]
    state = read_json(run.folder / RUN_FILE)
    assert (
        state["state"] == "failed" and "preempted 3 times in a row without writing a new checkpoint" in state["error"]
    )
    assert "--max-stalled-preemptions (3)" in state["error"]

    # The count is kept across invocations: a job requeued after each preemption starts such a run no more (and
    # exits 1, failed, not 75, so it is not requeued again). No Ray starts for it.
    write_json(run.folder / RUN_FILE, {**read_json(run.folder / RUN_FILE), "state": "preempted", "stalled": 3})
    train_options = [*EVAL, "--checkpoint-freq", "100"]
    result = run_sweep(TASKS[:1], ["0"], ["vsimba"], tmp_path / "sweep", 300, TINY[5:], TINY[1:4], train_options)
    assert result.failed == [run.key] and not result.started
    assert "not started again" in read_json(run.folder / RUN_FILE)["error"]
    output = capsys.readouterr().out
    assert f"{run.key}: failed, preempted 3 times in a row" in output and "finished already" not in output


@pytest.mark.slow
def test_a_preempted_run_is_requeued_without_counting_a_failure(tmp_path, ray_tmpdir, capsys):
    """SIGTERM to a run's train after its first checkpoint, with --max-failures 0: the train writes a checkpoint
    and exits with status 75, the run shows "preempted", the driver submits it again, and it finishes from that
    checkpoint with each evaluation once."""
    storage = tmp_path / "sweep"
    command, run = _tiny_sweep(storage, "--max-failures", "0")
    sweep_process = subprocess.Popen(
        command, env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    _wait(lambda: _checkpoint_written(run, 125), sweep_process)
    first = read_json(run.folder / RUN_FILE)
    os.kill(first["pid"], signal.SIGTERM)
    _wait(lambda: read_json(run.folder / RUN_FILE).get("preemptions") == 1, sweep_process, timeout=120)
    output, _ = sweep_process.communicate(timeout=600)
    assert sweep_process.returncode == 0, output
    state = read_json(run.folder / RUN_FILE)
    assert state["state"] == "done" and state["attempts"] == 2 and state["preemptions"] == 1
    attempts = (run.folder / LOG_FILE).read_text().split("=== attempt")[1:]
    preempted_at = int(re.search(r"preempted by SIGTERM at step (\d+)", attempts[0]).group(1))
    assert preempted_at >= 125 and f"--resume {run.run_dir}" in attempts[1]
    assert state["start_steps"] == preempted_at, "the second attempt starts from the preemption's checkpoint"
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps == 300
    with np.load(run.run_dir / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [80, 160, 240])
    sweep(["--status", str(storage)])
    out = capsys.readouterr().out
    assert "2 (1 preempted)" in out and "1 runs: 0 queued, 0 running, 1 done, 0 failed" in out


@pytest.mark.slow
def test_a_lost_node_restarts_its_run_on_the_other_node_from_its_checkpoint(tmp_path, ray_tmpdir):
    """A Ray cluster of a head (no CPUs: no run lands there) and two one-CPU nodes on this machine. The node that
    runs the run is removed after the run's first checkpoint, with the run's keeper and train (a lost machine's
    processes die with it): Ray retries the task on the other node, which resumes from that checkpoint, and the sweep
    finishes with each evaluation once."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0}, enable_token_auth=False)
    try:
        nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
        cluster.wait_for_nodes()
        command, run = _tiny_sweep(tmp_path / "sweep", "--address", cluster.address, "--memory-per-run", "1G")
        sweep_process = subprocess.Popen(
            command, env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        _wait(lambda: _checkpoint_written(run, 125), sweep_process)
        first = read_json(run.folder / RUN_FILE)
        (lost,) = [node for node in nodes if node.node_id == first["node_id"]]
        cluster.remove_node(lost, allow_graceful=False)
        for pid in (first["keeper_pid"], first["pid"]):  # the processes a lost machine takes with it
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        _wait(lambda: not _alive(first["pid"]), sweep_process, timeout=60)
        output, _ = sweep_process.communicate(timeout=600)
    finally:
        cluster.shutdown()
    assert sweep_process.returncode == 0, output
    state = read_json(run.folder / RUN_FILE)
    assert state["state"] == "done" and state["attempts"] == 2 and state["start_steps"] == 125
    (other,) = [node for node in nodes if node is not lost]
    assert state["node_id"] == other.node_id != first["node_id"]
    attempts = (run.folder / LOG_FILE).read_text().split("=== attempt")[1:]
    assert len(attempts) == 2 and f"--resume {run.run_dir}" in attempts[1]
    assert VSimbaSAC.load(run.run_dir / "vsimba-dmc-cartpole-balance-v0.zip").num_timesteps == 300
    with np.load(run.run_dir / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [80, 160, 240])
