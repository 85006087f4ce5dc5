"""The `sb3-vsimba` command on real rendered DMC tasks: wrapper order, train / enjoy / plot end to end, Optuna.

Runs use action repeat 8 (episodes of 125 agent steps) and small buffers and batches so that they take seconds.
"""

import math
import os
import subprocess
import sys

import numpy as np
import optuna
import pytest
import rl_zoo3.train
import torch as th
import yaml
from rl_zoo3.exp_manager import ExperimentManager
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecNormalize
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.cli import enjoy, main, plot
from sb3_vsimba.env_util import make_vsimba_env
from sb3_vsimba.hyperparams_opt import PAPER_PARAMS, convert_vsimba_sac_params
from sb3_vsimba.train import ZOO_HYPERPARAMS, VSimbaExperimentManager, train
from sb3_vsimba.vec_env import VecPaddedFrameStack, VecReturnScaling

ENV_ID = "vsimba/dmc-cartpole-balance-v0"
RUN_NAME = "vsimba-dmc-cartpole-balance-v0"
REPEAT = 8
EPISODE = 1000 // REPEAT  # agent steps per episode
GAMMA = 1 - 5 / EPISODE  # the heuristic discount for 125 agent steps


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class _Stop(Exception):
    pass


def build(monkeypatch, argv: list[str]) -> tuple[VSimbaExperimentManager, VSimbaSAC]:
    """Run `train` up to the model rl-zoo would train, without training it."""
    built: dict = {}

    def capture(self, model):
        built.update(manager=self, model=model)

    monkeypatch.setattr(VSimbaExperimentManager, "learn", capture)
    monkeypatch.setattr(VSimbaExperimentManager, "save_trained_model", lambda self, model: None)
    train(argv)
    return built["manager"], built["model"]


class Recorder(BaseCallback):
    """What each step collected: the raw reward, the done flag and the observation before the step, both as
    stored (original) and as fed to the policy."""

    def __init__(self) -> None:
        super().__init__()
        self.raw_rewards, self.dones, self.stored_obs, self.policy_obs = [], [], [], []

    def _on_step(self) -> bool:
        self.raw_rewards.append(float(self.model.get_vec_normalize_env().get_original_reward()[0]))
        self.dones.append(bool(self.locals["dones"][0]))
        self.stored_obs.append(self.model._last_original_obs[0].copy())
        self.policy_obs.append(self.model._last_obs[0].copy())
        return True


def recipe_reward_scale(raw_rewards, dones, gamma: float) -> float:
    """The reward scale of docs/recipe.md, Reward scaling, written from its formula:
    ``G <- gamma (1 - done_prev) G + r``, then ``max(sqrt(var_G + 1e-8), max|G| / 5)`` (the running variance's
    1e-4 prior count is negligible here)."""
    returns, g = [], 0.0
    for reward, done in zip(raw_rewards, dones, strict=True):
        g = gamma * g + reward
        returns.append(g)
        if done:
            g = 0.0
    returns = np.asarray(returns)
    return max(math.sqrt(returns.var() + 1e-8), np.abs(returns).max() / 5)


FRAME_BUFFER = [
    "replay_buffer_class:'sb3_vsimba.buffers.FrameStackReplayBuffer'",
    "replay_buffer_kwargs:dict(n_stack=3,n_steps=3)",
]


@pytest.mark.parametrize("buffer", ["vsimba-default", "named-in-hyperparams"])
def test_reward_scaling_and_stored_frames_under_the_cli(monkeypatch, tmp_path, buffer):
    steps = EPISODE + 15  # crosses one episode end (a truncation)
    hyperparams = [
        "buffer_size:500",
        "learning_starts:100000",
        *(FRAME_BUFFER if buffer == "named-in-hyperparams" else []),
    ]
    argv = ["--env", ENV_ID, "-f", str(tmp_path), "--seed", "0", "--eval-freq", "-1", "-n", str(steps)]
    _, model = build(monkeypatch, [*argv, "--env-kwargs", f"action_repeat:{REPEAT}", "--hyperparams", *hyperparams])

    # make_vsimba_env's order: the scaler outermost, above the frame stack (rl-zoo would put it below).
    scaling = model.get_env()
    assert type(scaling) is VecReturnScaling and isinstance(scaling.venv, VecPaddedFrameStack)
    assert model.get_vec_normalize_env() is scaling
    assert model.gamma == scaling.gamma == pytest.approx(GAMMA)
    # VSimbaSAC's default for frame stacks, or named in the YAML / --hyperparams (a dotted path).
    buffer_ = model.replay_buffer
    assert isinstance(buffer_, FrameStackReplayBuffer) and buffer_.n_stack == 3
    assert buffer_.gamma == pytest.approx(GAMMA) and buffer_.n_steps == 3

    recorder = Recorder()
    model.learn(steps, callback=recorder)
    stored = np.stack(recorder.stored_obs)
    assert stored.dtype == np.uint8 and stored.shape == (steps, 9, 84, 84)
    np.testing.assert_array_equal(np.stack(recorder.policy_obs), stored)  # the policy sees untouched uint8 too
    # They are stacks of 3 frames: each shifts the previous one by a frame within an episode, and the
    # first observation of an episode repeats its reset frame (DMC's padding).
    first_steps = [0, EPISODE]
    for t in range(steps - 1):
        if t + 1 not in first_steps:
            np.testing.assert_array_equal(stored[t + 1, :6], stored[t, 3:])
    for t in first_steps:
        np.testing.assert_array_equal(stored[t, :3], stored[t, 3:6])
        np.testing.assert_array_equal(stored[t, :3], stored[t, 6:])
    assert recorder.dones == [t == EPISODE - 1 for t in range(steps)]

    # The buffer holds those stacks and the raw rewards.
    slots = np.arange(steps)
    np.testing.assert_array_equal(np.asarray(buffer_.observations[slots, np.zeros_like(slots)]), stored)
    raw = np.asarray(recorder.raw_rewards, dtype=np.float32)
    np.testing.assert_array_equal(buffer_.rewards[:steps, 0], raw)
    assert raw.min() > 0  # cartpole-balance pays every step: the scale is far from 1

    # At sampling time (VSimbaSAC.train samples with env=model._vec_normalize_env) the rewards are divided by
    # the current scale (docs/recipe.md, Reward scaling), inside 3-step returns cut at the episode end.
    scale = recipe_reward_scale(raw, recorder.dones, GAMMA)
    assert scaling.reward_scale == pytest.approx(scale, rel=1e-4)
    indices = np.arange(steps - 3)
    batch = buffer_._get_samples(indices, env=model._vec_normalize_env)
    expected_returns, expected_discounts = [], []
    for i in indices:
        used = 1 if i == EPISODE - 1 else 2 if i == EPISODE - 2 else 3
        expected_returns.append(sum(GAMMA**k * raw[i + k] for k in range(used)) / scale)
        expected_discounts.append(GAMMA**used)
    np.testing.assert_allclose(batch.rewards.numpy()[:, 0], expected_returns, rtol=1e-4)
    np.testing.assert_allclose(batch.discounts.numpy()[:, 0], expected_discounts, rtol=1e-5)
    assert batch.observations.dtype == th.uint8
    np.testing.assert_array_equal(batch.observations.numpy(), stored[indices])


@pytest.mark.parametrize(("setting", "env_scaler"), [(None, True), ("False", False)])
def test_table_1_g_turns_off_both_scalers(monkeypatch, tmp_path, setting, env_scaler):
    """The paper's runs scale once, in the env; `reward_scaling:False` (Table 1 (g)) must not leave VSimbaSAC's own
    default scaling on either."""
    argv = ["--env", ENV_ID, "-f", str(tmp_path), "--eval-freq", "-1", "-n", "10", "--hyperparams", "buffer_size:100"]
    argv += [f"reward_scaling:{setting}"] if setting is not None else []
    _, model = build(monkeypatch, argv)
    assert isinstance(model.get_vec_normalize_env(), VecReturnScaling) is env_scaler
    assert model.reward_scaler is None  # one scale at most: the env's
    assert model.reward_scaling == ("auto" if setting is None else False)


def test_env_kwargs_from_the_hyperparams_reach_the_eval_env(monkeypatch, tmp_path):
    from sb3_vsimba.callbacks import VSimbaEvalCallback, detect_action_repeat

    argv = ["--env", ENV_ID, "-f", str(tmp_path), "--eval-freq", "100", "-n", "10", "--eval-episodes", "1"]
    hyperparams = ["--hyperparams", "buffer_size:100", f"env_kwargs:dict(action_repeat={REPEAT},shadows=False)"]
    manager, model = build(monkeypatch, [*argv, *hyperparams])
    (evaluation,) = [c for c in manager.callbacks if isinstance(c, VSimbaEvalCallback)]
    for venv in (model.get_env(), evaluation.eval_env):
        assert detect_action_repeat(venv) == REPEAT
        assert venv.unwrapped.envs[0].unwrapped._env.physics.model.vis.quality.shadowsize == 0
    evaluation.eval_env.close()


def test_rl_zoo_own_order_would_store_single_frames(monkeypatch, tmp_path):
    # Why the V-Simba manager builds the env itself: rl-zoo's `normalize` + `frame_stack` puts VecNormalize below
    # VecFrameStack, and SB3 stores the VecNormalize's original observation, a single frame.
    config = tmp_path / "zoo.yml"
    entry = dict(policy="CnnPolicy", n_timesteps=10, frame_stack=3, buffer_size=10)
    entry["normalize"] = "dict(norm_obs=False, norm_reward=True)"
    config.write_text(yaml.safe_dump({ENV_ID: entry}))
    built: dict = {}
    monkeypatch.setattr(ExperimentManager, "learn", lambda self, model: built.update(model=model))
    monkeypatch.setattr(ExperimentManager, "save_trained_model", lambda self, model: None)
    monkeypatch.setattr(rl_zoo3.train, "ExperimentManager", ExperimentManager)
    argv = ["zoo", "--algo", "sac", "--env", ENV_ID, "-conf", str(config), "-f", str(tmp_path), "--eval-freq", "-1"]
    monkeypatch.setattr(sys, "argv", argv)
    rl_zoo3.train.train()
    model = built["model"]
    model.get_env().reset()
    assert type(model.get_vec_normalize_env()) is VecNormalize
    assert model.observation_space.shape == (9, 84, 84)
    assert model.get_vec_normalize_env().get_original_obs().shape == (1, 3, 84, 84)


def test_train_defaults_and_config(monkeypatch):
    seen: list[tuple] = []

    def stop(self):
        seen.append((self.algo, self.n_eval_episodes, self.config))
        raise _Stop

    monkeypatch.setattr(VSimbaExperimentManager, "setup_experiment", stop)
    for argv in (
        ["--env", ENV_ID],
        ["--env", ENV_ID, "--algo", "sac", "--eval-episodes", "3"],
        ["--env", "Pendulum-v1", "--algo", "sac"],
    ):
        with pytest.raises(_Stop):
            train(argv)
    rl_zoo_sac = os.path.join(os.path.dirname(rl_zoo3.__file__), "hyperparams", "sac.yml")
    assert seen == [
        ("vsimba_sac", 10, str(ZOO_HYPERPARAMS / "vsimba_sac.yml")),
        ("sac", 3, str(ZOO_HYPERPARAMS / "sac.yml")),
        ("sac", 10, rl_zoo_sac),  # not a V-Simba task: rl-zoo's own hyperparameters
    ]


def test_cli_errors(tmp_path):
    with pytest.raises(SystemExit):
        main(["fly"])
    with pytest.raises(FileNotFoundError, match="train first"):
        enjoy(["--env", ENV_ID, "-f", str(tmp_path), "--exp-id", "3"])


@pytest.mark.timeout(240)
def test_optuna_two_workers_share_one_study(monkeypatch, tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study_args = ["--storage", storage, "--study-name", "cartpole", "-f", str(tmp_path)]
    # Action repeat 20: episodes of 50 agent steps; each trial trains 30 steps with one gradient update.
    env_args = ["--env", ENV_ID, "--env-kwargs", "action_repeat:20"]
    tuning = ["-optimize", "--n-trials", "1", "--sampler", "random", "--pruner", "none", "--no-optim-plots"]
    budget = ["-n", "30", "--n-evaluations", "1", "--eval-episodes", "1", "--hyperparams", "learning_starts:29"]
    for seed in (0, 1):  # two workers, one after the other, on the same storage and study name
        train([*env_args, *study_args, *tuning, *budget, "buffer_size:100", "--seed", str(seed)])
    study = optuna.load_study(study_name="cartpole", storage=storage)
    assert [trial.state for trial in study.trials] == [optuna.trial.TrialState.COMPLETE] * 2
    assert study.trials[0].params != study.trials[1].params
    for trial in study.trials:
        assert set(trial.params) == set(PAPER_PARAMS)
        assert 0 < trial.value <= 1000  # cartpole-balance pays at most 1 per env step

    # rl-zoo's --trial-id path trains with a stored trial's hyperparameters, rebuilt by the V-Simba converter.
    _, model = build(monkeypatch, [*env_args, *study_args, "--trial-id", "1", "--hyperparams", "buffer_size:10"])
    expected = convert_vsimba_sac_params(study.trials[1].params)
    assert model.lr_schedule(1.0) == expected["learning_rate"] and model.batch_size == expected["batch_size"]
    assert model.tau == expected["tau"] and model.n_steps == expected["n_steps"]
    assert model.ent_coef == expected["ent_coef"]
    # SAC adds use_sde, VSimbaSAC its input normalisation for the paper's envs (docs/recipe.md, Encoder).
    assert model.policy_kwargs == {**expected["policy_kwargs"], "use_sde": False, "input_normalization": "channel"}


@pytest.mark.timeout(600)
def test_train_enjoy_plot_end_to_end(tmp_path):
    logs, tb = tmp_path / "logs", tmp_path / "tb"
    command = [sys.executable, "-m", "sb3_vsimba.cli", "train", "--env", ENV_ID, "-n", "1000", "--seed", "0"]
    command += ["-f", str(logs), "-tb", str(tb), "--eval-freq", "500", "--eval-episodes", "1", "--save-freq", "500"]
    command += ["--num-threads", "1", "-P", "--env-kwargs", f"action_repeat:{REPEAT}"]
    command += ["--hyperparams", "buffer_size:2000", "learning_starts:800", "batch_size:16"]
    subprocess.run(command, check=True, env={**os.environ, "MUJOCO_GL": "egl"}, timeout=600)

    run = logs / "vsimba_sac" / f"{RUN_NAME}_1"
    model = VSimbaSAC.load(run / f"{RUN_NAME}.zip")
    assert model.num_timesteps == 1000 and model._n_updates == 200
    for name in ("best_model.zip", "rl_model_500_steps.zip", "rl_model_1000_steps.zip", "evaluations.csv"):
        assert (run / name).is_file(), name
    monitor = np.genfromtxt(run / "0.monitor.csv", delimiter=",", skip_header=2)
    np.testing.assert_array_equal(monitor[:, 1], [EPISODE] * 8)  # 1000 agent steps = 8 episodes of 125
    assert (monitor[:, 0] > 0).all()
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [500, 1000])
        np.testing.assert_array_equal(data["env_steps"], [500 * REPEAT, 1000 * REPEAT])
        assert data["results"].shape == (2, 1) and "successes" not in data
    params = run / RUN_NAME
    with open(params / "config.yml") as file:
        assert dict(yaml.load(file, Loader=yaml.UnsafeLoader))["gamma"] == pytest.approx(GAMMA)
    scaling = VecReturnScaling.load(str(params / "vecnormalize.pkl"), make_vsimba_env(ENV_ID, reward_scaling=False)[0])
    assert type(scaling) is VecReturnScaling and scaling.gamma == pytest.approx(GAMMA)
    assert scaling.ret_rms.count == pytest.approx(1000 + 1e-4)
    events = EventAccumulator(str(next((tb / RUN_NAME).glob("VSimbaSAC_1")))).Reload()
    assert {"eval/mean_reward", "eval/env_steps", "train/critic_loss", "rollout/ep_rew_mean"} <= set(
        events.Tags()["scalars"]
    )
    assert [event.value for event in events.Scalars("eval/env_steps")] == [4000, 8000]

    result = enjoy(["--env", ENV_ID, "-f", str(logs), "-n", "1", "--video-folder", str(tmp_path / "video")])
    assert result.lengths == [EPISODE] and os.path.getsize(result.video) > 1000
    # The same env built independently (seed 1000, the enjoy default) gives the same deterministic return.
    venv, _ = make_vsimba_env(ENV_ID, seed=1000, reward_scaling=False, env_kwargs={"action_repeat": REPEAT})
    returns, _ = evaluate_policy(model, venv, n_eval_episodes=1, deterministic=True, return_episode_rewards=True)
    assert result.returns == pytest.approx(returns)

    written = plot([str(logs), "--out", str(tmp_path / "figures"), "--reps", "200", "--no-progress"])
    assert {path.name for path in written} == {"tasks_other.png", "scores.md", "curves.csv"}
    assert "| cartpole-balance |" in (tmp_path / "figures" / "scores.md").read_text()
