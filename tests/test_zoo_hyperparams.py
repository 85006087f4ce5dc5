"""zoo_hyperparams/*.yml against the paper's task list and Table 2, and the V-Simba Optuna search space."""

import inspect

import numpy as np
import optuna
import pytest
import yaml
from stable_baselines3 import SAC

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.envs import ENV_IDS, PAPER_TASKS
from sb3_vsimba.hyperparams_opt import PAPER_PARAMS, convert_vsimba_sac_params, sample_vsimba_sac_params
from sb3_vsimba.train import DEMO_TASKS, ZOO_HYPERPARAMS, VSimbaExperimentManager, train

#: Keys that rl-zoo3 (or sb3-vsimba's experiment manager) consumes instead of passing them to the algorithm.
ZOO_KEYS = {"n_timesteps", "frame_stack", "reward_scaling", "normalize", "env_kwargs", "n_envs"}


class UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML silently keeps the last of two equal keys; a duplicated task would hide here."""

    def construct_mapping(self, node, deep=False):
        keys = [self.construct_object(key, deep=deep) for key, _ in node.value]
        duplicates = {key for key in keys if keys.count(key) > 1 and key != "<<"}
        assert not duplicates, f"duplicate keys {duplicates}"
        return super().construct_mapping(node, deep=deep)


def load(algo: str) -> dict:
    with open(ZOO_HYPERPARAMS / f"{algo}.yml") as file:
        return yaml.load(file, Loader=UniqueKeyLoader)


@pytest.mark.parametrize("algo", ["vsimba_sac", "sac"])
def test_tasks_are_the_paper_29_plus_the_demos(algo):
    config = load(algo)
    paper = [env_id for env_ids in PAPER_TASKS.values() for env_id in env_ids]
    assert len(paper) == 29 and len(set(paper)) == 29
    assert set(config) == set(paper) | set(DEMO_TASKS)
    assert set(config) <= set(ENV_IDS)
    assert all(env_id.startswith("vsimba/dmc-") for env_id in DEMO_TASKS)
    # One set of hyperparameters for every task (the paper's single configuration).
    assert all(entry == config[paper[0]] for entry in config.values())


def test_vsimba_values_are_the_papers():
    entry = load("vsimba_sac")[PAPER_TASKS["dmc-medium"][0]]
    # Table 2 and docs/recipe.md, written out here independently of VSimbaSAC's defaults.
    assert entry["policy"] == "CnnPolicy"
    assert entry["n_timesteps"] * 2 == 1_000_000  # 1M environment steps at action repeat 2
    assert entry["frame_stack"] == 3 and entry["reward_scaling"] is True
    assert entry["learning_rate"] == 1e-4 and entry["batch_size"] == 256 and entry["buffer_size"] == 1_000_000
    assert entry["learning_starts"] == 5000 and entry["tau"] == 5e-3 and entry["n_steps"] == 3
    assert entry["train_freq"] == 1 and entry["gradient_steps"] == -1 and entry["ent_coef"] == "auto_0.01"
    assert "gamma" not in entry  # the suite's heuristic, filled in by the experiment manager
    # ... and they agree with VSimbaSAC's own defaults.
    defaults = inspect.signature(VSimbaSAC).parameters
    for key in set(entry) - ZOO_KEYS - {"policy"}:
        assert entry[key] == defaults[key].default, key


def test_sac_baseline_is_stock_sac_on_the_same_pipeline():
    vsimba, sac = load("vsimba_sac"), load("sac")
    entry = sac[PAPER_TASKS["dmc-medium"][0]]
    reference = vsimba[PAPER_TASKS["dmc-medium"][0]]
    shared = ("policy", "n_timesteps", "frame_stack", "batch_size", "buffer_size", "learning_starts")
    assert {key: entry[key] for key in shared} == {key: reference[key] for key in shared}
    assert entry["reward_scaling"] is False
    sac_parameters = inspect.signature(SAC).parameters
    assert set(entry) - ZOO_KEYS <= set(sac_parameters)
    # Nothing else deviates from SB3's SAC defaults (lr 3e-4, 1-step returns, target entropy -|A|, ...).
    assert set(entry) - ZOO_KEYS == {
        "policy",
        "batch_size",
        "buffer_size",
        "learning_starts",
        "replay_buffer_class",
        "replay_buffer_kwargs",
    }


class _Stop(Exception):
    pass


def read_config(monkeypatch, argv: list[str]) -> dict:
    """Run `train` up to the hyperparameter preprocessing and return what the manager made of them."""
    seen: dict = {}

    def stop(self):
        hyperparams, saved = self.read_hyperparameters()
        processed, *_ = self._preprocess_hyperparams(hyperparams)
        seen.update(manager=self, saved=saved, processed=processed)
        raise _Stop

    monkeypatch.setattr(VSimbaExperimentManager, "setup_experiment", stop)
    with pytest.raises(_Stop):
        train(argv)
    return seen


@pytest.mark.parametrize(
    ("group", "gamma"), [("dmc-medium", 0.99), ("dmc-hard", 0.99), ("metaworld", 0.98), ("adroit", 0.95)]
)
@pytest.mark.parametrize("algo", ["vsimba_sac", "sac"])
def test_gamma_is_the_suites_heuristic(monkeypatch, algo, group, gamma):
    env_id = PAPER_TASKS[group][0]
    seen = read_config(monkeypatch, ["--algo", algo, "--env", env_id])
    assert seen["processed"]["gamma"] == pytest.approx(gamma)  # docs/recipe.md, Discount heuristic
    assert seen["saved"]["gamma"] == seen["processed"]["gamma"]  # written to the run's config.yml
    assert seen["manager"].reward_scaling is (algo == "vsimba_sac")
    if algo == "sac":
        assert seen["processed"]["replay_buffer_class"] is FrameStackReplayBuffer
        assert seen["processed"]["replay_buffer_kwargs"] == {
            "n_stack": 3,
            "n_steps": 1,
            "gamma": seen["processed"]["gamma"],
        }


def test_action_repeat_changes_the_heuristic_and_explicit_gamma_wins(monkeypatch):
    env_id = PAPER_TASKS["dmc-medium"][0]
    seen = read_config(monkeypatch, ["--env", env_id, "--env-kwargs", "action_repeat:8"])
    assert seen["processed"]["gamma"] == pytest.approx(1 - 5 / 125)
    seen = read_config(monkeypatch, ["--env", env_id, "--hyperparams", "gamma:0.9"])
    assert seen["processed"]["gamma"] == 0.9


def test_rl_zoo_normalize_is_refused_for_vsimba_ids(monkeypatch):
    argv = ["--env", DEMO_TASKS[0], "--hyperparams", "normalize:'dict(norm_obs=False, norm_reward=True)'"]
    with pytest.raises(ValueError, match="reward_scaling: true"):
        read_config(monkeypatch, argv)


def test_paper_params_convert_to_vsimba_defaults():
    kwargs = convert_vsimba_sac_params(PAPER_PARAMS)
    defaults = inspect.signature(VSimbaSAC).parameters
    for key in ("learning_rate", "batch_size", "tau", "n_steps", "ent_coef"):
        assert kwargs[key] == defaults[key].default, key
    assert kwargs["policy_kwargs"]["optimizer_kwargs"] == dict(weight_decay=1e-2, betas=(0.9, 0.999), eps=1e-8)
    assert kwargs["policy_kwargs"]["critic_hidden_dim"] == 512 and kwargs["policy_kwargs"]["critic_num_blocks"] == 2
    with pytest.raises(ValueError, match="one_minus_gamma"):
        convert_vsimba_sac_params({"one_minus_gamma": 0.01})


def test_sampler_stays_in_its_space_and_converts_back():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(20):
        trial = study.ask()
        kwargs = sample_vsimba_sac_params(trial, n_actions=6, n_envs=1, additional_args={})
        assert set(trial.params) == set(PAPER_PARAMS)
        # The converter rebuilds the same keyword arguments from the stored parameters (rl-zoo's --trial-id path).
        assert convert_vsimba_sac_params(trial.params) == kwargs
        assert 3e-5 <= kwargs["learning_rate"] <= 1e-3 and 1e-3 <= kwargs["tau"] <= 2e-2
        assert kwargs["batch_size"] in (64, 128, 256, 512) and kwargs["n_steps"] in (1, 3, 5)
        assert 1e-4 <= kwargs["policy_kwargs"]["optimizer_kwargs"]["weight_decay"] <= 1e-1
        assert 1e-3 <= float(kwargs["ent_coef"].removeprefix("auto_")) <= 1e-1
        study.tell(trial, 0.0)
    sampled = np.array([t.params["learning_rate"] for t in study.trials])
    assert len(np.unique(sampled)) == 20
