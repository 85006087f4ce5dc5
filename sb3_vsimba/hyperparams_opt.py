"""The V-Simba search space for rl-zoo3's Optuna tuning (``sb3-vsimba train -optimize``; docs/guide/tuning.md).

rl-zoo3 looks a sampler up in ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[algo]`` and, to rebuild the
hyperparameters of a stored trial (``--storage ... --study-name ... --trial-id N``), a converter in
``HYPERPARAMS_CONVERTER[algo]``; :func:`sb3_vsimba.train.register` puts these two there.

The space is centred on the paper's values (Table 2; docs/recipe.md, Optimiser and Replay and update schedule) and
keeps what the paper fixes by design: the architecture's shape (encoder, LayerNorms, categorical critic with 101
atoms on [-5, 5]), the discount heuristic, reward scaling, frame stack, action repeat and an update-to-data ratio of
1. It tunes the optimiser (learning rate, weight decay), the batch size, the target momentum, the TD horizon, the
initial temperature, and the critic's width and depth, which the paper names as the natural axis for scaling.
Parameters are sampled under the names of the hyperparameters they set (``weight_decay`` sets
``policy_kwargs.optimizer_kwargs``), so a study's ``best_params`` read as a configuration.
"""

from typing import Any

import optuna

#: The paper's values of the tuned hyperparameters (Table 2), as sampled parameters.
PAPER_PARAMS: dict[str, Any] = {
    "learning_rate": 1e-4,
    "weight_decay": 1e-2,
    "batch_size": 256,
    "tau": 5e-3,
    "n_steps": 3,
    "init_temperature": 1e-2,
    "critic_hidden_dim": 512,
    "critic_num_blocks": 2,
}


def convert_vsimba_sac_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn sampled parameters into ``VSimbaSAC`` keyword arguments (rl-zoo's ``HYPERPARAMS_CONVERTER``).

    :param sampled_params: the parameters of an Optuna trial (``trial.params``), named as in :data:`PAPER_PARAMS`
    :return: keyword arguments of :class:`~sb3_vsimba.VSimbaSAC`
    """
    unknown = set(sampled_params) - set(PAPER_PARAMS)
    if unknown:
        raise ValueError(
            f"Unknown V-Simba search-space parameters {sorted(unknown)}; expected some of {sorted(PAPER_PARAMS)} "
            "(was the study created with another algorithm's search space?)"
        )
    params = {**PAPER_PARAMS, **sampled_params}
    return {
        "learning_rate": params["learning_rate"],
        "batch_size": params["batch_size"],
        "tau": params["tau"],
        "n_steps": params["n_steps"],
        "ent_coef": f"auto_{params['init_temperature']}",
        "policy_kwargs": {
            "critic_hidden_dim": params["critic_hidden_dim"],
            "critic_num_blocks": params["critic_num_blocks"],
            # The paper's AdamW settings (docs/recipe.md, Optimiser) with the sampled weight decay.
            "optimizer_kwargs": {"weight_decay": params["weight_decay"], "betas": (0.9, 0.999), "eps": 1e-8},
        },
    }


def sample_vsimba_sac_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """Sample V-Simba hyperparameters (rl-zoo's ``HYPERPARAMS_SAMPLER`` signature).

    :param trial: the Optuna trial
    :param n_actions: action dimension (unused: the target entropy stays the paper's ``-|A| / 2``)
    :param n_envs: number of training envs (unused: the update-to-data ratio stays 1)
    :param additional_args: rl-zoo's extra arguments (HER settings; unused)
    :return: keyword arguments of :class:`~sb3_vsimba.VSimbaSAC`
    """
    sampled = {
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 1e-3, log=True),
        "weight_decay": trial.suggest_float("weight_decay", 1e-4, 1e-1, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256, 512]),
        "tau": trial.suggest_float("tau", 1e-3, 2e-2, log=True),
        "n_steps": trial.suggest_categorical("n_steps", [1, 3, 5]),
        "init_temperature": trial.suggest_float("init_temperature", 1e-3, 1e-1, log=True),
        "critic_hidden_dim": trial.suggest_categorical("critic_hidden_dim", [256, 512, 1024]),
        "critic_num_blocks": trial.suggest_int("critic_num_blocks", 1, 3),
    }
    return convert_vsimba_sac_params(sampled)
