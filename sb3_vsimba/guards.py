"""Run-time guards of :class:`~sb3_vsimba.VSimbaSAC`: the decisions and checks around the paper's update, kept here so
that the algorithm reads as SB3's ``SAC`` does (set-up, ``train()``, the update). The algorithm calls
:class:`VSimbaGuards` at set-up (before and after the networks and the buffer are built), on ``set_env`` and
before and after each ``train()`` call; nothing here runs inside a gradient step.

- The image input normalisation that ``input_normalization="auto"`` names, decided from the observations the model
  trains on, per image key, and decided again on another env (docs/recipe.md, "Input normalisation: paper, port and
  package").
- The blindness check: whether frames that differ give features that differ, per image encoder, on un-augmented
  replay observations, before the first update after set-up, ``load`` or ``set_env`` and every
  :data:`BLINDNESS_CHECK_INTERVAL` updates (docs/guide/diagnostics.md).
- Reward scaling: whether the algorithm scales the rewards, the support bound, where the scaler's return restarts,
  and the refusal of nested normalisers (docs/guide/reward_scaling.md).
- The target-clipping watch and its advice; the stop on non-finite training values; the memory-optimisation checks
  (docs/guide/replay.md, "Which buffer"); 1-step returns for ``Dict`` observations; the discount against the env's
  ``VecReturnScaling``; ``vsimba/`` ids passed as strings.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecNormalize,
    unwrap_vec_wrapper,
)

from sb3_vsimba.diagnostics import blind_pair_fraction
from sb3_vsimba.envs.registration import ENV_IDS
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.policies import CnnPolicy, MultiInputPolicy
from sb3_vsimba.torch_layers import (
    AUTO_IMAGE_INPUT_NORMALIZATION,
    GRAY_BLIND_INPUT_NORMALIZATIONS,
    VSimbaEncoder,
    image_encoders,
)
from sb3_vsimba.vec_env import RewardScaler, VecReturnScaling

#: Updates between two scheduled blindness checks; the first runs before the first update on a new env.
BLINDNESS_CHECK_INTERVAL = 10_000
#: Observations sampled from the replay buffer for a blindness check: every pair of them is compared.
BLINDNESS_PROBES = 32
#: Transitions the replay buffer must hold for the full probe; with fewer, a check compares sampled transitions'
#: observations and next observations (the scheduled check then waits for the full probe).
BLINDNESS_MIN_TRANSITIONS = 16
#: Share of the probe's differing frame pairs that get the same features at or above which the check warns.
BLIND_PAIRS_WARNING = 0.1
#: A pixel is near-gray when its three colour channels lie within this many levels of each other.
NEAR_GRAY_LEVELS = 8
#: Share of near-gray pixels in the newest frames of the first observations at or above which ``"auto"`` does not
#: take the per-pixel channel LayerNorm (the paper's coloured renders have at most half, a gray render all).
NEAR_GRAY_SHARE = 0.99
#: ``train/target_clip_fraction`` is averaged over this many updates before it is compared with the threshold.
TARGET_CLIP_WINDOW = 1_000
#: Share of the projected targets' mass on the edge atoms above which the support is said to clip.
TARGET_CLIP_WARNING = 0.1


def warn_on_paper_env_id(env: Any) -> None:
    """Warn when ``env`` is a ``vsimba/`` id: SB3 would ``gym.make`` it as it is, single frames and raw rewards.

    :param env: what ``VSimbaSAC`` was given as its env
    """
    if isinstance(env, str) and env.startswith("vsimba/"):
        warnings.warn(
            f"VSimbaSAC got the env id {env!r}: SB3 builds it without the paper's frame stack (3) and reward "
            "scaling, and gamma stays as passed. For the paper's recipe use `venv, gamma = "
            f"make_vsimba_env({env!r})` and `VSimbaSAC(policy, venv, gamma=gamma)`.",
            stacklevel=3,
        )


def describe_envs(env: VecEnv) -> list[tuple[str | None, str]]:
    """Per env of the VecEnv its registered id (``None``: none) and its gym wrappers and env class, outermost first
    (``"TimeLimit<OrderEnforcing<CartPoleEnv"``).

    Read from each env's ``str()``, ``"<Wrapper<...<EnvClass<id>>...>"`` (gymnasium's), in this process for a
    ``DummyVecEnv`` and in the workers for a ``SubprocVecEnv``, so that both give the same description. Not from the
    envs' ``spec``: a wrapper's ``spec`` is a deep copy, and the one a ``TransformReward(env, lambda r: ...)`` records
    cannot be pickled across a worker's pipe, which ends the worker.

    :param env: the model's VecEnv
    """
    base = env.unwrapped
    texts = [str(e) for e in base.envs] if isinstance(base, DummyVecEnv) else env.env_method("__str__")
    described = []
    for text in texts:
        parts = text.strip("<>").split("<")
        if len(parts) >= 2 and not parts[-1].endswith(" instance"):
            described.append((parts[-1], "<".join(parts[:-1])))
        else:  # an env without a spec: "<EnvClass instance>"
            described.append((None, "<".join([*parts[:-1], parts[-1].removesuffix(" instance")])))
    return described


def uses_paper_envs(env: VecEnv | None) -> bool:
    """Whether every env of the VecEnv is one of the package's ``vsimba/`` envs (the paper's suites).

    :param env: the model's VecEnv
    """
    return env is not None and all(env_id in ENV_IDS for env_id, _ in describe_envs(env))


def frame_stack_size(env: VecEnv | None) -> int | None:
    """Frames per observation when the env stacks them with SB3's ``VecFrameStack`` (or a subclass), else ``None``.

    :param env: the model's VecEnv
    """
    stacker = None if env is None else unwrap_vec_wrapper(env, VecFrameStack)
    return None if stacker is None else stacker.stacked_obs.n_stack


def image_spaces(observation_space: spaces.Space) -> dict[str, spaces.Box]:
    """The image spaces of an observation space by key, ``""`` for a plain image space."""
    if isinstance(observation_space, spaces.Dict):
        return {k: s for k, s in observation_space.spaces.items() if is_image_space(s, normalized_image=True)}
    return {"": observation_space} if is_image_space(observation_space, normalized_image=True) else {}  # type: ignore[dict-item]


def channels_per_frame(space: spaces.Box, n_stack: int | None) -> int:
    """Channels of one frame of a channel-first image observation stacked ``n_stack`` times (frame-major)."""
    channels = int(space.shape[0])
    return channels // n_stack if n_stack and channels % n_stack == 0 else channels


def near_gray_share(frames: th.Tensor, per_frame: int) -> float | None:
    """Share of the pixels of the newest frame of each observation whose three colour channels lie within
    :data:`NEAR_GRAY_LEVELS` of each other (``None`` unless a frame has a multiple of three channels). ``3 k``
    channels per frame (a stack that ``VecFrameStack`` did not make, e.g. a gym wrapper's) are judged on their last
    three, the newest colour frame where ``VecFrameStack`` also keeps it.

    :param frames: ``(B, C, H, W)`` observations, uint8 or scaled to [0, 1]
    :param per_frame: channels per frame
    """
    if per_frame % 3:
        return None
    newest = frames[:, -3:].float() * (255.0 if frames.dtype != th.uint8 else 1.0)
    spread = newest.amax(dim=1) - newest.amin(dim=1)
    return float((spread <= NEAR_GRAY_LEVELS).float().mean())


def still_frames(frames: th.Tensor, per_frame: int) -> th.Tensor:
    """Each observation's newest frame repeated over its stack: what a frame stack holds when nothing moves."""
    return frames[:, -per_frame:].repeat(1, frames.shape[1] // per_frame, 1, 1)


class EnvFacts:
    """What the guards read of the model's env (whether every env is a ``vsimba/`` env, and :func:`env_signature`),
    read once per env: :func:`describe_envs` talks to ``SubprocVecEnv`` workers, which may be stepping
    while ``train()`` runs (``overlap_env``). ``VSimbaGuards`` reads them at set-up and on ``set_env``.

    :param model: the algorithm
    """

    def __init__(self, model: SAC):
        self.model = model
        self._env: Any = None
        self._paper, self._signature = False, None

    def refresh(self) -> None:
        env = self.model.env
        if env is not self._env:
            self._env, self._paper, self._signature = env, uses_paper_envs(env), env_signature(env)

    @property
    def paper_envs(self) -> bool:
        """Whether every env is one of the package's ``vsimba/`` envs."""
        self.refresh()
        return self._paper

    @property
    def signature(self) -> str | None:
        """:func:`env_signature` of the env."""
        self.refresh()
        return self._signature


def _named(mode: Any, key: str) -> str:
    return f"{mode!r}" + (f" on image key {key!r}" if key else "")


class InputNormalizationChoice:
    """What ``input_normalization="auto"`` names for an image policy (``CnnPolicy``, ``MultiInputPolicy``), per image
    key: the per-pixel channel LayerNorm of the paper's port (``"channel"``) on the paper's envs whose frames are
    colour (three channels per frame, and the first frames the model trains on not near-gray), so that the paper's
    runs compute what they computed; the LayerNorm over the whole frame, which keeps brightness
    (:data:`~sb3_vsimba.torch_layers.AUTO_IMAGE_INPUT_NORMALIZATION`), everywhere else.

    The choice is written into ``policy_kwargs`` (saved with the model) and ``model._input_normalization_reason``
    says why (``None`` for a choice the user named). A model keeps its choice on another env (``set_env``, ``load``):
    its weights were trained through it. Where that choice, made by ``"auto"``, would be blind there (a per-pixel
    LayerNorm on single-channel or near-gray frames), it is decided again, switched in place (the two choices share
    their parameters) and a warning says so. A choice the user named is kept: :class:`BlindnessCheck` warns where it
    cannot see.

    :param model: the algorithm
    """

    def __init__(self, model: SAC, env: EnvFacts):
        self.model, self.env = model, env

    def applies(self) -> bool:
        """Whether the policy has V-Simba image encoders, whose input normalisation ``"auto"`` leaves to the env (and
        the observations have images: otherwise the encoder refuses them, or the ``Dict`` has none)."""
        policy_class = self.model.policy_class
        if not (isinstance(policy_class, type) and issubclass(policy_class, (CnnPolicy, MultiInputPolicy))):
            return False
        space = getattr(self.model, "observation_space", None)  # none yet while load() builds the model
        return space is not None and bool(image_spaces(space))

    def _modes(self) -> dict[str, Any]:
        value = self.model.policy_kwargs["input_normalization"]
        keys = image_spaces(self.model.observation_space)
        return dict(value) if isinstance(value, dict) else dict.fromkeys(keys, value)

    def _store(self, modes: dict[str, Any]) -> Any:
        """Write per-key modes into ``policy_kwargs``: one value when every key has it, else the dict."""
        values = set(modes.values())
        value = values.pop() if len(values) == 1 else modes
        self.model.policy_kwargs["input_normalization"] = value
        return value

    def _auto(self, key: str, space: spaces.Box) -> tuple[str, str]:
        """``"auto"``'s choice for one image key from the env and the frames' channels, and why."""
        env = self.model.env
        n_stack = frame_stack_size(env)
        per_frame = channels_per_frame(space, n_stack)
        colour = per_frame == 3 if n_stack else space.shape[0] % 3 == 0
        if not self.env.paper_envs:
            return AUTO_IMAGE_INPUT_NORMALIZATION, (
                "not one of the paper's envs: the LayerNorm over the whole frame, which keeps brightness (a per-pixel "
                "channel LayerNorm maps gray, white and black pixels, and single-channel images, to one value)"
            )
        if not colour:
            return AUTO_IMAGE_INPUT_NORMALIZATION, (
                f"the paper's envs, but {per_frame}-channel frames, which a per-pixel channel LayerNorm maps to one "
                "value: the LayerNorm over the whole frame, which keeps brightness"
            )
        return (
            "channel",
            "the paper's envs (vsimba/ ids) with colour frames: the per-pixel channel LayerNorm of the port",
        )

    def _blind_by_channels(self, mode: Any, space: spaces.Box) -> str | None:
        """Why ``mode`` would be blind on this env's frames judged by their channels, or ``None``."""
        per_frame = channels_per_frame(space, frame_stack_size(self.model.env))
        if mode in GRAY_BLIND_INPUT_NORMALIZATIONS and per_frame == 1:
            return "every pixel of single-channel frames"
        return None

    def decide(self) -> None:
        """At set-up, before the policy is built: resolve ``"auto"``, or keep a loaded model's choice unless it would
        be blind on this env; say what was decided at ``verbose >= 1``."""
        model = self.model
        if not self.applies():
            return
        kwargs = model.policy_kwargs
        said = model._input_normalization_reason
        if "input_normalization" not in kwargs:
            # Saved before the input normalisation was a choice: those models used the channel LayerNorm.
            self._store(dict.fromkeys(image_spaces(model.observation_space), "channel"))
            model._input_normalization_reason = said = "a model saved before the choice existed used it"
        value = kwargs["input_normalization"]
        if isinstance(value, dict) and "auto" in value.values():
            raise InvalidValueError(
                f"input_normalization={value!r}: 'auto' decides for every image key or for none. Pass "
                "input_normalization='auto', or name a normalisation for each image key."
            )
        if value == "auto":
            chosen = {key: self._auto(key, space) for key, space in image_spaces(model.observation_space).items()}
            self._store({key: mode for key, (mode, _) in chosen.items()})
            model._input_normalization_reason = said = "; ".join(
                dict.fromkeys((f"{key}: " if len(chosen) > 1 else "") + why for key, (_, why) in chosen.items())
            )
        elif said is not None:  # a loaded model's choice, made by "auto" for the env it was saved with
            said = f"kept from the saved model, whose weights were trained through it: {said}"
            if self.revisit(built=False):
                said = model._input_normalization_reason
        if said is not None and model.verbose >= 1:
            print(
                f"VSimbaSAC: image input normalisation {kwargs['input_normalization']!r} ({said}); "
                "set policy_kwargs=dict(input_normalization=...) to choose."
            )

    def revisit(self, built: bool = True, frames: dict[str, th.Tensor] | None = None) -> bool:
        """Check a choice that ``"auto"`` made against this env (and its first ``frames`` per image key, when given):
        where it would be blind it becomes ``"auto"``'s choice for this env, in place when the policy is ``built``,
        with a warning. A choice the user named is left to the blindness check.

        :param built: the policy exists (``set_env``, the first ``train()``), else it is about to be built
        :param frames: un-augmented observations by image key (``""`` for a plain image)
        :return: whether the choice changed
        """
        model = self.model
        if not self.applies() or model.env is None or model._input_normalization_reason is None:
            return False
        modes = self._modes()
        spaces_ = image_spaces(model.observation_space)
        switched = {}
        for key, mode in modes.items():
            blind = self._blind_by_channels(mode, spaces_[key])
            if blind is None and frames is not None and key in frames and mode in GRAY_BLIND_INPUT_NORMALIZATIONS:
                per_frame = channels_per_frame(spaces_[key], frame_stack_size(model.env))
                share = near_gray_share(frames[key], per_frame)
                if share is not None and share >= NEAR_GRAY_SHARE:
                    blind = f"the near-gray pixels of these frames ({100 * share:.1f}% of their pixels)"
            if blind is None:
                continue
            new, why = self._auto(key, spaces_[key])
            if new == mode:
                new, why = AUTO_IMAGE_INPUT_NORMALIZATION, "the LayerNorm over the whole frame, which keeps brightness"
            switched[key] = new
            trained = " Its weights were trained through the old one and adapt from there." if model._n_updates else ""
            warnings.warn(
                f"VSimbaSAC: the image input normalisation {_named(mode, key)}, chosen by input_normalization='auto' "
                f"({model._input_normalization_reason}), maps {blind} to one value: decided again for this env, "
                f"{new!r} ({why}).{trained}",
                stacklevel=4,
            )
            model._input_normalization_reason = f"decided again for this env: {why}"
        if not switched:
            return False
        value = self._store({**modes, **switched})
        if built:
            model.policy.switch_input_normalization(value)
            if model._captured is not None:
                model._captured.modules_replaced()
        return True


def env_signature(env: VecEnv | None) -> str | None:
    """What the blindness check's schedule was made for, saved with the model: per env its registered id and gym
    wrappers (:func:`describe_envs`: the chain of wrapper classes and the env's class, read at set-up), and the frame
    stack.
    A model loaded onto envs with another signature checks on a new schedule; one resumed on its own envs keeps its
    schedule, so its logs are those of the run it continues. Either checks the frames before its first update after
    the load (:class:`VSimbaGuards`), which no signature can replace: a wrapper of the VecEnv, or an env's own
    options, may change the frames too."""
    if env is None:
        return None
    parts = [f"{env_id}:{chain}" for env_id, chain in describe_envs(env)]
    return f"{','.join(parts)};stack={frame_stack_size(env)}"


def stored_transitions(model: SAC) -> int:
    """Transitions the model's replay buffer holds."""
    buffer = model.replay_buffer
    return 0 if buffer is None else buffer.size() * buffer.n_envs


def _current_frames(model: SAC) -> dict[str, th.Tensor] | None:
    """The observations the envs gave last, as the replay buffer stores them (before a ``VecNormalize``): the frames
    of the current env, whatever the buffer still holds of the env before a ``set_env``. ``None`` before the first
    reset."""
    obs = model._last_original_obs if model._vec_normalize_env is not None else model._last_obs
    if obs is None:
        return None
    if isinstance(obs, dict):
        return {key: th.as_tensor(value) for key, value in obs.items()}
    return {"": th.as_tensor(obs)}


def _probe_observations(model: SAC) -> tuple[th.Tensor | dict[str, th.Tensor], bool] | None:
    """:data:`BLINDNESS_PROBES` un-augmented observations sampled from the replay buffer as ``train()`` sees them,
    and whether that is the full probe. While the buffer holds fewer than :data:`BLINDNESS_MIN_TRANSITIONS` (the first
    updates of a model loaded onto a new env, or a small ``learning_starts``) half as many sampled transitions give
    their observations and next observations: the frames there are (one stored transition has two). ``None`` for an
    empty buffer. NumPy's global RNG, which the buffers sample from, is left as it was, so training draws the same
    batches with and without the check."""
    stored = stored_transitions(model)
    if stored == 0:
        return None
    full = stored >= BLINDNESS_MIN_TRANSITIONS
    state = np.random.get_state()
    try:
        samples = model.replay_buffer.sample(  # type: ignore[union-attr]
            BLINDNESS_PROBES if full else BLINDNESS_PROBES // 2, env=model._sampling_env()
        )
    finally:
        np.random.set_state(state)
    if full:
        return samples.observations, True  # type: ignore[return-value]
    obs, next_obs = samples.observations, samples.next_observations
    if isinstance(obs, dict):
        return {key: th.cat([obs[key], next_obs[key]]) for key in obs}, False  # type: ignore[index]
    return th.cat([obs, next_obs]), False  # type: ignore[list-item]


class BlindnessCheck:
    """Whether frames that differ give features that differ
    (:func:`~sb3_vsimba.diagnostics.blind_pair_fraction`), per image encoder, on un-augmented observations from the
    replay buffer: as they are, and, for frame stacks, as stills (each observation's newest frame repeated over its
    stack, so that motion between the frames cannot stand in for their content). Run outside the gradient steps; its
    figures are read with one host synchronisation per check.

    When it runs (:class:`VSimbaGuards`): before the first update after set-up, ``load`` or ``set_env``, on the
    observations the buffer holds then, and on its schedule: on a new env (another :func:`env_signature`) once the
    buffer holds :data:`BLINDNESS_MIN_TRANSITIONS`, then every :data:`BLINDNESS_CHECK_INTERVAL` updates. The schedule
    (``model._blindness_next_update``, and ``model._blindness_env``, the signature it was made for) is saved with the
    model, so a run resumed on its own envs continues it. Scheduled checks log ``train/blind_pairs``
    (``train/blind_pairs/<key>`` per image key of ``Dict`` observations), so that a resumed run logs what the
    uninterrupted one logs; every check warns at :data:`BLIND_PAIRS_WARNING` or more, naming the encoder, the figure
    and the fix, once per encoder and env.

    :param model: the algorithm
    """

    def __init__(self, model: SAC, env: EnvFacts):
        self.model, self.env = model, env
        self.warned: set[str] = set()
        model._blindness_next_update, model._blindness_env = 0, None

    def reset(self) -> None:
        """A new schedule, for a new env (``set_env``)."""
        self.model._blindness_env = None
        self.warned.clear()

    def due(self) -> bool:
        """Whether the schedule calls for a check: on a new env, or at the next check point."""
        model = self.model
        return model._blindness_env != self.env.signature or model._n_updates >= model._blindness_next_update

    def _encoders(self) -> dict[str, Any]:
        extractor = self.model.critic.features_extractor
        encoders = image_encoders(extractor)
        if not encoders and image_spaces(self.model.observation_space).keys() == {""}:
            encoders = {"": extractor}  # another policy's image encoder (DrQ-v2's, IMPALA's)
        return encoders

    def _modes(self) -> dict[str, bool | str]:
        """Each V-Simba image encoder's input normalisation by key, as ``input_normalization`` names it."""
        encoders = image_encoders(self.model.critic.features_extractor)
        return {key: False if e.input_normalization is None else e.input_normalization for key, e in encoders.items()}

    def run(self, observations: th.Tensor | dict[str, th.Tensor], scheduled: bool, full: bool) -> bool:
        """Measure, warn, and for a scheduled check log; a scheduled check on the full probe sets the next check
        point.

        :param observations: the probe (:func:`_probe_observations`)
        :param scheduled: the schedule called for it (:meth:`due`)
        :param full: the probe has :data:`BLINDNESS_PROBES` sampled observations
        :return: whether every encoder was judged (its probe had frames that differ)
        """
        model = self.model
        if scheduled and full:
            model._blindness_next_update = model._n_updates + BLINDNESS_CHECK_INTERVAL
            model._blindness_env = self.env.signature
        n_stack = frame_stack_size(model.env)
        spaces_ = image_spaces(model.observation_space)
        rows: list[tuple[str, str, str]] = []
        figures: list[th.Tensor] = []
        with th.no_grad():
            for key, encoder in self._encoders().items():
                frames = observations[key] if key else observations
                per_frame = channels_per_frame(spaces_[key], n_stack)
                probes = {"the sampled observations": frames}
                if n_stack and n_stack > 1 and per_frame < frames.shape[1]:
                    probes["still frames (each observation's newest frame repeated over the stack)"] = still_frames(
                        frames, per_frame
                    )
                for name, probe in probes.items():
                    if isinstance(encoder, VSimbaEncoder):
                        features = encoder(probe)
                        figures.extend(blind_pair_fraction(probe, encoder.normalized_input(probe))[:1])
                        rows.append((key, name, "input"))
                    else:
                        features = model.critic.extract_features(probe, encoder)
                    figures.extend(blind_pair_fraction(probe, features))
                    rows.extend([(key, name, "features"), (key, name, "pairs")])
        if not figures:
            return True
        values = th.stack(figures).cpu().tolist()  # the check's one host synchronisation
        results: dict[str, dict[str, dict[str, float]]] = {}
        for (key, name, what), value in zip(rows, values, strict=True):
            results.setdefault(key, {}).setdefault(name, {})[what] = value
        return all([self._report(key, by_probe, scheduled, full) for key, by_probe in results.items()])

    def _report(self, key: str, by_probe: dict[str, dict[str, float]], log: bool, full: bool) -> bool:
        """Log (``log``) and warn for one encoder; whether it was judged. Frames that never differ are named on the
        full probe only: a few first transitions may well show one frame."""
        model = self.model
        judged = {name: r for name, r in by_probe.items() if r["pairs"] > 0}
        where = f"image key {key!r}'s encoder" if key else "the image encoder"
        if not judged:
            if full and key + "/same" not in self.warned:
                self.warned.add(key + "/same")
                warnings.warn(
                    f"VSimbaSAC: the {BLINDNESS_PROBES} observations sampled from the replay buffer for the blindness "
                    f"check of {where} (at env step {model.num_timesteps}) are all the same frame: the observations "
                    "do not change with the state. Check the render (camera, size) or the observation keys.",
                    stacklevel=4,
                )
            return False
        name, worst = max(judged.items(), key=lambda item: item[1]["features"])
        if log:
            model.logger.record("train/blind_pairs" + (f"/{key}" if key else ""), worst["features"])
        if worst["features"] < BLIND_PAIRS_WARNING or key in self.warned:
            return True
        self.warned.add(key)
        encoder = self._encoders()[key]
        mode = getattr(encoder, "input_normalization", None)
        if worst.get("input", 0.0) >= BLIND_PAIRS_WARNING and mode in GRAY_BLIND_INPUT_NORMALIZATIONS:
            # A dict must name every image key (per_key_input_normalization): the others keep their modes.
            value = {**self._modes(), key: "frame"} if key else "frame"
            fix = (
                f"The cause is its input normalisation {mode!r}, a per-pixel LayerNorm that maps every pixel whose "
                "channels are equal (gray, white, black, single-channel frames) to one value: pass "
                f"policy_kwargs=dict(input_normalization={value!r}) ('frame' or 'shift-l2' keep brightness; a dict "
                "names one per image key; docs/recipe.md, Encoder)."
            )
        elif worst.get("input", 0.0) >= BLIND_PAIRS_WARNING:
            fix = "Its input normalisation already maps them together: choose another input_normalization."
        else:
            fix = (
                "Its input normalisation tells them apart, so the layers after it map them together (collapsed "
                "features: DiagnosticsCallback's dormant ratio and feature diversity show it); a lower learning rate "
                "or a fresh run are the usual fixes."
            )
        warnings.warn(
            f"VSimbaSAC: {where} gives the same features to {100 * worst['features']:.0f}% of the pairs of frames that "
            f"differ (train/blind_pairs{f'/{key}' if key else ''} = {worst['features']:.3g}, on {name}, at env step "
            f"{model.num_timesteps}, before update {model._n_updates + 1}): the agent cannot tell them apart. {fix}",
            stacklevel=4,
        )
        return True


def support_bound(model: SAC) -> float:
    """How far the scaled returns may reach: the smaller distance from 0 to a bound of the critic's support (a
    one-sided support, e.g. ``v_max=0`` for all-negative rewards, uses its other bound); 5 for a scalar critic.

    :param model: the algorithm, its policy built
    :raises InvalidValueError: for a categorical support without 0
    """
    q_networks = model.critic.q_networks
    support = getattr(q_networks, "support", None)
    if support is None or not q_networks.categorical:
        return 5.0
    v_min, v_max = float(support[0]), float(support[-1])
    if not v_min <= 0.0 <= v_max or v_min == v_max:
        raise InvalidValueError(
            f"The critic's support [{v_min:g}, {v_max:g}] does not contain 0, so no reward scale fits returns "
            "into it: choose v_min <= 0 <= v_max in policy_kwargs, or turn the scaling off (reward_scaling=False)."
        )
    return min(abs(v) for v in (v_min, v_max) if v != 0.0)


def refuse_nested_reward_normalization(model: SAC) -> None:
    """SB3 reads raw rewards and observations from the outermost ``VecNormalize`` only (``get_original_reward``,
    ``get_original_obs``). One that normalises rewards below it hands already-scaled rewards to the replay buffer,
    refused when they are scaled again at sampling (by the outermost one or by the algorithm; with
    ``reward_scaling=False`` and an outermost one that leaves rewards alone they are scaled once, as in SB3's SAC).
    One that normalises observations below it hands the buffer observations normalised with the statistics of
    their collection, never normalised again: always refused.

    :param model: the algorithm, with its env
    """
    env = model.env
    outer = model._vec_normalize_env
    scaled_again = bool(outer is not None and outer.norm_reward) or model.reward_scaling is not False
    while isinstance(env, VecEnvWrapper):
        if isinstance(env, VecNormalize) and env is not outer and env.norm_reward and scaled_again:
            raise InvalidValueError(
                f"The env has a {type(env).__name__} with norm_reward=True below its outermost "
                f"{type(outer).__name__}: its rewards would be scaled twice. Keep one VecNormalize that "
                "normalises rewards, outermost (make_vsimba_env puts VecReturnScaling there), or pass "
                "reward_scaling=False with an outermost VecNormalize that does not normalise rewards."
            )
        if isinstance(env, VecNormalize) and env is not outer and env.norm_obs:
            raise InvalidValueError(
                f"The env has a {type(env).__name__} with norm_obs=True below its outermost "
                f"{type(outer).__name__}: the replay buffer would store observations normalised with the "
                "statistics of their collection, never normalised again at sampling. Make the VecNormalize with "
                "norm_obs=True (and norm_reward=False) the outermost wrapper, without VecReturnScaling, and keep "
                "reward_scaling='auto': the algorithm then scales the rewards."
            )
        env = env.venv


def bootstraps_time_limits(model: SAC) -> bool:
    """Whether the TD target bootstraps through time-limit truncations: the replay buffer's
    ``handle_timeout_termination`` (SB3's default ``True``)."""
    return bool(getattr(model.replay_buffer, "handle_timeout_termination", True))


def scaler_restart_rule(model: SAC) -> tuple[bool, str]:
    """Where the algorithm's scaler restarts its return G (:class:`~sb3_vsimba.vec_env.RewardScaler`'s
    ``restart_on_truncation``), and why: G measures the horizon the critic learns.

    :param model: the algorithm, its replay buffer built
    :return: restart at time limits too, and the reason
    """
    if not bootstraps_time_limits(model):
        return True, "handle_timeout_termination=False: the TD target stops at time limits, so G restarts there"
    if model.guards.env.paper_envs:
        return True, "the paper's envs: G restarts at every episode end, as in the paper"
    return False, "G carries through time limits, as the TD target bootstraps through them"


def configure_reward_scaling(model: SAC) -> None:
    """Decide, for the current env, whether the algorithm scales the rewards (``reward_scaling``) and where its
    return restarts, keeping the statistics of a loaded model; at ``verbose >= 1`` say what was decided.

    :param model: the algorithm, its policy and buffer built
    """
    if model.env is None:
        return  # loaded without an env: decided by set_env()
    vec_normalize = model._vec_normalize_env
    env_scales = vec_normalize is not None and bool(vec_normalize.norm_reward)
    refuse_nested_reward_normalization(model)
    wanted = model.reward_scaling is True or (model.reward_scaling == "auto" and not env_scales)
    if not wanted:
        if model.reward_scaler is not None:
            warnings.warn(
                f"This model scaled its rewards itself (scale {model.reward_scaler.reward_scale:.4g}); with "
                f"reward_scaling={model.reward_scaling!r} and this env "
                f"({type(vec_normalize).__name__ if env_scales else 'raw rewards'}) it no longer does.",
                stacklevel=4,
            )
        model.reward_scaler = None
        if (
            isinstance(vec_normalize, VecReturnScaling)
            and vec_normalize.norm_reward
            and not vec_normalize.restart_on_truncation
            and not bootstraps_time_limits(model)
        ):
            raise InvalidValueError(
                "The env's VecReturnScaling(restart_on_truncation=False) carries its return through time limits, but "
                "replay_buffer_kwargs=dict(handle_timeout_termination=False) makes the TD target stop at them: the "
                "scale would measure a longer horizon than the critic learns. Pass restart_on_truncation=True (the "
                "default) to VecReturnScaling, or drop handle_timeout_termination=False."
            )
        if model.verbose >= 1:
            reason = (
                f"the env's {type(vec_normalize).__name__} normalises rewards"
                if env_scales
                else "reward_scaling=False: rewards stay raw"
            )
            print(f"VSimbaSAC: no reward scaling by the algorithm ({reason}).")
        return
    restart, why = scaler_restart_rule(model)
    scaler = model.reward_scaler
    if scaler is None:
        model.reward_scaler = scaler = RewardScaler(
            model.n_envs, model.gamma, support_bound=support_bound(model), restart_on_truncation=restart
        )
    else:
        scaler.set_num_envs(model.n_envs)
        if scaler.restart_on_truncation != restart and model.verbose >= 1:
            print(
                f"VSimbaSAC: the loaded reward scaler keeps its statistics (scale {scaler.reward_scale:.4g}); its "
                f"return now {'restarts' if restart else 'carries through'} at time limits ({why})."
            )
        scaler.restart_on_truncation = restart
    if model.verbose >= 1:
        print(
            f"VSimbaSAC: scaling rewards by the return-variance scale (gamma={scaler.gamma}, support bound "
            f"{scaler.support_bound}; {why}) at sampling time"
            + (f", instead of the env's {type(vec_normalize).__name__}" if env_scales else "")
            + "; reward_scaling=False turns it off."
        )


def warn_on_discount_mismatch(model: SAC) -> None:
    """Warn when the env's ``VecReturnScaling`` discounts its return with another ``gamma`` than the algorithm's."""
    scaling = model._vec_normalize_env
    if isinstance(scaling, VecReturnScaling) and not np.isclose(scaling.gamma, model.gamma):
        warnings.warn(
            f"VSimbaSAC(gamma={model.gamma}) but the env's VecReturnScaling discounts returns with "
            f"gamma={scaling.gamma} (the paper uses one discount for both, heuristic_discount of the episode "
            "length): pass `gamma=gamma` from `venv, gamma = make_vsimba_env(...)`.",
            stacklevel=4,
        )


def fall_back_to_one_step_returns(model: SAC) -> None:
    """``Dict`` observations without a buffer class get 1-step returns, with a warning: SB3 has no n-step replay
    buffer for them.

    :param model: the algorithm, before its buffer is built
    """
    if isinstance(model.observation_space, spaces.Dict) and model.replay_buffer_class is None and model.n_steps > 1:
        warnings.warn(
            f"SB3 has no n-step replay buffer for Dict observations: using 1-step returns instead of "
            f"n_steps={model.n_steps}.",
            stacklevel=4,
        )
        model.n_steps = 1


def check_memory_optimization(model: SAC, n_stack: int | None) -> None:
    """Keep time-limit bootstrapping under ``optimize_memory_usage`` where the buffer can, and refuse the flag with
    a message that names the fix where it cannot (docs/guide/replay.md, "Which buffer").

    SB3's memory-saving buffers cannot tell a truncated episode's last observation from the next episode's first,
    hence SB3's rule that the flag needs ``handle_timeout_termination=False``: time-limit truncations then end
    episodes without bootstrapping. Frame stacks get :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer`, which
    stores every frame once and handles time limits itself, so that rule's ``handle_timeout_termination=False``
    is dropped there (with a warning): every DMC episode ends at its time limit and would otherwise never
    bootstrap.

    :param model: the algorithm, before its buffer is built
    :param n_stack: frames per observation of a ``VecFrameStack`` of images, else ``None``
    """
    if not model.optimize_memory_usage or model.replay_buffer_class is not None:
        return  # an explicit buffer class gets SB3's behaviour
    kwargs = model.replay_buffer_kwargs
    if n_stack is not None:
        if not kwargs.get("handle_timeout_termination", True):
            warnings.warn(
                "optimize_memory_usage=True on frame-stacked images: FrameStackReplayBuffer stores every frame "
                "once and handles time limits itself, so replay_buffer_kwargs' handle_timeout_termination=False "
                "(SB3's rule for its memory-saving buffer) is dropped and time-limit truncations bootstrap. To "
                "treat them as terminations, pass handle_timeout_termination=False without optimize_memory_usage.",
                stacklevel=4,
            )
            model.replay_buffer_kwargs = {k: v for k, v in kwargs.items() if k != "handle_timeout_termination"}
        return
    if isinstance(model.observation_space, spaces.Dict):
        raise InvalidValueError(
            "optimize_memory_usage=True: SB3's DictReplayBuffer, the buffer of Dict observations, does not support "
            "it. Pass optimize_memory_usage=False."
        )
    if kwargs.get("handle_timeout_termination", True):
        raise InvalidValueError(
            "optimize_memory_usage=True stores each observation once, and that buffer (SB3's ReplayBuffer variant) "
            "cannot tell a time-limit truncation from the next episode's start. As in SB3, pass "
            "replay_buffer_kwargs=dict(handle_timeout_termination=False) with it (time-limit truncations then end "
            "episodes without bootstrapping), or keep optimize_memory_usage=False (truncations bootstrap); "
            "frame-stacked images (VecFrameStack) keep bootstrapping either way."
        )


class TargetClipWatch:
    """Warn once when the projected TD targets' mass on the support's edge atoms (``train/target_clip_fraction``)
    averages above :data:`TARGET_CLIP_WARNING` over :data:`TARGET_CLIP_WINDOW` updates: the returns then lie outside
    the support and the categorical critic learns little. The advice names what scales the rewards.

    :param model: the algorithm
    """

    def __init__(self, model: SAC):
        self.model = model
        self.window = (0.0, 0)
        self.warned = False

    def observe(self, fraction: float, gradient_steps: int) -> None:
        """Add one ``train()`` call's mean fraction.

        :param fraction: the call's mean ``train/target_clip_fraction``
        :param gradient_steps: its gradient steps
        """
        total, count = self.window
        total, count = total + fraction * gradient_steps, count + gradient_steps
        if count < TARGET_CLIP_WINDOW:
            self.window = (total, count)
            return
        self.window = (0.0, 0)
        if self.warned or total / count <= TARGET_CLIP_WARNING:
            return
        self.warned = True
        model = self.model
        support = model.critic.q_networks.support
        warnings.warn(
            f"The critic's TD targets put {100 * total / count:.1f}% of their probability mass on the edge atoms of "
            f"the support [{support[0].item():g}, {support[-1].item():g}] over the last {count} updates (at env step "
            f"{model.num_timesteps}; train/target_clip_fraction): the returns exceed the support, so the critic "
            f"cannot tell values apart. {self.advice()}",
            stacklevel=4,
        )

    def advice(self) -> str:
        """What scales the rewards now, and the fixes that fit that case (docs/guide/reward_scaling.md)."""
        model = self.model
        widen = "widen the support (policy_kwargs=dict(v_min=..., v_max=...))"
        vec_normalize = model._vec_normalize_env
        if model.reward_scaler is not None:
            scaler: RewardScaler | VecReturnScaling = model.reward_scaler
            who = "the algorithm (reward_scaling)"
        elif isinstance(vec_normalize, VecReturnScaling) and vec_normalize.norm_reward:
            scaler, who = vec_normalize, "the env's VecReturnScaling"
        elif vec_normalize is not None and vec_normalize.norm_reward:
            return (
                f"Here the env's {type(vec_normalize).__name__} normalises rewards by the return's standard deviation "
                "alone, which does not bound the returns. Fixes: VecReturnScaling instead (make_vsimba_env), or "
                f"reward_scaling=True, or {widen}."
            )
        else:
            return (
                f"Here nothing scales the rewards (reward_scaling={model.reward_scaling!r}). Fixes: turn reward "
                f"scaling on (reward_scaling='auto' or True, or make_vsimba_env), or {widen}."
            )
        advice = f"Here {who} scales rewards already (scale {scaler.reward_scale:.4g}). Fixes: "
        if scaler.restart_on_truncation and bootstraps_time_limits(model):
            advice += (
                "if episodes end at a time limit, its return restarts there while the TD target bootstraps through "
                "it, so short time-limited episodes under-measure the horizon: carry it through truncations "
                "(VecReturnScaling(restart_on_truncation=False), or the algorithm's scaling on an env that is not "
                "one of the paper's); "
            )
        return advice + f"check that gamma is the scaling's gamma; or {widen}."


def raise_non_finite(model: SAC, means: dict[str, float]) -> None:
    """Stop training on a non-finite logged value, naming it and the parameter groups that went non-finite.

    :param model: the algorithm
    :param means: a ``train()`` call's mean of each logged scalar
    :raises FloatingPointError: when one is not finite
    """
    what = [key for key, value in means.items() if not np.isfinite(value)]
    if not what:
        return
    groups = {
        "encoder": model.critic.features_extractor.parameters(),
        "actor": model.policy.actor_parameters(),
        "critic": model.critic.q_networks.parameters(),
        "critic_target": model.critic_target.parameters(),
    }
    if model.log_ent_coef is not None:
        groups["log_ent_coef"] = [model.log_ent_coef]
    bad_params = [name for name, params in groups.items() if not all(th.isfinite(p).all() for p in params)]
    raise FloatingPointError(
        f"Non-finite training values at update {model._n_updates} (env step {model.num_timesteps}): "
        f"{', '.join(what)}; non-finite parameters in: {', '.join(bad_params) or 'none'}. "
        "Check the rewards and observations (sb3_vsimba's reward scaling, VecCheckNan) and the learning rate."
    )


class VSimbaGuards:
    """The guards of one :class:`~sb3_vsimba.VSimbaSAC`, behind the few calls the algorithm makes. Not saved with
    the model: a loaded model checks again.

    :param model: the algorithm
    """

    def __init__(self, model: SAC):
        self.model = model
        self.env = EnvFacts(model)
        self.input_normalization = InputNormalizationChoice(model, self.env)
        self.blindness = BlindnessCheck(model, self.env)
        self.clipping = TargetClipWatch(model)
        #: The frames of the current env are still to be looked at: the input normalisation's near-gray check, and
        #: a blindness check that judged its frames (set at set-up, ``load`` and ``set_env``).
        self.choice_pending = self.check_pending = True

    def _look_at_the_frames_again(self) -> None:
        self.choice_pending = self.check_pending = True

    def before_build(self, n_stack: int | None) -> None:
        """At set-up, before the policy and the replay buffer are built.

        :param n_stack: frames per observation of a ``VecFrameStack`` of images, else ``None``
        """
        self.env.refresh()
        self._look_at_the_frames_again()
        fall_back_to_one_step_returns(self.model)
        self.input_normalization.decide()
        warn_on_discount_mismatch(self.model)
        check_memory_optimization(self.model, n_stack)

    def after_build(self) -> None:
        """At set-up, once the policy and the replay buffer exist."""
        configure_reward_scaling(self.model)

    def env_changed(self) -> None:
        """After ``set_env``: decide the input normalisation and the reward scaling again, check again."""
        self.env.refresh()
        self._look_at_the_frames_again()
        self.input_normalization.revisit()
        configure_reward_scaling(self.model)
        self.blindness.reset()

    def before_train(self) -> None:
        """At the start of each ``train()`` call, before its first update. At the first call after set-up, ``load``
        or ``set_env`` the frames there are decide the input normalisation again where ``"auto"``'s choice would be
        blind on them, and the blindness check runs on them, whatever its schedule (a model resumed on envs of the
        same :func:`env_signature` may still see other frames); until a check judged frames that differ it runs at
        each call. The scheduled checks run on the full probe (:func:`_probe_observations`)."""
        scheduled = self.blindness.due()
        if not self.check_pending and not (scheduled and stored_transitions(self.model) >= BLINDNESS_MIN_TRANSITIONS):
            return
        probe = _probe_observations(self.model)
        if probe is None:
            return
        observations, full = probe
        if self.choice_pending:
            self.choice_pending = False
            frames = _current_frames(self.model)
            if frames is None:
                frames = {"": observations} if isinstance(observations, th.Tensor) else observations
            self.input_normalization.revisit(frames=frames)
        if self.blindness.run(observations, scheduled, full) or full:
            self.check_pending = False

    def after_train(self, means: dict[str, float], gradient_steps: int) -> None:
        """After each ``train()`` call's gradient steps, with its logged means: stop on a non-finite one, watch the
        targets' clipping.

        :param means: the call's mean of each logged scalar
        :param gradient_steps: its gradient steps
        """
        raise_non_finite(self.model, means)
        if "target_clip_fraction" in means:
            self.clipping.observe(means["target_clip_fraction"], gradient_steps)
