"""The pixel tasks on real rendered frames, checked against the simulators driven directly."""

import ctypes.util
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from sb3_vsimba.envs import PAPER_TASKS, SUITES, RenderingUnavailableError, configure_mujoco_gl
from sb3_vsimba.envs.adroit import make_adroit_env
from sb3_vsimba.envs.dmc import make_dmc_env
from sb3_vsimba.envs.metaworld import CORNER2_POSITION, make_metaworld_env
from sb3_vsimba.envs.registration import DMC_TASKS, ENV_IDS, METAWORLD_TASKS
from sb3_vsimba.envs.rendering import DEBIAN_PACKAGES

SIMULATORS = ("mujoco", "dm_control", "metaworld", "gymnasium_robotics", "shimmy")


def run_python(code: str, **env_changes: str | None) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter with environment variables set (or removed when ``None``)."""
    env = dict(os.environ)
    for name, value in env_changes.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def to_chw(frame: np.ndarray) -> np.ndarray:
    return frame.transpose(2, 0, 1)


# --- registration -------------------------------------------------------------------------------------------


def test_importing_registers_every_id_without_importing_a_simulator():
    result = run_python(
        "import sys, gymnasium as gym\n"
        "import sb3_vsimba.envs as envs\n"
        f"print([m for m in {SIMULATORS!r} if m in sys.modules])\n"
        "print([i for i in envs.ENV_IDS if i not in gym.registry])\n",
        MUJOCO_GL="egl",
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[:2] == ["[]", "[]"]


def test_task_lists_match_the_installed_suites():
    from dm_control import suite
    from metaworld import ALL_V3_ENVIRONMENTS

    assert set(DMC_TASKS) == {(d, t) for d, t in suite.ALL_TASKS if d != "lqr"}
    assert {f"{task}-v3" for task in METAWORLD_TASKS} == set(ALL_V3_ENVIRONMENTS)
    assert len(ENV_IDS) == len(set(ENV_IDS)) == len(DMC_TASKS) + 1 + 2 * len(METAWORLD_TASKS) + 6


def test_paper_tasks_are_the_papers_29():
    paper_task_names = {
        "dmc-medium": "acrobot-swingup cartpole-swingup_sparse cheetah-run finger-turn_easy finger-turn_hard "
        "hopper-hop quadruped-run quadruped-walk reacher-easy reacher-hard walker-run",
        "dmc-hard": "dog-run dog-trot dog-stand dog-walk humanoid-run humanoid-stand humanoid-walk",
    }
    for group, names in paper_task_names.items():
        assert set(PAPER_TASKS[group]) == {f"vsimba/dmc-{name}-v0" for name in names.split()}
    dense, sparse = ["assembly", "disassemble", "pick-place-wall", "stick-pull"], ["coffee-push", "hammer", "soccer"]
    assert set(PAPER_TASKS["metaworld"]) == {f"vsimba/metaworld-{t}-v0" for t in dense} | {
        f"vsimba/metaworld-{t}-sparse-v0" for t in [*sparse, "sweep-into"]
    }
    assert set(PAPER_TASKS["adroit"]) == {f"vsimba/adroit-{t}-sparse-v0" for t in ("door", "hammer", "pen")}
    all_ids = [env_id for ids in PAPER_TASKS.values() for env_id in ids]
    assert len(all_ids) == len(set(all_ids)) == 29
    assert set(all_ids) <= set(ENV_IDS) <= set(gym.registry)


# --- headless rendering -------------------------------------------------------------------------------------

PRINT_GL = "import os, sb3_vsimba.envs; print(os.environ.get('MUJOCO_GL'))"


def test_mujoco_gl_defaults_to_egl_without_a_display():
    result = run_python(PRINT_GL, MUJOCO_GL=None, DISPLAY=None, WAYLAND_DISPLAY=None)
    assert result.stdout.strip() == "egl", result.stderr


def test_mujoco_gl_is_left_alone_when_set_or_with_a_display(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert configure_mujoco_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert configure_mujoco_gl() is None and "MUJOCO_GL" not in os.environ


def test_mujoco_gl_set_after_mujoco_chose_its_backend_warns(monkeypatch):
    assert "mujoco.gl_context" in sys.modules  # this module imported mujoco first
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    with pytest.warns(UserWarning, match=r"mujoco\.gl_context.* was imported before sb3_vsimba"):
        assert configure_mujoco_gl() is None
    assert "MUJOCO_GL" not in os.environ


def test_a_backend_that_cannot_render_names_the_debian_packages():
    probe = (
        "from sb3_vsimba.envs import check_rendering, RenderingUnavailableError\n"
        "try:\n    print('rendered with', check_rendering())\n"
        "except RenderingUnavailableError as error:\n    print(error)\n"
    )
    # GLFW needs a display: without one it always fails, and the hint points to EGL's packages.
    glfw = run_python(probe, MUJOCO_GL="glfw", DISPLAY=None, WAYLAND_DISPLAY=None)
    assert "cannot render offscreen with MUJOCO_GL=glfw" in glfw.stdout, glfw.stderr
    assert DEBIAN_PACKAGES["egl"] in glfw.stdout
    osmesa = run_python(probe, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM=None)
    if ctypes.util.find_library("OSMesa") is None:
        assert f"apt-get install {DEBIAN_PACKAGES['osmesa']}" in osmesa.stdout, osmesa.stderr
    else:
        assert osmesa.stdout.startswith("rendered with osmesa"), osmesa.stderr
    assert issubclass(RenderingUnavailableError, RuntimeError)


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="needs libosmesa6 (installed by .ci/run)")
def test_a_stale_pyopengl_platform_follows_mujoco_gl():
    # MuJoCo's EGL module exports PYOPENGL_PLATFORM=egl, so children of a process that rendered with
    # EGL inherit it; MUJOCO_GL=osmesa must still work there.
    probe = "from sb3_vsimba.envs import check_rendering\nprint('rendered with', check_rendering())\n"
    result = run_python(probe, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="egl")
    assert result.stdout.startswith("rendered with osmesa"), result.stderr
    assert "PYOPENGL_PLATFORM=egl conflicts with MUJOCO_GL=osmesa" in result.stderr


def test_a_conflict_found_too_late_is_named_in_the_error():
    # PyOpenGL already loaded with EGL: the platform cannot change any more, so the error says why.
    probe = (
        "import os\nos.environ['PYOPENGL_PLATFORM'] = 'egl'\nimport OpenGL.GL\n"
        "os.environ['MUJOCO_GL'] = 'osmesa'\n"
        "from sb3_vsimba.envs import check_rendering, RenderingUnavailableError\n"
        "try:\n    print('rendered with', check_rendering())\n"
        "except RenderingUnavailableError as error:\n    print(error)\n"
    )
    result = run_python(probe, MUJOCO_GL=None, PYOPENGL_PLATFORM=None)
    assert "PYOPENGL_PLATFORM=egl is set and conflicts with MUJOCO_GL=osmesa" in result.stdout, result.stderr


@pytest.mark.parametrize(
    ("make", "module", "extra"),
    [
        (lambda: make_dmc_env("cartpole", "swingup"), "dm_control.suite", "dmc"),
        (lambda: make_metaworld_env("reach"), "metaworld", "metaworld"),
        (lambda: make_adroit_env("door"), "gymnasium_robotics", "adroit"),
    ],
)
def test_a_missing_suite_package_names_its_extra(monkeypatch, make, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail as if not installed
    with pytest.raises(ImportError, match=rf"pip install 'sb3-vsimba\[{extra}\]'"):
        make()


# --- DMC ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cartpole():
    env = gym.make("vsimba/dmc-cartpole-swingup-v0")
    yield env
    env.close()


def test_dmc_frames_are_the_cameras_pixels(cartpole):
    observation, _ = cartpole.reset(seed=0)
    assert cartpole.observation_space == gym.spaces.Box(0, 255, (3, 84, 84), np.uint8)
    assert observation.dtype == np.uint8 and observation in cartpole.observation_space
    physics = cartpole.unwrapped.physics
    np.testing.assert_array_equal(observation, to_chw(physics.render(84, 84, camera_id=0)))
    np.testing.assert_array_equal(cartpole.render(), observation.transpose(1, 2, 0))


def test_dmc_action_repeat_sums_rewards_and_renders_the_last_substep(cartpole):
    from dm_control import suite

    seed = 5
    cartpole.reset(seed=seed)
    twin = suite.load("cartpole", "swingup", task_kwargs={"random": seed})
    twin.reset()
    physics = cartpole.unwrapped.physics
    rng = np.random.default_rng(0)
    for _ in range(10):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        time_before = physics.data.time
        observation, reward, terminated, truncated, _ = cartpole.step(action)
        twin_rewards = [twin.step(action).reward for _ in range(2)]
        assert reward == pytest.approx(sum(twin_rewards), rel=1e-12, abs=1e-15)
        assert physics.data.time == pytest.approx(time_before + 2 * twin.control_timestep())
        np.testing.assert_array_equal(observation, to_chw(twin.physics.render(84, 84, camera_id=0)))
        assert not (terminated or truncated)


def test_dmc_reset_seed_reproduces_an_episode(cartpole):
    actions = np.random.default_rng(1).uniform(-1, 1, size=(5, 1)).astype(np.float32)

    def rollout(seed):
        frames = [cartpole.reset(seed=seed)[0]]
        rewards = []
        for action in actions:
            frame, reward, *_ = cartpole.step(action)
            frames.append(frame)
            rewards.append(reward)
        return np.stack(frames), rewards

    frames, rewards = rollout(3)
    frames_again, rewards_again = rollout(3)
    np.testing.assert_array_equal(frames, frames_again)
    assert rewards == rewards_again
    assert not np.array_equal(rollout(4)[0][0], frames[0])


def test_dmc_episode_ends_with_truncation_at_the_time_limit():
    env = gym.make("vsimba/dmc-cartpole-balance-v0", action_repeat=9, image_size=16)
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps, done = steps + 1, terminated or truncated
        assert not terminated
    # 1000 simulator steps in agent steps of 9: the 112th agent step runs the last one alone.
    assert truncated and steps == 112 == SUITES["dmc"].episode_length(9)
    assert env.unwrapped.physics.data.time == pytest.approx(1000 * env.unwrapped.control_timestep())
    env.close()


def test_dmc_quadruped_uses_camera_2_and_unit_actions():
    env = gym.make("vsimba/dmc-quadruped-run-v0", image_size=32)
    observation, _ = env.reset(seed=0)
    physics = env.unwrapped.physics
    np.testing.assert_array_equal(observation, to_chw(physics.render(32, 32, camera_id=2)))
    assert env.action_space == gym.spaces.Box(-1, 1, (12,), np.float32)
    spec = env.unwrapped.action_spec()
    assert not np.all(spec.maximum == 1.0)  # quadruped's bounds are not [-1, 1]
    for unit, bound in ((1.0, spec.maximum), (-1.0, spec.minimum), (0.0, (spec.minimum + spec.maximum) / 2)):
        env.step(np.full(12, unit, dtype=np.float32))
        np.testing.assert_allclose(physics.data.ctrl, bound, atol=1e-12)
    env.close()


def test_shadows_off_changes_the_pixels_not_the_task():
    frames = {}
    for shadows in (True, False):
        env = gym.make("vsimba/dmc-cartpole-swingup-v0", shadows=shadows, image_size=64)
        frames[shadows] = env.reset(seed=0)[0]
        assert (env.unwrapped.physics.model.vis.quality.shadowsize == 0) is not shadows
        env.close()
    assert frames[True].shape == frames[False].shape == (3, 64, 64)
    assert not np.array_equal(frames[True], frames[False])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"camera": "nope"}, r"Unknown camera 'nope'; this model has cameras \{0: 'fixed', 1: 'lookatcart'\}"),
        ({"camera": 2}, "Camera id 2 is out of range"),
        ({"image_size": 0}, "image_size must be a positive int"),
        ({"image_size": 84.0}, "image_size must be a positive int"),
        ({"image_size": 1000}, r"larger than this model's offscreen framebuffer \(640x480\); use image_size <= 480"),
        ({"action_repeat": 0}, "action_repeat must be a positive int"),
        ({"render_mode": "human"}, "render_mode='rgb_array'"),
    ],
)
def test_impossible_options_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("vsimba/dmc-cartpole-swingup-v0", **kwargs)


def test_unknown_task_names_list_the_close_matches():
    with pytest.raises(ValueError, match="Did you mean: cartpole-swingup"):
        make_dmc_env("cartpole", "swingupp")
    with pytest.raises(ValueError, match="Did you mean: pick-place-wall"):
        make_metaworld_env("pick-place-wal")
    with pytest.raises(ValueError, match="Did you mean: hammer"):
        make_adroit_env("hamer")


# --- Meta-World ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reach():
    env = gym.make("vsimba/metaworld-reach-sparse-v0")
    yield env
    env.close()


def test_metaworld_frame_is_upright(reach):
    """Compare with MuJoCo's free camera at corner2's pose: a free camera has no roll, so its image is upright."""
    observation, _ = reach.reset(seed=0)
    sawyer = reach.unwrapped.sawyer_env
    model, data = sawyer.model, sawyer.data
    camera_id = model.camera("corner2").id
    np.testing.assert_allclose(model.cam_pos[camera_id], CORNER2_POSITION)
    position, forward = data.cam_xpos[camera_id], -data.cam_xmat[camera_id].reshape(3, 3)[:, 2]
    free = mujoco.MjvCamera()
    free.type = mujoco.mjtCamera.mjCAMERA_FREE
    free.lookat[:], free.distance = position + forward, 1.0
    free.azimuth = np.degrees(np.arctan2(forward[1], forward[0]))
    free.elevation = np.degrees(np.arcsin(forward[2]))
    fovy = model.vis.global_.fovy
    model.vis.global_.fovy = model.cam_fovy[camera_id]
    renderer = mujoco.Renderer(model, 84, 84)
    renderer.update_scene(data, camera=free)
    upright = to_chw(renderer.render()).astype(float)
    renderer.close()
    model.vis.global_.fovy = fovy
    error = np.abs(observation - upright).mean()
    error_if_rotated = np.abs(observation[:, ::-1, ::-1] - upright).mean()
    # corner2 has a few degrees of roll besides being upside down, so the match is close, not exact.
    assert error < 0.3 * error_if_rotated


def test_metaworld_sparse_reward_is_success_and_is_success_latches(reach):
    from metaworld.policies import SawyerReachV3Policy

    policy = SawyerReachV3Policy()
    _, info = reach.reset(seed=0)
    assert info["is_success"] is False
    sawyer = reach.unwrapped.sawyer_env
    first_success = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the scripted policy warns that it clips its actions
        for step in range(60):
            _, reward, _, _, info = reach.step(policy.get_action(sawyer._get_obs()))
            assert reward in (0.0, 1.0) and reward == float(info["success"])
            assert isinstance(info["success"], bool)
            if first_success is None and info["success"]:
                first_success = step
            assert info["is_success"] is (first_success is not None)
            if first_success is not None and step > first_success + 3:
                break
    assert first_success is not None, "the scripted reach policy should succeed within 60 agent steps"


def test_metaworld_reset_seed_draws_reproducible_variations(reach):
    def goal(seed):
        observation, _ = reach.reset(seed=seed)
        return observation, reach.unwrapped.sawyer_env._target_pos.copy()

    frame, target = goal(1)
    frame_again, target_again = goal(1)
    np.testing.assert_array_equal(frame, frame_again)
    np.testing.assert_array_equal(target, target_again)
    targets = {tuple(goal(seed)[1].round(6)) for seed in range(2, 8)}
    assert len(targets) > 1  # a new goal/object variation at reset


def test_metaworld_dense_reward_sums_the_substeps():
    env = gym.make("vsimba/metaworld-reach-v0", image_size=16)
    twin = gym.make("Meta-World/MT1", env_name="reach-v3", seed=0, disable_env_checker=True)
    env.reset(seed=9)
    twin.unwrapped.seed(9)
    twin.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        action = rng.uniform(-1, 1, size=4).astype(np.float32)
        _, reward, *_ = env.step(action)
        assert reward == pytest.approx(sum(twin.step(action)[1] for _ in range(2)), rel=1e-12)
    env.close()
    twin.close()


def test_metaworld_episode_is_500_simulator_steps():
    env = make_metaworld_env("reach", action_repeat=25, image_size=16)
    env.reset(seed=0)
    for step in range(1, 21):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated and truncated is (step == 20)
    assert "is_success" in info and env.unwrapped.sawyer_env.curr_path_length == 500
    env.close()


# --- Adroit -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def door():
    env = gym.make("vsimba/adroit-door-sparse-v0")
    yield env
    env.close()


def test_adroit_frames_come_from_vil_camera(door):
    observation, _ = door.reset(seed=0)
    unwrapped = door.unwrapped
    renderer = mujoco.Renderer(unwrapped.model, 84, 84)
    renderer.update_scene(unwrapped.data, camera="vil_camera")
    np.testing.assert_array_equal(observation, to_chw(renderer.render()))
    renderer.close()


def test_adroit_sparse_reward_is_the_suites_success(door):
    door.reset(seed=0)
    twin = gym.make("AdroitHandDoor-v1", reward_type="sparse", disable_env_checker=True)
    twin.reset(seed=0)
    unwrapped, twin_unwrapped = door.unwrapped, twin.unwrapped
    still = np.zeros(door.action_space.shape, dtype=np.float32)

    def step_both(door_angle=None):
        for env in (unwrapped, twin_unwrapped):
            if door_angle is not None:
                qpos = env.data.qpos.copy()
                qpos[env.door_hinge_addrs] = door_angle
                env.set_state(qpos, env.data.qvel.copy())
        _, reward, _, _, info = door.step(still)
        twin_rewards = [twin.step(still)[1] for _ in range(2)]
        assert reward == float(10.0 in twin_rewards)  # gymnasium-robotics: 10 on success, -0.1 otherwise
        assert info["is_sustained_success"] is False  # a few env steps, not DrM's 25 (tests/test_sustained_success.py)
        return reward, {key: info[key] for key in ("success", "is_success")}

    assert step_both() == (0.0, {"success": False, "is_success": False})
    assert step_both(door_angle=1.5) == (1.0, {"success": True, "is_success": True})
    assert step_both(door_angle=0.0) == (0.0, {"success": False, "is_success": True})
    twin.close()


def test_adroit_dense_reward_sums_the_substeps_and_episode_is_200_simulator_steps():
    env = gym.make("vsimba/adroit-hammer-v0", image_size=16, action_repeat=10)
    twin = gym.make("AdroitHandHammer-v1", reward_type="dense", disable_env_checker=True)
    env.reset(seed=2)
    twin.reset(seed=2)
    rng = np.random.default_rng(0)
    for step in range(1, 21):
        action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        _, reward, terminated, truncated, _ = env.step(action)
        assert reward == pytest.approx(sum(twin.step(action)[1] for _ in range(10)), rel=1e-12)
        assert not terminated and truncated is (step == 20)
    env.close()
    twin.close()


# --- every suite --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fixture", ["cartpole", "reach", "door"])
def test_sb3_check_env_passes(fixture, request):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3's checker warns about what it considers questionable
        check_env(request.getfixturevalue(fixture), warn=True)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [env_id for ids in PAPER_TASKS.values() for env_id in ids])
def test_every_paper_task_constructs_resets_and_steps(env_id):
    env = gym.make(env_id)
    observation, info = env.reset(seed=0)
    assert observation.shape == (3, 84, 84) and observation.dtype == np.uint8
    assert observation.std() > 0  # a real picture, not a blank frame
    for _ in range(3):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert observation in env.observation_space and np.isfinite(reward)
        assert not (terminated or truncated)
    assert ("is_success" in info) is (not env_id.startswith("vsimba/dmc-"))
    env.close()
