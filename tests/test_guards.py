"""sb3_vsimba.guards: the blindness check (against a brute-force computation; a blind choice found through
augmentation, a static colour patch, a Dict observation and a frame stack; no false alarm on the paper's tasks and
gymnasium's pixel MuJoCo envs; outside the gradient steps, periodic, again on a new env). The "auto" choice itself:
tests/test_input_normalization.py; the reward-scaling guards: tests/test_reward_scaling.py."""

from __future__ import annotations

import itertools
import math
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

from sb3_vsimba import VSimbaSAC
from sb3_vsimba import guards as guards_module
from sb3_vsimba.diagnostics import blind_pair_fraction
from sb3_vsimba.envs.registration import PAPER_TASKS

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = dict(critic_hidden_dim=32, critic_num_blocks=1, actor_hidden_dim=16, action_embed_dim=16)


def brute_force_blind_fraction(frames: np.ndarray, features: np.ndarray) -> tuple[float, int]:
    """The figure from its definition, pair by pair in float64."""
    x = frames.reshape(len(frames), -1).astype(np.float64) / 255.0
    f = features.reshape(len(features), -1).astype(np.float64)
    rms = math.sqrt(np.mean(f**2))
    blind = differ = 0
    for i, j in itertools.combinations(range(len(x)), 2):
        d = math.sqrt(np.mean((x[i] - x[j]) ** 2))
        if d > 1 / 255:
            differ += 1
            blind += math.sqrt(np.mean((f[i] - f[j]) ** 2)) / rms < 1e-3 * d
    return (blind / differ if differ else math.nan), differ


def test_blind_pair_fraction_matches_its_definition():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 3, 8, 8), dtype=np.uint8)
    frames[1] = frames[2] = frames[0]  # the same frame: not a pair that differs
    frames[2, 0, 0, 0] ^= 1  # one level at one pixel: below one gray level of RMS difference
    features = rng.normal(size=(6, 5))
    features[3] = features[4] + 1e-9  # different frames, the same features
    fraction, pairs = blind_pair_fraction(th.as_tensor(frames), th.as_tensor(features))
    want, want_pairs = brute_force_blind_fraction(frames, features)
    assert int(pairs) == want_pairs == 15 - 3 and float(fraction) == pytest.approx(want) == 1 / 12
    assert math.isnan(float(blind_pair_fraction(th.as_tensor(frames[:2]), th.as_tensor(features[:2]))[0]))
    with pytest.raises(ValueError, match="at least 2"):
        blind_pair_fraction(th.as_tensor(frames[:1]), th.as_tensor(features[:1]))


class GraySquare(gym.Env):
    """A light gray square that moves a little each step on a darker gray floor, 32x32 frames; optionally a static
    red patch in a corner (colour that a per-pixel LayerNorm sees, and that the random shift moves) and, for Dict
    observations, an 11-d state beside the image."""

    metadata = {"render_modes": []}

    def __init__(self, channels: int = 3, patch: bool = False, dict_obs: bool = False):
        image = spaces.Box(0, 255, (channels, 32, 32), np.uint8)
        self.observation_space = (
            spaces.Dict({"pixels": image, "state": spaces.Box(-1, 1, (11,), np.float32)}) if dict_obs else image
        )
        self.image_space, self.patch, self.dict_obs = image, patch, dict_obs
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.position = np.zeros(2)

    def _obs(self):
        frame = np.full(self.image_space.shape, 60, np.uint8)
        row, col = np.round(self.position).astype(int)
        frame[:, row : row + 6, col : col + 6] = 200
        if self.patch:
            frame[:, 26:, 26:] = np.array([230, 20, 20], np.uint8)[:, None, None]
        if not self.dict_obs:
            return frame
        return {"pixels": frame, "state": self.np_random.uniform(-1, 1, 11).astype(np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(0, 20, 2)
        return self._obs(), {}

    def step(self, action):
        self.position = np.clip(self.position + 2.0 * np.asarray(action), 0, 20)
        return self._obs(), 0.0, False, False, {}


CASES = {
    "static colour patch": lambda: DummyVecEnv([lambda: GraySquare(3, patch=True)]),
    "dict observation": lambda: DummyVecEnv([lambda: GraySquare(3, patch=True, dict_obs=True)]),
    "single-channel frame stack": lambda: VecFrameStack(DummyVecEnv([lambda: GraySquare(1)]), 3, "first"),
}


def learn_and_catch(model: VSimbaSAC, steps: int, **kwargs) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(steps, **kwargs)
    return [str(w.message) for w in caught if "VSimbaSAC" in str(w.message)]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("mode", ["channel", "shift", "frame", "shift-l2"])
def test_a_blind_choice_warns_through_augmentation_patches_dicts_and_stacks(case, mode):
    """The per-pixel LayerNorms ("channel", "shift") cannot see the gray square, the brightness-keeping ones can.
    The training batches are randomly shifted (image_pad=4), which makes the static red patch differ between them,
    the Dict's state is concatenated to the image features, and a frame stack shows the square's motion: none of it
    hides the blindness, since the check reads un-augmented frames, per image encoder, and still frames."""
    env = CASES[case]()
    policy = "MultiInputPolicy" if case == "dict observation" else "CnnPolicy"
    model = VSimbaSAC(
        policy,
        env,
        buffer_size=200,
        batch_size=8,
        learning_starts=20,
        n_steps=1,
        seed=0,
        policy_kwargs=dict(SMALL, input_normalization=mode),
    )
    assert model.image_pad == 4
    messages = learn_and_catch(model, 22)
    key = "train/blind_pairs/pixels" if case == "dict observation" else "train/blind_pairs"
    figure = model.logger.name_to_value[key]
    if mode in ("frame", "shift-l2"):
        assert figure == 0.0 and not messages
        return
    assert figure == 1.0
    (message,) = messages
    encoder = "image key 'pixels''s encoder" if case == "dict observation" else "the image encoder"
    assert f"VSimbaSAC: {encoder} gives the same features to 100% of the pairs of frames that differ" in message
    assert f"input normalisation {mode!r}, a per-pixel LayerNorm" in message
    fix = "{'pixels': 'frame'}" if case == "dict observation" else "'frame'"
    assert f"policy_kwargs=dict(input_normalization={fix})" in message
    assert ("still frames" in message) == (case == "single-channel frame stack")


class TwoCameras(GraySquare):
    """The square seen by two cameras, as two image keys: ``"gray"`` (a light gray square on a darker gray floor) and
    ``"colour"`` (the same square in red)."""

    def __init__(self):
        super().__init__(3)
        self.observation_space = spaces.Dict({"colour": self.image_space, "gray": self.image_space})

    def _obs(self):
        gray = super()._obs()
        colour = gray.copy()
        colour[:, gray[0] == 200] = np.array([230, 20, 20], np.uint8)[:, None]
        return {"colour": colour, "gray": gray}


def test_the_fix_for_one_blind_key_of_several_is_a_dict_the_policy_accepts():
    """Two image keys, one of them blind under the named "channel": the warning's fix names every image key (a dict
    must, per_key_input_normalization), the blind one with "frame" and the other with its own mode. Passed as it
    stands, it is accepted and the check stays silent."""
    import ast
    import re

    def model(input_normalization):
        return VSimbaSAC(
            "MultiInputPolicy",
            DummyVecEnv([TwoCameras]),
            buffer_size=200,
            batch_size=8,
            learning_starts=20,
            n_steps=1,
            seed=0,
            policy_kwargs=dict(SMALL, input_normalization=input_normalization),
        )

    blind = model("channel")
    (message,) = learn_and_catch(blind, 22)
    assert "image key 'gray''s encoder gives the same features to 100%" in message
    assert blind.logger.name_to_value["train/blind_pairs/colour"] == 0.0
    fix = ast.literal_eval(re.search(r"input_normalization=(\{[^}]*\})\)", message).group(1))
    assert fix == {"colour": "channel", "gray": "frame"}
    fixed = model(fix)
    assert {key: e.input_normalization for key, e in fixed.policy.encoder.encoders.items()} == fix
    assert not learn_and_catch(fixed, 22)
    assert fixed.logger.name_to_value["train/blind_pairs/gray"] == 0.0


def patch_model(buffer_size: int = 200) -> VSimbaSAC:
    """A small model on the static-colour-patch env, updating from step 20."""
    return VSimbaSAC(
        "CnnPolicy",
        CASES["static colour patch"](),
        buffer_size=buffer_size,
        batch_size=8,
        learning_starts=20,
        seed=0,
        policy_kwargs=SMALL,
    )


def test_the_check_runs_outside_the_gradient_steps_before_the_first_update_and_periodically(monkeypatch):
    """It runs at the start of a train() call, never inside the gradient steps (which make no host synchronisation
    of their own), before update 1 and then every BLINDNESS_CHECK_INTERVAL updates; set_env checks again."""
    monkeypatch.setattr(guards_module, "BLINDNESS_CHECK_INTERVAL", 5)
    model = patch_model()
    in_steps, checked = [], []
    steps = model._train_steps

    def train_steps(*args):
        in_steps.append(True)
        try:
            return steps(*args)
        finally:
            in_steps.pop()

    run = model.guards.blindness.run
    monkeypatch.setattr(model, "_train_steps", train_steps)
    monkeypatch.setattr(
        model.guards.blindness, "run", lambda *a: (checked.append((model._n_updates, bool(in_steps))), run(*a))[1]
    )
    model.learn(32)
    assert checked == [(0, False), (5, False), (10, False)]
    model.set_env(CASES["static colour patch"]())
    model.learn(3, reset_num_timesteps=False)
    assert checked[-1] == (12, False)


def test_a_resumed_model_keeps_its_schedule_and_a_moved_one_checks_again(tmp_path, monkeypatch):
    """The schedule is saved with the model: loaded onto its own kind of env (a checkpoint's resume) it continues,
    so the resumed run logs what the uninterrupted one logs, but it still looks at the frames before its first update
    after the load (unlogged); loaded onto another env it checks before its first update there on the one transition
    its new replay buffer holds (its observation and next observation), logged, and again on the full probe once the
    buffer holds BLINDNESS_MIN_TRANSITIONS (16) transitions, which starts the new schedule."""

    class OtherSquare(GraySquare):
        pass

    model = patch_model()
    model.learn(22)
    model.save(tmp_path / "model")
    checked = []
    for env, want, logged, next_check in (
        (DummyVecEnv([lambda: GraySquare(3, patch=True)]), [(2, False, False)], False, 10_000),
        (DummyVecEnv([lambda: OtherSquare(3, patch=True)]), [(2, True, False), (2 + 15, True, True)], True, 10_017),
    ):
        checked.clear()
        loaded = VSimbaSAC.load(tmp_path / "model", env=env)
        assert loaded._blindness_next_update == 10_000 and loaded._n_updates == 2
        run = loaded.guards.blindness.run
        monkeypatch.setattr(
            loaded.guards.blindness,
            "run",
            lambda obs, scheduled, full, m=loaded, r=run: (
                checked.append((m._n_updates, scheduled, full)),
                r(obs, scheduled, full),
            )[1],
        )
        loaded.learn(20, reset_num_timesteps=False)
        assert checked == want
        assert ("train/blind_pairs" in loaded.logger.name_to_value) is logged
        assert loaded._blindness_next_update == next_check


def test_a_model_moved_to_an_env_where_it_is_blind_warns_before_its_next_update(tmp_path):
    """A named "channel" trained where it sees (a red square), loaded onto gray squares with training continued
    (reset_num_timesteps=False: it trains after its first step there, on a replay buffer of one transition): the
    check judges that transition's two frames and warns before the loaded model's next update, not once the buffer
    holds BLINDNESS_MIN_TRANSITIONS."""

    class RedSquare(GraySquare):
        def _obs(self):
            frame = super()._obs()
            frame[:, frame[0] == 200] = np.array([230, 20, 20], np.uint8)[:, None]
            return frame

    model = VSimbaSAC(
        "CnnPolicy",
        DummyVecEnv([RedSquare]),
        buffer_size=200,
        batch_size=8,
        learning_starts=20,
        seed=0,
        policy_kwargs=dict(SMALL, input_normalization="channel"),
    )
    assert not learn_and_catch(model, 22)
    model.save(tmp_path / "model")
    loaded = VSimbaSAC.load(tmp_path / "model", env=DummyVecEnv([lambda: GraySquare(3)]))
    (message,) = learn_and_catch(loaded, 1, reset_num_timesteps=False)
    assert loaded.replay_buffer.size() == 1 and loaded._n_updates == 2 + 1
    assert "gives the same features to 100% of the pairs of frames that differ" in message
    assert "at env step 23, before update 3)" in message
    assert loaded.logger.name_to_value["train/blind_pairs"] == 1.0


def test_the_env_signature_names_the_gym_wrappers_in_and_out_of_process():
    """The chain of wrapper classes, the same for envs in this process (DummyVecEnv) and in SubprocVecEnv workers
    (read once, at set-up, from each env's str()). A wrapper changes the signature, the same pipeline built again does
    not."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sb3_vsimba.guards import env_signature

    def pendulum():
        return gym.make("Pendulum-v1")

    def wrapped():
        return gym.wrappers.ClipAction(gym.make("Pendulum-v1"))

    class Local(gym.Wrapper):  # a class whose __qualname__ is not its __name__
        pass

    def wrapped_locally():
        return Local(gym.make("Pendulum-v1"))

    local = [env_signature(DummyVecEnv([make])) for make in (pendulum, wrapped, wrapped, wrapped_locally)]
    # TimeLimit's class may be rl-zoo's patched one (rl_zoo3.gym_patches, once rl-zoo is imported).
    assert local[0] != local[1] == local[2] and re.match(r"Pendulum-v1:ClipAction<\w*TimeLimit<", local[1])
    assert local[3].startswith("Pendulum-v1:Local<")
    remote = []
    for make in (pendulum, wrapped, wrapped_locally):
        venv = SubprocVecEnv([make], start_method="fork")
        remote.append(env_signature(venv))
        venv.close()
    assert remote == [local[0], local[1], local[3]]


def test_a_subprocess_env_whose_spec_cannot_be_pickled_trains():
    """gymnasium records a wrapper's arguments in the env's spec, a lambda included: such a spec cannot cross a
    SubprocVecEnv's pipe, and a get_attr("spec") ends the worker. The guards read the envs without it."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    def doubled():
        return gym.wrappers.TransformReward(gym.make("Pendulum-v1"), lambda reward: 2 * reward)

    venv = SubprocVecEnv([doubled], start_method="fork")
    model = VSimbaSAC("MlpPolicy", venv, buffer_size=100, learning_starts=10, batch_size=8, seed=0)
    model.learn(12)
    assert model._n_updates == 2 and all(process.is_alive() for process in venv.processes)
    venv.close()


@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_a_frame_stacks_buffer_follows_handle_timeout_termination_and_the_scaler_its_horizon(optimize_memory_usage):
    """docs/guide/reward_scaling.md's table: FrameStackReplayBuffer honours handle_timeout_termination=False (the TD
    target stops at time limits, so the algorithm's return restarts there); only with optimize_memory_usage=True is
    it dropped, with a warning (time limits bootstrap, and the return carries through them off the paper's envs)."""
    from sb3_vsimba.buffers import FrameStackReplayBuffer

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = VSimbaSAC(
            "CnnPolicy",
            VecFrameStack(DummyVecEnv([lambda: GraySquare(1)]), 3, "first"),
            buffer_size=100,
            optimize_memory_usage=optimize_memory_usage,
            replay_buffer_kwargs=dict(handle_timeout_termination=False),
            policy_kwargs=SMALL,
        )
    dropped = [
        w for w in caught if "handle_timeout_termination=False" in str(w.message) and "dropped" in str(w.message)
    ]
    assert isinstance(model.replay_buffer, FrameStackReplayBuffer) and len(dropped) == optimize_memory_usage
    assert model.replay_buffer.handle_timeout_termination is optimize_memory_usage
    assert model.reward_scaler.restart_on_truncation is not optimize_memory_usage


def test_observations_that_never_change_are_named():
    class Constant(GraySquare):
        def step(self, action):
            return self._obs(), 0.0, False, False, {}

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.position = np.zeros(2)
            return self._obs(), {}

    model = VSimbaSAC(
        "CnnPolicy",
        DummyVecEnv([Constant]),
        buffer_size=100,
        batch_size=8,
        learning_starts=20,
        seed=0,
        policy_kwargs=SMALL,
    )
    (message,) = learn_and_catch(model, 22)
    assert "are all the same frame: the observations do not change with the state" in message


def test_features_collapsed_after_the_input_normalisation_are_told_apart_from_a_blind_normalisation():
    """An encoder whose last LayerNorm has a zero scale gives every frame the same features although its input
    normalisation sees them: the warning points past the normalisation."""
    model = patch_model(buffer_size=100)
    with th.no_grad():
        model.policy.encoder.blocks[-1].out_norm.norm.weight.zero_()
    (message,) = learn_and_catch(model, 21)
    assert "Its input normalisation tells them apart, so the layers after it map them together" in message


def paper_task_check(task: str) -> VSimbaSAC:
    """The paper's pipeline with its defaults, up to the first update (where the check runs)."""
    from sb3_vsimba import make_vsimba_env

    venv, gamma = make_vsimba_env(task, seed=0)
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, buffer_size=100, batch_size=4, learning_starts=32, seed=0)
    assert model.policy_kwargs["input_normalization"] == "channel"
    return model


def gym_pixel_check(env_id: str) -> VSimbaSAC:
    """A gymnasium MuJoCo env rendered to 84x84 RGB, three frames stacked (as benchmarks/pixel_envs_learning.py)."""
    from sb3_vsimba import VecPixelObservation

    venv = make_vec_env(env_id, n_envs=1, seed=0, env_kwargs={"render_mode": "rgb_array", "width": 84, "height": 84})
    venv = VecFrameStack(VecPixelObservation(venv, 84, 84), 3, channels_order="first")
    model = VSimbaSAC("CnnPolicy", venv, buffer_size=100, batch_size=4, learning_starts=32, seed=0)
    assert model.policy_kwargs["input_normalization"] == "frame"
    return model


def assert_no_false_alarm(model: VSimbaSAC) -> None:
    messages = learn_and_catch(model, 33)
    model.env.close()
    assert model._n_updates == 1 and not messages
    assert model.logger.name_to_value["train/blind_pairs"] == 0.0


#: Gymnasium's own MuJoCo tasks, rendered to pixels.
GYM_PIXEL_ENVS = sorted(
    env_id for env_id, spec in gym.registry.items() if env_id.endswith("-v5") and "envs.mujoco" in str(spec.entry_point)
)
ALL_PAPER_TASKS = [task for tasks in PAPER_TASKS.values() for task in tasks]
#: One task of each suite, in the default suite (with InvertedPendulum and Pusher, whose frames are near-gray).
REPRESENTATIVE = ["vsimba/dmc-walker-run-v0", "vsimba/metaworld-assembly-v0", "vsimba/adroit-door-sparse-v0"]


def test_the_false_alarm_tests_cover_the_envs_the_docs_name():
    assert len(ALL_PAPER_TASKS) == 29 and len(GYM_PIXEL_ENVS) == 11, GYM_PIXEL_ENVS


@pytest.mark.parametrize("task", REPRESENTATIVE)
def test_no_false_alarm_on_representative_paper_tasks(task):
    assert_no_false_alarm(paper_task_check(task))


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "Pusher-v5"])
def test_no_false_alarm_on_gymnasium_pixel_envs(env_id):
    assert_no_false_alarm(gym_pixel_check(env_id))


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_PAPER_TASKS)
def test_no_false_alarm_on_any_paper_task(task):
    assert len(ALL_PAPER_TASKS) == 29
    assert_no_false_alarm(paper_task_check(task))


@pytest.mark.slow
@pytest.mark.parametrize("env_id", GYM_PIXEL_ENVS)
def test_no_false_alarm_on_any_gymnasium_pixel_mujoco_env(env_id):
    assert_no_false_alarm(gym_pixel_check(env_id))
