"""Environment ids ``vsimba/<suite>-<task>-v0`` and the paper's 29 tasks (docs/recipe.md, Environment pipeline).

Registering imports no simulator: the entry points are ``"module:function"`` strings that gymnasium
imports when an env is made. The task lists below are written out so that registration stays cheap;
``tests/test_envs.py`` checks them against dm_control's and Meta-World's own lists.
"""

import difflib
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym

from sb3_vsimba.errors import InvalidValueError

NAMESPACE = "vsimba"

#: Simulator steps per agent step (paper, Appendix E: action repeat 2; the rewards are summed).
ACTION_REPEAT = 2

#: dm_control.suite.ALL_TASKS without ``lqr`` (unbounded actions and no time limit: no pixel task).
DMC_TASKS: tuple[tuple[str, str], ...] = (
    ("acrobot", "swingup"), ("acrobot", "swingup_sparse"), ("ball_in_cup", "catch"),
    ("cartpole", "balance"), ("cartpole", "balance_sparse"), ("cartpole", "swingup"),
    ("cartpole", "swingup_sparse"), ("cartpole", "two_poles"), ("cartpole", "three_poles"),
    ("cheetah", "run"), ("dog", "stand"), ("dog", "walk"), ("dog", "trot"), ("dog", "run"),
    ("dog", "fetch"), ("finger", "spin"), ("finger", "turn_easy"), ("finger", "turn_hard"),
    ("fish", "upright"), ("fish", "swim"), ("hopper", "stand"), ("hopper", "hop"),
    ("humanoid", "stand"), ("humanoid", "walk"), ("humanoid", "run"), ("humanoid", "run_pure_state"),
    ("humanoid_CMU", "stand"), ("humanoid_CMU", "walk"), ("humanoid_CMU", "run"),
    ("manipulator", "bring_ball"), ("manipulator", "bring_peg"), ("manipulator", "insert_ball"),
    ("manipulator", "insert_peg"), ("pendulum", "swingup"), ("point_mass", "easy"),
    ("point_mass", "hard"), ("quadruped", "walk"), ("quadruped", "run"), ("quadruped", "escape"),
    ("quadruped", "fetch"), ("reacher", "easy"), ("reacher", "hard"), ("stacker", "stack_2"),
    ("stacker", "stack_4"), ("swimmer", "swimmer6"), ("swimmer", "swimmer15"), ("walker", "stand"),
    ("walker", "walk"), ("walker", "run"),
)  # fmt: skip

#: Short names used by DrQ-v2 and most pixel papers for dm_control tasks with long domain names.
DMC_ALIASES: dict[str, tuple[str, str]] = {"cup-catch": ("ball_in_cup", "catch")}

#: Meta-World v3 task names (``metaworld.ALL_V3_ENVIRONMENTS`` without the ``-v3`` suffix).
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button", "coffee-pull",
    "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock", "door-open", "door-unlock",
    "drawer-close", "drawer-open", "faucet-close", "faucet-open", "hammer", "hand-insert",
    "handle-press-side", "handle-press", "handle-pull-side", "handle-pull", "lever-pull",
    "peg-insert-side", "peg-unplug-side", "pick-out-of-hole", "pick-place", "pick-place-wall",
    "plate-slide-back-side", "plate-slide-back", "plate-slide-side", "plate-slide", "push-back",
    "push", "push-wall", "reach", "reach-wall", "shelf-place", "soccer", "stick-pull", "stick-push",
    "sweep-into", "sweep", "window-close", "window-open",
)  # fmt: skip

#: The Adroit tasks of the paper (gymnasium-robotics ``AdroitHand{Door,Hammer,Pen}-v1``).
ADROIT_TASKS: tuple[str, ...] = ("door", "hammer", "pen")


@dataclass(frozen=True)
class SuiteInfo:
    """What the pipeline needs to know about a benchmark suite.

    :param name: ``"dmc"``, ``"metaworld"`` or ``"adroit"``
    :param env_steps_per_episode: the suite's time limit in simulator steps (before action repeat)
    :param frame_padding: how the frame stack is filled at reset: ``"reset"`` (copies of the reset
        frame) or ``"zeros"``
    :param success_metric: whether the suite is scored by success rate (it reports ``is_success``)
    """

    name: str
    env_steps_per_episode: int
    frame_padding: Literal["reset", "zeros"]
    success_metric: bool

    def episode_length(self, action_repeat: int = ACTION_REPEAT) -> int:
        """Agent steps per episode: the last agent step may end early when the limit falls inside it.

        :param action_repeat: simulator steps per agent step
        :return: the episode length in agent steps
        """
        if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
            raise InvalidValueError(f"action_repeat must be a positive int, got {action_repeat!r}")
        return math.ceil(self.env_steps_per_episode / action_repeat)


#: Each suite's :class:`SuiteInfo`. DMC: 1000 steps, stack padded with the reset frame; Meta-World: 500 steps, zero
#: padded; Adroit: 200 steps, padded with the reset frame (docs/recipe.md, Environment pipeline). The paper leaves
#: Adroit's padding open; this is DrQ-v2's convention, which the Adroit pixel baselines built on DrQ-v2 inherit.
SUITES: dict[str, SuiteInfo] = {
    "dmc": SuiteInfo("dmc", 1000, "reset", False),
    "metaworld": SuiteInfo("metaworld", 500, "zeros", True),
    "adroit": SuiteInfo("adroit", 200, "reset", True),
}

#: The paper's 29 pixel tasks, grouped by benchmark (paper, Appendix E; docs/recipe.md, DeepMind Control Suite,
#: Meta-World and Adroit).
PAPER_TASKS: dict[str, tuple[str, ...]] = {
    "dmc-medium": tuple(
        f"{NAMESPACE}/dmc-{task}-v0"
        for task in (
            "acrobot-swingup",
            "cartpole-swingup_sparse",
            "cheetah-run",
            "finger-turn_easy",
            "finger-turn_hard",
            "hopper-hop",
            "quadruped-run",
            "quadruped-walk",
            "reacher-easy",
            "reacher-hard",
            "walker-run",
        )
    ),
    "dmc-hard": tuple(
        f"{NAMESPACE}/dmc-{task}-v0"
        for task in ("dog-run", "dog-trot", "dog-stand", "dog-walk", "humanoid-run", "humanoid-stand", "humanoid-walk")
    ),
    "metaworld": tuple(
        f"{NAMESPACE}/metaworld-{task}-v0"
        for task in (
            "assembly",
            "disassemble",
            "pick-place-wall",
            "stick-pull",
            "coffee-push-sparse",
            "hammer-sparse",
            "soccer-sparse",
            "sweep-into-sparse",
        )
    ),
    "adroit": tuple(f"{NAMESPACE}/adroit-{task}-sparse-v0" for task in ADROIT_TASKS),
}


def _specs() -> dict[str, tuple[str, str, dict[str, Any]]]:
    """Every V-Simba id with its suite, entry point and fixed kwargs."""
    specs: dict[str, tuple[str, str, dict[str, Any]]] = {}
    dmc_names = {f"{domain}-{task}": (domain, task) for domain, task in DMC_TASKS} | DMC_ALIASES
    for name, (domain, task) in dmc_names.items():
        specs[f"{NAMESPACE}/dmc-{name}-v0"] = (
            "dmc",
            "sb3_vsimba.envs.dmc:make_dmc_env",
            {"domain": domain, "task": task},
        )
    for task in METAWORLD_TASKS:
        for sparse in (False, True):
            env_id = f"{NAMESPACE}/metaworld-{task}{'-sparse' if sparse else ''}-v0"
            specs[env_id] = (
                "metaworld",
                "sb3_vsimba.envs.metaworld:make_metaworld_env",
                {"task": task, "sparse": sparse},
            )
    for task in ADROIT_TASKS:
        for sparse in (False, True):
            env_id = f"{NAMESPACE}/adroit-{task}{'-sparse' if sparse else ''}-v0"
            specs[env_id] = ("adroit", "sb3_vsimba.envs.adroit:make_adroit_env", {"task": task, "sparse": sparse})
    return specs


_SPECS = _specs()

#: All registered V-Simba ids.
ENV_IDS: tuple[str, ...] = tuple(_SPECS)


def unknown_name_error(kind: str, name: str, known: Iterable[str]) -> InvalidValueError:
    """A ``ValueError`` (a user error, :class:`~sb3_vsimba.errors.InvalidValueError`) for an unknown name that lists
    the closest known ones.

    :param kind: what was looked up, e.g. ``"V-Simba env id"``
    :param name: the name given
    :param known: the valid names
    :return: the error, to raise
    """
    known = list(known)
    matches = difflib.get_close_matches(name, known, n=5, cutoff=0.6)
    hint = f" Did you mean: {', '.join(matches)}?" if matches else f" Known: {', '.join(known[:10])}, ..."
    return InvalidValueError(f"Unknown {kind} {name!r}.{hint}")


def suite_info(env_id: str) -> SuiteInfo:
    """The suite a V-Simba id belongs to (episode length, frame padding, success metric).

    :param env_id: a registered ``vsimba/...`` id
    :return: the suite's :class:`SuiteInfo`
    :raises ValueError: naming the closest ids when ``env_id`` is not one
    """
    if env_id not in _SPECS:
        raise unknown_name_error("V-Simba env id", env_id, ENV_IDS)
    return SUITES[_SPECS[env_id][0]]


def register_envs() -> None:
    """Register every V-Simba id with gymnasium (idempotent, imports no simulator)."""
    for env_id, (_, entry_point, kwargs) in _SPECS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, kwargs=kwargs)
