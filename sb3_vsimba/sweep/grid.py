"""The grid of a sweep: tasks x seeds x variants, each run's ``sb3-vsimba train`` command and its resource estimate.

Nothing here starts a run or imports Ray: ``--dry-run`` and the input checks use this module alone.
"""

import math
import shlex
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rl_zoo3.utils
import yaml
from huggingface_sb3 import EnvironmentName

from sb3_vsimba.buffers import estimate_memory
from sb3_vsimba.envs.registration import ENV_IDS, PAPER_TASKS, unknown_name_error
from sb3_vsimba.train import ALGO, DEFAULT_CHECKPOINT_FREQ, LONG_RUN_STEPS, ZOO_HYPERPARAMS

#: ``--tasks`` name for the paper's 29 tasks.
PAPER = "paper"

#: The largest action of the paper's tasks (DMC dog, 38 joints): the replay estimate's action size.
MAX_ACTION_DIM = 38

#: RAM of a run besides its replay buffer (torch, simulator and renderer, model, batches), added to the estimate.
PROCESS_MARGIN = 2 * 2**30

#: Disk size of one saved model file (networks, target head and both AdamW states), for the disk estimate.
MODEL_FILE_BYTES = 75 * 10**6

#: ``train`` options that the sweep sets per run or parses itself; passing them through would break the grid.
RESERVED_OPTIONS: dict[str, str] = {
    "--env": "use --tasks",
    "--seed": "use --seeds",
    "--algo": "use --variants (sac: SB3's SAC)",
    "-f": "the sweep writes under --storage",
    "--log-folder": "the sweep writes under --storage",
    "-tb": "each run logs tensorboard into its own folder under --storage",
    "--tensorboard-log": "each run logs tensorboard into its own folder under --storage",
    "--resume": "the sweep resumes unfinished runs itself",
    "--without-replay": "the sweep resumes unfinished runs itself; resume one damaged run with `sb3-vsimba train "
    "... --resume RUN_DIR --without-replay`",
    "--checkpoint-folder": "each run checkpoints into its own folder under --storage",
    "-i": "the sweep resumes unfinished runs itself",
    "--trained-agent": "the sweep resumes unfinished runs itself",
    "-optimize": "tune with `sb3-vsimba train -optimize` instead",
    "--optimize-hyperparameters": "tune with `sb3-vsimba train -optimize` instead",
    "--study-name": "tune with `sb3-vsimba train -optimize` instead",
    "--num-threads": "use --cpus-per-run",
    "-conf": "edit zoo_hyperparams/ or pass --hyperparams",
    "--conf-file": "edit zoo_hyperparams/ or pass --hyperparams",
}


@dataclass(frozen=True)
class Variant:
    """A named configuration of the sweep: an rl-zoo algorithm and the ``--hyperparams`` that make it.

    :param name: the ``--variants`` name, also the algorithm name of its runs in ``sb3-vsimba plot``
    :param algo: rl-zoo algorithm (its ``zoo_hyperparams/<algo>.yml`` configures the tasks)
    :param hyperparams: rl-zoo ``--hyperparams`` (Python expressions, as rl-zoo evaluates them)
    :param description: what it is, with the paper's section
    """

    name: str
    algo: str
    hyperparams: dict[str, str]
    description: str


def _ablation(name: str, row: str, key: str, value: str, description: str) -> Variant:
    return Variant(name, ALGO, {key: value}, f"Table 1 ({row}): {description}")


#: The sweep's variants: the recipe, the baselines of the paper's comparisons and the Table 1 ablations
#: (docs/guide/diagnostics.md, "Ablations (Table 1)", lists the switches).
VARIANTS: dict[str, Variant] = {
    variant.name: variant
    for variant in (
        Variant("vsimba", ALGO, {}, "the paper's recipe (zoo_hyperparams/vsimba_sac.yml)"),
        Variant("sac", "sac", {}, "SB3's stock SAC('CnnPolicy') (zoo_hyperparams/sac.yml)"),
        Variant("drqv2", ALGO, {"policy": "'DrQv2Policy'"}, "DrQ-v2's networks in VSimbaSAC (DrQv2Policy)"),
        Variant("impala", ALGO, {"policy": "'ImpalaPolicy'"}, "IMPALA's encoder in VSimbaSAC (ImpalaPolicy)"),
        _ablation("no-ln", "a", "policy_kwargs", "dict(use_layer_norm=False)", "no normalization layers"),
        _ablation("no-input-norm", "b", "policy_kwargs", "dict(input_normalization=False)", "no input normalization"),
        _ablation("ln-no-affine", "c", "policy_kwargs", "dict(layer_norm_affine=False)", "LayerNorm without affine"),
        _ablation("no-residual", "d", "policy_kwargs", "dict(use_residual=False)", "no residual connections"),
        _ablation("no-wd", "e", "policy_kwargs", "dict(optimizer_kwargs=dict(weight_decay=0.0))", "no weight decay"),
        _ablation("mse-critic", "f", "policy_kwargs", "dict(critic_type='mse')", "scalar MSE critic"),
        _ablation("no-reward-scaling", "g", "reward_scaling", "False", "no reward scaling"),
    )
}


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: what ``sb3-vsimba train`` is given, where it writes, what it needs.

    :param variant: its variant's name
    :param env_id: the task
    :param seed: the training seed
    :param algo: rl-zoo algorithm
    :param folder: the run's ``-f`` folder; rl-zoo writes the run into ``<folder>/<algo>/<env>_1``
    :param train_args: the ``train`` arguments, without ``--num-threads`` (set from the run's CPU share)
    :param n_timesteps: agent steps of the run
    :param action_repeat: simulator steps per agent step (env steps = agent steps x action repeat)
    :param replay_bytes: estimated RAM of the replay buffer when the run ends
    :param disk_bytes: estimated disk of the run folder (checkpoints hold the replay buffer)
    """

    variant: str
    env_id: str
    seed: int
    algo: str
    folder: Path
    train_args: tuple[str, ...]
    n_timesteps: int
    action_repeat: int
    replay_bytes: int
    disk_bytes: int

    @property
    def key(self) -> str:
        """``<variant>/<env>/seed_<seed>``: the run's name in the sweep and its folder under ``runs/``."""
        return f"{self.variant}/{EnvironmentName(self.env_id)}/seed_{self.seed}"

    @property
    def run_dir(self) -> Path:
        """The folder rl-zoo writes the run into (the one ``train --resume`` takes)."""
        return self.folder / self.algo / f"{EnvironmentName(self.env_id)}_1"

    def command(self, threads: int) -> list[str]:
        """The run's ``sb3-vsimba train`` command line with ``threads`` torch threads."""
        return ["sb3-vsimba", "train", *self.train_args, "--num-threads", str(threads)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields (the sweep's state files and the Ray task's argument)."""
        fields = dict(vars(self))
        fields["folder"] = str(self.folder)
        fields["train_args"] = list(self.train_args)
        fields["key"], fields["run_dir"] = self.key, str(self.run_dir)
        return fields


def parse_seeds(tokens: Iterable[str | int]) -> list[int]:
    """``["0-4"]`` -> ``[0, 1, 2, 3, 4]``; ``["0", "1", "2"]`` -> ``[0, 1, 2]`` (order kept, duplicates dropped).

    :raises ValueError: for a token that is neither an int nor a range ``A-B`` with ``A <= B``
    """
    seeds: list[int] = []
    for token in tokens:
        text = str(token).strip()
        low, dash, high = text.partition("-")
        try:
            values = range(int(low), int(high) + 1) if dash and low else [int(text)]
        except ValueError:
            raise ValueError(f"Bad seed {text!r}: give integers (0 1 2) or an inclusive range (0-4)") from None
        if not values:
            raise ValueError(f"Bad seed range {text!r}: the first seed must not exceed the last (e.g. 0-4)")
        seeds += [seed for seed in values if seed not in seeds]
    if not seeds:
        raise ValueError("No seeds: pass --seeds, e.g. --seeds 0-4")
    return seeds


def parse_tasks(tokens: Iterable[str]) -> list[str]:
    """Env ids from ids, ids without ``vsimba/`` and ``-v0`` (``dmc-cheetah-run``), benchmark names of
    ``PAPER_TASKS`` (``dmc-medium``, ``dmc-hard``, ``metaworld``, ``adroit``) and ``paper`` (all 29 tasks).

    :raises ValueError: naming the closest known names for an unknown one
    """
    benchmarks = {**PAPER_TASKS, PAPER: tuple(env_id for ids in PAPER_TASKS.values() for env_id in ids)}
    env_ids: list[str] = []
    for token in tokens:
        if token in benchmarks:
            found = list(benchmarks[token])
        elif token in ENV_IDS:
            found = [token]
        elif f"vsimba/{token}-v0" in ENV_IDS:
            found = [f"vsimba/{token}-v0"]
        else:
            short = [env_id.removeprefix("vsimba/").removesuffix("-v0") for env_id in ENV_IDS]
            raise unknown_name_error("task or benchmark", token, [*benchmarks, *short, *ENV_IDS])
        env_ids += [env_id for env_id in found if env_id not in env_ids]
    if not env_ids:
        raise ValueError("No tasks: pass --tasks, e.g. --tasks dmc-medium or --tasks vsimba/dmc-cheetah-run-v0")
    return env_ids


def parse_variants(names: Iterable[str]) -> list[Variant]:
    """The variants named (order kept, duplicates dropped).

    :raises ValueError: naming the known variants for an unknown one
    """
    variants: list[Variant] = []
    for name in names:
        if name not in VARIANTS:
            raise unknown_name_error("variant", name, VARIANTS)
        if VARIANTS[name] not in variants:
            variants.append(VARIANTS[name])
    if not variants:
        raise ValueError(f"No variants: pass --variants, some of {', '.join(VARIANTS)}")
    return variants


def parse_key_values(tokens: Iterable[str], option: str) -> dict[str, str]:
    """rl-zoo's ``key:value`` tokens as ``{key: expression}``, each expression checked as rl-zoo evaluates it.

    :param tokens: e.g. ``["batch_size:16", "policy_kwargs:dict(use_residual=False)"]``
    :param option: the option's name, for the error message
    :raises ValueError: for a token without ``key:`` or a value rl-zoo could not evaluate
    """
    parsed: dict[str, str] = {}
    for token in tokens:
        key, colon, value = token.partition(":")
        if not colon or not key:
            raise ValueError(f"Bad {option} {token!r}: write key:value, e.g. batch_size:16")
        _evaluate(value, f"{option} {token!r}")
        parsed[key] = value
    return parsed


def _evaluate(expression: str, where: str) -> Any:
    # rl-zoo's StoreDict evaluates values with eval() in rl_zoo3.utils' namespace: do the same.
    try:
        return eval(expression, vars(rl_zoo3.utils))
    except Exception as error:
        raise ValueError(
            f"Bad {where}: rl-zoo evaluates the value as Python and got {type(error).__name__}: {error}. "
            "Quote strings inside the value, e.g. policy:'DrQv2Policy'."
        ) from None


def _merge(variant: dict[str, str], user: dict[str, str]) -> dict[str, str]:
    """The user's hyperparameters over the variant's; ``policy_kwargs`` of both are merged, the user's value winning
    for a key both set (a dict display, not ``dict(**a, **b)``, which refuses a repeated key)."""
    merged = {**variant, **user}
    if "policy_kwargs" in variant and "policy_kwargs" in user:
        merged["policy_kwargs"] = f"{{**{variant['policy_kwargs']}, **{user['policy_kwargs']}}}"
    return merged


def _task_config(algo: str, env_id: str) -> dict[str, Any]:
    path = ZOO_HYPERPARAMS / f"{algo}.yml"
    with path.open() as file:
        config = yaml.safe_load(file) or {}
    if env_id not in config:
        raise ValueError(
            f"{path.name} has no hyperparameters for {env_id}: add it to zoo_hyperparams/{path.name} or choose "
            f"tasks it configures ({', '.join(list(config)[:5])}, ...)."
        )
    return dict(config[env_id])


def check_train_options(train_options: Sequence[str]) -> None:
    """Refuse the ``train`` options that the sweep sets itself.

    :raises ValueError: naming the option and what to use instead
    """
    for token in train_options:
        name = token.split("=", 1)[0]
        if name in RESERVED_OPTIONS:
            raise ValueError(f"{name} cannot be passed to a sweep's runs: {RESERVED_OPTIONS[name]}")


def estimate_disk(replay_bytes: int, n_timesteps: int, train_options: Sequence[str], keep: int) -> int:
    """Disk of a run: final and best model, ``--save-freq`` models, and ``keep`` checkpoints (model + replay)."""
    options = _option_values(train_options)
    default_freq = DEFAULT_CHECKPOINT_FREQ if n_timesteps >= LONG_RUN_STEPS else 0
    checkpoint_freq = int(options.get("--checkpoint-freq", default_freq))
    save_freq = int(options.get("--save-freq", -1))
    checkpoints = min(keep, n_timesteps // checkpoint_freq) if checkpoint_freq > 0 else 0
    models = 2 + (n_timesteps // save_freq if save_freq > 0 else 0)
    return models * MODEL_FILE_BYTES + checkpoints * (2 * MODEL_FILE_BYTES + replay_bytes)


def _option_values(train_options: Sequence[str]) -> dict[str, str]:
    values: dict[str, str] = {}
    for index, token in enumerate(train_options):
        name, equals, value = token.partition("=")
        if name.startswith("-") and equals:
            values[name] = value
        elif name.startswith("-") and index + 1 < len(train_options):
            values[name] = train_options[index + 1]
    return values


def plan_runs(
    storage: str | Path,
    tasks: Sequence[str],
    seeds: Sequence[str | int],
    variants: Sequence[str],
    n_timesteps: int | None = None,
    hyperparams: Sequence[str] = (),
    env_kwargs: Sequence[str] = (),
    train_options: Sequence[str] = (),
) -> list[RunSpec]:
    """Every run of the grid, checked before anything starts.

    :param storage: the sweep folder
    :param tasks: env ids, benchmark names or ``paper`` (:func:`parse_tasks`)
    :param seeds: seeds or ranges (:func:`parse_seeds`)
    :param variants: names of :data:`VARIANTS`
    :param n_timesteps: ``-n`` of every run (``None``: the YAML's ``n_timesteps``)
    :param hyperparams: ``--hyperparams key:value`` of every run (over the variant's)
    :param env_kwargs: ``--env-kwargs key:value`` of every run
    :param train_options: other ``sb3-vsimba train`` options of every run, e.g. ``["--eval-freq", "10000"]``
    :raises ValueError: for an unknown task, benchmark or variant, a bad value, or a reserved option
    """
    env_ids, seed_list, variant_list = parse_tasks(tasks), parse_seeds(seeds), parse_variants(variants)
    user_hyperparams = parse_key_values(hyperparams, "--hyperparams")
    user_env_kwargs = {
        key: _evaluate(value, "--env-kwargs") for key, value in parse_key_values(env_kwargs, "--env-kwargs").items()
    }
    check_train_options(train_options)
    if n_timesteps is not None and n_timesteps < 1:
        raise ValueError(f"-n must be at least 1, got {n_timesteps}")
    keep = int(_option_values(train_options).get("--keep-checkpoints", 2))
    runs_dir = Path(storage) / "runs"
    runs = []
    for variant in variant_list:
        merged = _merge(variant.hyperparams, user_hyperparams)
        for env_id in env_ids:
            config = _task_config(variant.algo, env_id)
            config.update({key: _evaluate(value, f"--hyperparams {key}") for key, value in merged.items()})
            task_env_kwargs = {**(config.get("env_kwargs") or {}), **user_env_kwargs}
            steps = int(n_timesteps or config["n_timesteps"])
            image_size = int(task_env_kwargs.get("image_size", 84))
            frame_stack = int(config.get("frame_stack") or 1)
            n_envs = int(config.get("n_envs", 1))
            frames, host = estimate_memory(
                min(int(config.get("buffer_size", 1_000_000)), steps),
                (3, image_size, image_size),
                MAX_ACTION_DIM,
                n_envs=n_envs,
                n_stack=frame_stack,
            )
            for seed in seed_list:
                folder = runs_dir / variant.name / str(EnvironmentName(env_id)) / f"seed_{seed}"
                args = ["--algo", variant.algo, "--env", env_id, "--seed", str(seed), "-f", str(folder)]
                args += ["-tb", str(folder / "tb")]
                if n_timesteps is not None:
                    args += ["-n", str(n_timesteps)]
                if env_kwargs:
                    args += ["--env-kwargs", *env_kwargs]
                if merged:
                    args += ["--hyperparams", *(f"{key}:{value}" for key, value in merged.items())]
                args += list(train_options)
                runs.append(
                    RunSpec(
                        variant=variant.name,
                        env_id=env_id,
                        seed=seed,
                        algo=variant.algo,
                        folder=folder,
                        train_args=tuple(args),
                        n_timesteps=steps,
                        action_repeat=int(task_env_kwargs.get("action_repeat", 2)),
                        replay_bytes=frames + host,
                        disk_bytes=estimate_disk(frames + host, steps, train_options, keep),
                    )
                )
    return runs


def format_bytes(count: float) -> str:
    """``11_500_000_000`` -> ``"10.7 GiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(count) < 1024:
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1024
    return f"{count:.1f} TiB"


def parse_bytes(text: str | int) -> int:
    """``"12G"`` / ``"12GiB"`` / ``"500M"`` / ``"1024"`` -> bytes (K, M, G, T are powers of 1024).

    :raises ValueError: for another form
    """
    value = str(text).strip().upper().removesuffix("B").removesuffix("I")
    scale = 1
    if value and value[-1] in "KMGT":
        scale, value = 1024 ** ("KMGT".index(value[-1]) + 1), value[:-1]
    try:
        count = float(value) * scale
    except ValueError:
        raise ValueError(f"Bad memory size {text!r}: write bytes or a size such as 12G or 500M") from None
    if not math.isfinite(count) or count <= 0:
        raise ValueError(f"Bad memory size {text!r}: it must be positive")
    return int(count)


def describe(runs: Sequence[RunSpec], cpus: float, gpus: float, memory: int | None) -> str:
    """The ``--dry-run`` report: the grid, every run's command line, and RAM, disk and GPU per run and in total.

    :param runs: the planned runs
    :param cpus: CPUs per run
    :param gpus: GPUs per run
    :param memory: RAM reserved per run (``None``: each run's replay estimate plus :data:`PROCESS_MARGIN`)
    """
    threads = max(1, math.floor(cpus))
    lines = [
        f"{len(runs)} runs: {len({run.env_id for run in runs})} tasks x {len({run.seed for run in runs})} seeds x "
        f"{len({run.variant for run in runs})} variants",
        "",
    ]
    total_ram = total_disk = 0
    for index, run in enumerate(runs, 1):
        ram = memory if memory is not None else run.replay_bytes + PROCESS_MARGIN
        total_ram += ram
        total_disk += run.disk_bytes
        lines.append(
            f"[{index}] {run.key}: {run.n_timesteps} agent steps, RAM {format_bytes(ram)} "
            f"(replay {format_bytes(run.replay_bytes)}), disk {format_bytes(run.disk_bytes)}, "
            f"{cpus:g} CPU, {gpus:g} GPU"
        )
        lines.append(f"    {shlex.join(run.command(threads))}")
    lines += [
        "",
        f"Total: {len(runs)} runs, RAM {format_bytes(total_ram)} if all ran at once, disk "
        f"{format_bytes(total_disk)}, {len(runs) * cpus:g} CPUs and {len(runs) * gpus:g} GPUs for all at once "
        "(Ray runs as many at once as the nodes' CPUs, GPUs and memory hold).",
    ]
    return "\n".join(lines)
