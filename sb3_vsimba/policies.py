"""V-Simba's actor, categorical critic and policy (paper, section 4.3 "Predictor"; docs/recipe.md, Predictor
heads and Who trains what).

By default one features extractor (the V-Simba encoder for images) is shared by the actor and the critic and
trained by the critic loss alone: it sits in the critic's optimizer, never in the actor's, and the actor only ever
sees detached features (SB3's shared extractor is the opposite: the actor loss trains it).
``share_features_extractor=False`` gives the actor its own extractor trained by the actor loss, as in SB3's SAC.
The target network is a copy of the critic *head* (action embedding, trunk and output layer); there is no target
encoder.
"""

from __future__ import annotations

import copy
import inspect
import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution, StateDependentNoiseDistribution
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_vsimba.distributional import expected_value, make_support
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.torch_layers import (
    ResidualMLP,
    RunningObsNormalizer,
    SimbaStateExtractor,
    VSimbaCombinedExtractor,
    VSimbaEncoder,
    image_encoders,
    make_layer_norm,
    orthogonal_init,
    shift_and_l2_normalize,
)

#: Bounds of the actor's log standard deviation (docs/recipe.md, Predictor heads).
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0

CRITIC_TYPES = ("categorical", "mse")


class UnscaledPixels:
    """Mixin for SB3 models: uint8 image batches go to features extractors that scale them themselves
    (``scales_uint8_images``, as :class:`~sb3_vsimba.torch_layers.VSimbaEncoder`) without SB3's ``float() / 255``,
    two passes over the largest tensors of an update; anything else gets SB3's preprocessing."""

    normalize_images: bool

    def extract_features(self, obs: PyTorchObs, features_extractor: BaseFeaturesExtractor) -> th.Tensor:
        if (
            self.normalize_images
            and getattr(features_extractor, "scales_uint8_images", False)
            and isinstance(obs, th.Tensor)
            and obs.dtype == th.uint8
        ):
            return features_extractor(obs)
        return super().extract_features(obs, features_extractor)  # type: ignore[misc]


def squashed_gaussian(
    mean: th.Tensor, log_std: th.Tensor, noise: th.Tensor, epsilon: float
) -> tuple[th.Tensor, th.Tensor]:
    """Tanh-squashed Gaussian actions ``tanh(mean + noise * std)`` and their tanh-corrected log-probabilities, for
    standard normal ``noise``: :meth:`VSimbaActor.action_log_prob_from_features` draws it, ``compile="update"`` reads it
    from the buffers it drew it into (:mod:`sb3_vsimba.compiled_update`).

    :param mean: ``(B, A)`` pre-tanh means
    :param log_std: ``(B, A)`` log standard deviations
    :param noise: ``(B, A)`` standard normal draws
    :param epsilon: the tanh correction's ``1e-6`` (SB3's ``SquashedDiagGaussianDistribution.epsilon``)
    :return: the actions ``(B, A)`` in ``[-1, 1]`` and their log-probabilities ``(B,)``
    """
    actions = th.tanh(mean + noise * log_std.exp())
    log_prob = (-0.5 * noise.square() - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * mean.shape[-1]
    return actions, log_prob - th.log(1 - actions.square() + epsilon).sum(-1)


class VSimbaActor(UnscaledPixels, BasePolicy):
    """The V-Simba actor: ``ResidualMLP(features_dim, 128, 1 block)`` and a tanh-squashed Gaussian whose
    log-std is squashed into ``[-10, 2]`` (docs/recipe.md, Predictor heads). Deterministic actions are ``tanh(mean)``.

    Comparison actors (``sb3_vsimba.baselines``) subclass it and override :meth:`make_trunk` and
    :attr:`init_weights`; the ``mu`` and ``log_std`` heads and the sampling stay as here.

    :param observation_space: observation space
    :param action_space: a ``Box`` action space
    :param features_extractor: the shared encoder (its output is detached here)
    :param features_dim: its output width
    :param hidden_dim: trunk width (128, paper Table 2)
    :param num_blocks: residual blocks (1, paper Table 2)
    :param use_layer_norm: keep the LayerNorms (Table 1 (a))
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep the skip connections (Table 1 (d))
    :param normalize_images: divide uint8 images by 255 (SB3's preprocessing)
    :param activation_fn: the trunk's activation (ReLU)
    :param share_features_extractor: the extractor is the critic's (the paper): its output is detached here. With
        ``False`` the actor owns it and the actor loss trains it, as in SB3's SAC
    :param use_sde: explore with gSDE (SB3's ``StateDependentNoiseDistribution`` on the trunk's output, as SB3's
        SAC actor) instead of the bounded-log-std Gaussian
    :param log_std_init: gSDE's initial log standard deviation
    :param use_expln: gSDE's ``expln`` instead of ``exp`` for the standard deviation
    :param clip_mean: gSDE's bound on the mean (``Hardtanh``; 0 disables)
    """

    action_space: spaces.Box

    #: Initialisation of the trunk and the heads: orthogonal weights (gain 1), zero biases (docs/recipe.md, Encoder).
    init_weights = staticmethod(orthogonal_init)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        hidden_dim: int = 128,
        num_blocks: int = 1,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        normalize_images: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
        share_features_extractor: bool = True,
        use_sde: bool = False,
        log_std_init: float = -3.0,
        use_expln: bool = False,
        clip_mean: float = 2.0,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
            squash_output=True,
        )
        self.features_dim = features_dim
        self.hidden_dim, self.num_blocks = hidden_dim, num_blocks
        self.use_layer_norm, self.layer_norm_affine, self.use_residual = (
            use_layer_norm,
            layer_norm_affine,
            use_residual,
        )
        self.activation_fn, self.share_features_extractor = activation_fn, share_features_extractor
        self.use_sde, self.log_std_init, self.use_expln, self.clip_mean = use_sde, log_std_init, use_expln, clip_mean
        action_dim = get_action_dim(action_space)
        self.trunk = self.make_trunk()
        self.mu: nn.Module = nn.Linear(hidden_dim, action_dim)
        self.log_std: nn.Module | nn.Parameter
        if use_sde:
            self.action_dist = StateDependentNoiseDistribution(
                action_dim, full_std=True, use_expln=use_expln, learn_features=True, squash_output=True
            )
            self.mu, self.log_std = self.action_dist.proba_distribution_net(
                latent_dim=hidden_dim, log_std_init=log_std_init, latent_sde_dim=hidden_dim
            )
            for module in (self.trunk, self.mu):
                module.apply(self.init_weights)
            if clip_mean > 0.0:
                self.mu = nn.Sequential(self.mu, nn.Hardtanh(min_val=-clip_mean, max_val=clip_mean))
        else:
            self.log_std = nn.Linear(hidden_dim, action_dim)
            self.action_dist = SquashedDiagGaussianDistribution(action_dim)
            for module in (self.trunk, self.mu, self.log_std):
                module.apply(self.init_weights)

    def make_trunk(self) -> nn.Module:
        """The trunk from ``features_dim`` encoder features to ``hidden_dim`` outputs, from the constructor
        arguments stored on ``self``."""
        return ResidualMLP(
            self.features_dim,
            self.hidden_dim,
            self.num_blocks,
            self.use_layer_norm,
            self.layer_norm_affine,
            self.use_residual,
            self.activation_fn,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # Every constructor argument is stored under its own name, a subclass's too (DrQv2Actor's trunk_dim).
        data.update(
            {name: getattr(self, name) for name in inspect.signature(type(self)).parameters if name not in data}
        )
        return data

    def dist_params(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and bounded log-std of the pre-tanh Gaussian: ``log_std = min + (max - min) (tanh(raw) + 1) / 2``.

        :param features: ``(B, features_dim)`` encoder features
        :return: the mean and the log-std, ``(B, A)`` each
        """
        latent = self.trunk(features)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (th.tanh(self.log_std(latent)) + 1.0)
        return self.mu(latent), log_std

    def _own(self, features: th.Tensor) -> th.Tensor:
        """The features as the actor may use them: detached from the critic's encoder when it is shared."""
        return features.detach() if self.share_features_extractor else features

    def get_std(self) -> th.Tensor:
        """gSDE's standard deviation matrix (SB3's ``Actor.get_std``; SB3 logs its mean as ``train/std``)."""
        if not self.use_sde:
            raise InvalidValueError("get_std() is only for gSDE: the actor was built with use_sde=False.")
        return self.action_dist.get_std(self.log_std)  # type: ignore[arg-type,attr-defined]

    def reset_noise(self, batch_size: int = 1) -> None:
        """Sample new gSDE exploration matrices (SB3's ``Actor.reset_noise``).

        :param batch_size: number of exploration matrices
        """
        if not self.use_sde:
            raise InvalidValueError("reset_noise() is only for gSDE: the actor was built with use_sde=False.")
        self.action_dist.sample_weights(self.log_std, batch_size=batch_size)  # type: ignore[arg-type,attr-defined]

    def action_log_prob_from_features(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Sample squashed actions and their log-probabilities (tanh-corrected) from encoder features.

        The numbers of SB3's ``SquashedDiagGaussianDistribution.log_prob_from_params`` (same noise draw, same
        ``1e-6`` in the tanh correction), written out: ``torch.distributions.Normal`` checks its two arguments and
        the sample, three host synchronisations per call on a GPU, two calls per update. With gSDE, SB3's
        ``StateDependentNoiseDistribution`` with the current exploration matrix.

        :param features: ``(B, features_dim)`` encoder features (detached here)
        :return: the actions ``(B, A)`` in ``[-1, 1]`` and their log-probabilities ``(B,)``
        """
        if self.use_sde:
            latent = self.trunk(self._own(features))
            return self.action_dist.log_prob_from_params(self.mu(latent), self.log_std, latent_sde=latent)
        mean, log_std = self.dist_params(self._own(features))
        return squashed_gaussian(mean, log_std, th.empty_like(mean).normal_(), self.action_dist.epsilon)

    def _features(self, obs: PyTorchObs) -> th.Tensor:
        return self._own(self.extract_features(obs, self.features_extractor))

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if self.use_sde:
            latent = self.trunk(self._features(obs))
            return self.action_dist.actions_from_params(
                self.mu(latent), self.log_std, latent_sde=latent, deterministic=deterministic
            )
        mean, log_std = self.dist_params(self._features(obs))
        return self.action_dist.actions_from_params(mean, log_std, deterministic=deterministic)

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        return self.action_log_prob_from_features(self._features(obs))

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation, deterministic)


class CriticHead(nn.Module):
    """One critic head on encoder features: the action's shift-and-L2-norm embedding
    ``LN(Linear(A + 1 -> 128)(shift_l2(a)))``, concatenated after the image features, then
    ``ResidualMLP(features_dim + 128, 512, 2 blocks)`` and ``Linear(512 -> n_outputs)`` (101 logits, or 1 for
    the scalar critic).

    :param features_dim: encoder output width
    :param action_dim: action dimension ``A``
    :param n_outputs: logits per head
    :param hidden_dim: trunk width (512, paper Table 2)
    :param num_blocks: residual blocks (2, paper Table 2)
    :param action_embed_dim: action embedding width (128, paper Table 2)
    :param use_layer_norm: keep the LayerNorms (Table 1 (a))
    :param input_normalization: keep the action embedding's LayerNorm unless ``False`` (Table 1 (b)); the image
        input normalisation's names (``"auto"``, ``"frame"``, ...) keep it too
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep the skip connections (Table 1 (d))
    :param activation_fn: the trunk's activation (ReLU)
    """

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        n_outputs: int,
        hidden_dim: int = 512,
        num_blocks: int = 2,
        action_embed_dim: int = 128,
        use_layer_norm: bool = True,
        input_normalization: bool | str = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        self.action_embed = nn.Sequential(
            nn.Linear(action_dim + 1, action_embed_dim),
            make_layer_norm(action_embed_dim, use_layer_norm and input_normalization is not False, layer_norm_affine),
        )
        self.trunk = ResidualMLP(
            features_dim + action_embed_dim,
            hidden_dim,
            num_blocks,
            use_layer_norm,
            layer_norm_affine,
            use_residual,
            activation_fn,
        )
        self.out = nn.Linear(hidden_dim, n_outputs)
        self.apply(orthogonal_init)

    def forward(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        embedding = self.action_embed(shift_and_l2_normalize(actions))
        return self.out(self.trunk(th.cat([features, embedding], dim=1)))


class VSimbaQNetworks(nn.Module):
    """The critic heads acting on features (the part that has a target copy).

    ``forward`` gives stacked outputs ``(n_critics, B, n_outputs)``; :meth:`q_values` their expected values
    ``(n_critics, B)`` (the mean over the support for the categorical critic, the output itself for the
    scalar one).

    :param features_dim: encoder output width
    :param action_dim: action dimension
    :param n_critics: number of heads (1 in V-Simba; 2 gives clipped double Q)
    :param critic_type: ``"categorical"`` (101-atom distribution) or ``"mse"`` (scalar regression, Table 1 (f))
    :param n_atoms: atoms of the support (101)
    :param v_min: lower bound of the support (-5)
    :param v_max: upper bound of the support (5)
    :param head_kwargs: keyword arguments of each :class:`CriticHead`
    """

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        n_critics: int = 1,
        critic_type: str = "categorical",
        n_atoms: int = 101,
        v_min: float = -5.0,
        v_max: float = 5.0,
        **head_kwargs,
    ):
        super().__init__()
        if critic_type not in CRITIC_TYPES:
            raise InvalidValueError(f"critic_type must be one of {CRITIC_TYPES}, got {critic_type!r}.")
        if n_critics < 1:
            raise InvalidValueError(f"n_critics must be at least 1, got {n_critics}.")
        self.critic_type = critic_type
        n_outputs = n_atoms if critic_type == "categorical" else 1
        self.heads = nn.ModuleList(
            CriticHead(features_dim, action_dim, n_outputs, **head_kwargs) for _ in range(n_critics)
        )
        self.register_buffer("support", make_support(n_atoms, v_min, v_max))

    @property
    def categorical(self) -> bool:
        return self.critic_type == "categorical"

    def forward(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return th.stack([head(features, actions) for head in self.heads])

    def q_values(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.expected(self(features, actions))

    def expected(self, outputs: th.Tensor) -> th.Tensor:
        """Expected values of head outputs.

        :param outputs: ``(..., B, n_outputs)`` head outputs
        :return: ``(..., B)`` expected values
        """
        return expected_value(outputs, self.support) if self.categorical else outputs.squeeze(-1)


class VSimbaCritic(UnscaledPixels, BaseModel):
    """The critic: the shared encoder followed by :class:`VSimbaQNetworks`. Called on ``(obs, actions)`` it
    returns one ``(B, 1)`` expected Q-value per head, like SB3's ``ContinuousCritic``.

    :param observation_space: observation space
    :param action_space: action space
    :param features_extractor: the shared encoder (trained through this critic)
    :param q_networks: the heads
    :param normalize_images: divide uint8 images by 255 (SB3's preprocessing)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        q_networks: VSimbaQNetworks,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.q_networks = q_networks

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        features = self.extract_features(obs, self.features_extractor)
        return tuple(q.unsqueeze(-1) for q in self.q_networks.q_values(features, actions))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        return self(obs, actions)[0]


def default_optimizer_kwargs(optimizer_class: type[th.optim.Optimizer]) -> dict[str, Any]:
    """The paper's optimiser settings for AdamW (docs/recipe.md, Optimiser: weight decay 1e-2, betas (0.9, 0.999), eps
    1e-8), plus ``fused=True`` where the class offers it (AdamW does, on CPU and GPU): one kernel per step instead of a
    loop over parameters, and far fewer GPU kernel launches, with the same numbers up to float rounding
    (``tests/test_fast_path.py``; timings: benchmarks/README.md, "What makes (a) fast"). Any other optimiser class gets
    no defaults, as in SB3 (the paper's settings are AdamW's; Adam's ``weight_decay`` would be an L2 penalty).

    :param optimizer_class: the optimiser the policy builds
    :return: the keyword arguments (empty for other optimisers than AdamW)
    """
    if not issubclass(optimizer_class, th.optim.AdamW):
        return {}
    kwargs: dict[str, Any] = dict(weight_decay=1e-2, betas=(0.9, 0.999), eps=1e-8)
    if "fused" in inspect.signature(optimizer_class).parameters:
        kwargs["fused"] = True
    return kwargs


#: The paper's heads (Table 2): ``net_arch=dict(pi=[128], qf=[512, 512])``.
PAPER_HEADS = dict(actor_hidden_dim=128, actor_num_blocks=1, critic_hidden_dim=512, critic_num_blocks=2)

_NET_ARCH_FORMS = (
    "None (the paper's heads, i.e. dict(pi=[128], qf=[512, 512])), a list of k equal widths [w, ..., w] (k >= 1 "
    "residual blocks of width w in both heads) or dict(pi=[w, ...], qf=[v, ...]) (each head on its own)"
)


def _head_from_list(layers: Any, net_arch: Any, head: str) -> tuple[int, int]:
    if (
        not isinstance(layers, (list, tuple))
        or not layers
        or not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in layers)
        or len(set(layers)) != 1
    ):
        raise InvalidValueError(
            f"net_arch={net_arch!r}: the {head} entry {layers!r} has no V-Simba equivalent. A V-Simba head is a "
            "residual MLP whose blocks all have one width. Supported forms: " + _NET_ARCH_FORMS + "."
        )
    return layers[0], len(layers)


def net_arch_to_heads(net_arch: list[int] | dict[str, list[int]]) -> dict[str, int]:
    """Map SB3's ``net_arch`` onto V-Simba's heads: each list ``[w] * k`` is a :class:`ResidualMLP` of width ``w``
    with ``k`` residual blocks (after its input ``Linear`` and LayerNorm). A list sets both heads; ``dict(pi=...,
    qf=...)`` the actor's and the critic's. Other forms (unequal widths, empty lists, other keys) raise a
    ``ValueError`` that lists the supported ones.

    :param net_arch: SB3's ``net_arch``
    :return: ``actor_hidden_dim``, ``actor_num_blocks``, ``critic_hidden_dim``, ``critic_num_blocks``
    """
    if isinstance(net_arch, dict):
        if set(net_arch) != {"pi", "qf"}:
            raise InvalidValueError(
                f"net_arch={net_arch!r}: a dict needs exactly the keys 'pi' and 'qf' (as SB3's SAC). Supported "
                "forms: " + _NET_ARCH_FORMS + "."
            )
        actor, critic = _head_from_list(net_arch["pi"], net_arch, "pi"), _head_from_list(net_arch["qf"], net_arch, "qf")
    else:
        actor = critic = _head_from_list(net_arch, net_arch, "list")
    return dict(
        actor_hidden_dim=actor[0], actor_num_blocks=actor[1], critic_hidden_dim=critic[0], critic_num_blocks=critic[1]
    )


def share_running_statistics(target: nn.Module, source: nn.Module) -> None:
    """Make ``target`` (a second extractor built like ``source``) use ``source``'s running observation
    normalisers: the statistics describe the collected data, which VSimbaSAC feeds to the critic's extractor.

    :param target: the extractor that should read ``source``'s statistics
    :param source: the extractor whose statistics VSimbaSAC updates
    """
    for name, module in source.named_modules():
        if isinstance(module, RunningObsNormalizer):
            parent, _, attribute = name.rpartition(".")
            setattr(target.get_submodule(parent), attribute, module)


def check_extractor_kwargs(
    policy_name: str, extractor_class: type[BaseFeaturesExtractor], extractor_kwargs: dict[str, Any] | None
) -> None:
    """Refuse ``features_extractor_kwargs`` that the extractor's constructor does not take, with a message naming the
    policy, the keyword and the ones it takes (instead of a bare ``TypeError`` from deep inside the policy's build).

    :param policy_name: the policy, for the message
    :param extractor_class: the features extractor class
    :param extractor_kwargs: the user's ``features_extractor_kwargs``
    :raises InvalidValueError: for a keyword the extractor does not take
    """
    parameters = inspect.signature(extractor_class).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return  # it forwards them itself (VSimbaCombinedExtractor to its encoders) and checks them there
    taken = [name for name in parameters if name != "observation_space"]
    for name in extractor_kwargs or {}:
        if name not in taken:
            raise InvalidValueError(
                f"{policy_name}: features_extractor_kwargs={extractor_kwargs!r} has {name!r}, which "
                f"{extractor_class.__name__} does not take: drop it. Its keywords: {', '.join(taken) or 'none'}."
                + (
                    " Its width follows from the observations (as SB3's FlattenExtractor)."
                    if name == "features_dim"
                    else ""
                )
            )


#: Keyword arguments of the policy that also configure the features extractor when it accepts them.
_SHARED_ABLATIONS = ("use_layer_norm", "input_normalization", "layer_norm_affine", "use_residual")


class VSimbaPolicy(BasePolicy):
    """Actor and categorical critic of V-Simba around one shared features extractor.

    All switches of the paper's ablation study (Table 1) are constructor arguments (pass them through
    ``policy_kwargs``): ``use_layer_norm=False`` (a), ``input_normalization=False`` (b),
    ``layer_norm_affine=False`` (c), ``use_residual=False`` (d), ``critic_type="mse"`` (f); weight decay (e)
    is ``optimizer_kwargs=dict(weight_decay=0.0)``; reward scaling (g) is off with
    ``make_vsimba_env(..., reward_scaling=False)`` and ``VSimbaSAC(..., reward_scaling=False)``. The layer switches
    reach the features extractor too when its constructor takes them (all V-Simba extractors do).

    :param observation_space: observation space
    :param action_space: a ``Box`` action space
    :param lr_schedule: learning-rate schedule (constant 1e-4 in the paper)
    :param actor_hidden_dim: actor trunk width (128)
    :param actor_num_blocks: actor residual blocks (1)
    :param critic_hidden_dim: critic trunk width (512)
    :param critic_num_blocks: critic residual blocks (2)
    :param action_embed_dim: critic action embedding width (128)
    :param n_critics: critic heads (1; 2 is clipped double Q: the target uses the head with the lower expected
        Q, the actor the minimum)
    :param critic_type: ``"categorical"`` or ``"mse"`` (Table 1 (f))
    :param n_atoms: atoms of the return support (101)
    :param v_min: lower bound of the support (-5)
    :param v_max: upper bound of the support (5)
    :param use_layer_norm: keep all LayerNorms (Table 1 (a))
    :param input_normalization: the image input normalisation
        (:func:`~sb3_vsimba.torch_layers.image_input_normalization`: ``"auto"``, ``"channel"``, ``"shift"``,
        ``"frame"``, ``"shift-l2"``, ``True`` = ``"channel"``; for ``MultiInputPolicy`` also a dict of one per image
        key); ``False`` removes the image-input and action-input LayerNorms and the state normalisation (Table 1 (b)).
        ``"auto"`` keeps brightness (``"frame"``) unless ``VSimbaSAC`` resolved it for the paper's envs with colour
        frames (``"channel"``; ``sb3_vsimba.guards``); policies without an image encoder take only ``"auto"``,
        ``True`` and ``False``
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep all skip connections (Table 1 (d))
    :param features_extractor_class: the shared extractor (``VSimbaEncoder`` for ``CnnPolicy``)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide uint8 images by 255; set False for images that are already scaled floats
    :param optimizer_class: optimiser of actor, critic + encoder and temperature (AdamW)
    :param optimizer_kwargs: its keyword arguments (:func:`default_optimizer_kwargs`: weight decay 1e-2, eps 1e-8
        and the fused implementation by default)
    :param use_sde: explore with gSDE as SB3's SAC does (SB3's ``StateDependentNoiseDistribution`` on the actor
        trunk's output) instead of the paper's bounded-log-std Gaussian
    :param net_arch: SB3's head sizes, mapped onto the residual heads (:func:`net_arch_to_heads`): ``[w] * k`` gives
        actor and critic trunks of width ``w`` with ``k`` residual blocks, ``dict(pi=[w] * k, qf=[v] * m)`` sets
        them separately; ``None`` keeps the paper's heads, ``dict(pi=[128], qf=[512, 512])``. Not combined with
        ``actor_hidden_dim`` and the like
    :param activation_fn: activation of the actor's and critic heads' residual blocks (ReLU; the encoder keeps
        ReLU, as SB3's extractors ignore ``activation_fn``)
    :param log_std_init: gSDE's initial log standard deviation (only with ``use_sde=True``, as in SB3)
    :param use_expln: gSDE's ``expln`` (only with ``use_sde=True``, as in SB3)
    :param clip_mean: gSDE's bound on the mean (only with ``use_sde=True``, as in SB3)
    :param share_features_extractor: ``True`` (the paper): one extractor, in the critic's optimiser, trained by
        the critic loss, read detached by the actor. ``False``: the actor gets its own extractor, in the actor's
        optimiser and trained by the actor loss, as in SB3's SAC (running observation statistics stay shared)
    """

    actor: VSimbaActor
    critic: VSimbaCritic
    critic_target: VSimbaQNetworks

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        actor_hidden_dim: int | None = None,
        actor_num_blocks: int | None = None,
        critic_hidden_dim: int | None = None,
        critic_num_blocks: int | None = None,
        action_embed_dim: int = 128,
        n_critics: int = 1,
        critic_type: str = "categorical",
        n_atoms: int = 101,
        v_min: float = -5.0,
        v_max: float = 5.0,
        use_layer_norm: bool = True,
        input_normalization: bool | str | dict[str, bool | str] = "auto",
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        features_extractor_class: type[BaseFeaturesExtractor] = VSimbaEncoder,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        log_std_init: float = -3.0,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        share_features_extractor: bool = True,
    ):
        if not use_sde:
            for name, value, default in (
                ("log_std_init", log_std_init, -3.0),
                ("use_expln", use_expln, False),
                ("clip_mean", clip_mean, 2.0),
            ):
                if value != default:
                    raise InvalidValueError(
                        f"{name}={value!r} only configures gSDE, as in SB3's SAC: pass use_sde=True with it, or drop "
                        f"it (without gSDE the actor's log-std is a learned output bounded to [{LOG_STD_MIN:g}, "
                        f"{LOG_STD_MAX:g}])."
                    )
        heads = dict(
            actor_hidden_dim=actor_hidden_dim,
            actor_num_blocks=actor_num_blocks,
            critic_hidden_dim=critic_hidden_dim,
            critic_num_blocks=critic_num_blocks,
        )
        if net_arch is not None:
            given = [name for name, value in heads.items() if value is not None]
            if given:
                raise InvalidValueError(
                    f"Pass either net_arch={net_arch!r} or {', '.join(given)}, not both: net_arch sets the widths and "
                    "residual blocks of both heads."
                )
            heads = net_arch_to_heads(net_arch)
        heads = {name: PAPER_HEADS[name] if value is None else value for name, value in heads.items()}
        if not isinstance(action_space, spaces.Box):
            raise InvalidValueError(f"VSimbaPolicy needs a continuous Box action space, got {action_space}.")
        if optimizer_kwargs is None:
            optimizer_kwargs = default_optimizer_kwargs(optimizer_class)
        self.ablations = dict(
            use_layer_norm=use_layer_norm,
            input_normalization=input_normalization,
            layer_norm_affine=layer_norm_affine,
            use_residual=use_residual,
        )
        accepted = inspect.signature(features_extractor_class).parameters
        check_extractor_kwargs(type(self).__name__, features_extractor_class, features_extractor_kwargs)
        if critic_type == "mse":
            for name, value, default in (("n_atoms", n_atoms, 101), ("v_min", v_min, -5.0), ("v_max", v_max, 5.0)):
                if value != default:
                    raise InvalidValueError(
                        f"{type(self).__name__}: {name}={value!r} configures the categorical critic's return support, "
                        "which the scalar critic_type='mse' (Table 1 (f)) does not have: drop it, or pass "
                        "critic_type='categorical'."
                    )
        extractor_kwargs = {k: v for k, v in self.ablations.items() if k in accepted}
        if "normalized_image" in accepted:
            extractor_kwargs["normalized_image"] = not normalize_images
        extractor_kwargs.update(features_extractor_kwargs or {})
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        self.activation_fn, self.use_sde = activation_fn, use_sde
        self.share_features_extractor = share_features_extractor
        #: The heads as SB3's ``net_arch`` (resolved: ``dict(pi=[128], qf=[512, 512])`` for the paper's).
        self.net_arch = dict(
            pi=[heads["actor_hidden_dim"]] * heads["actor_num_blocks"],
            qf=[heads["critic_hidden_dim"]] * heads["critic_num_blocks"],
        )
        self.actor_kwargs = dict(
            hidden_dim=heads["actor_hidden_dim"],
            num_blocks=heads["actor_num_blocks"],
            activation_fn=activation_fn,
            share_features_extractor=share_features_extractor,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
        )
        self.q_networks_kwargs = dict(
            n_critics=n_critics,
            critic_type=critic_type,
            n_atoms=n_atoms,
            v_min=v_min,
            v_max=v_max,
            hidden_dim=heads["critic_hidden_dim"],
            num_blocks=heads["critic_num_blocks"],
            action_embed_dim=action_embed_dim,
            activation_fn=activation_fn,
        )
        self._build(lr_schedule)
        if use_sde and not getattr(self.actor, "use_sde", False):
            raise InvalidValueError(f"{type(self).__name__}'s actor does not support gSDE: pass use_sde=False.")

    def _build(self, lr_schedule: Schedule) -> None:
        encoder = self.make_features_extractor()
        actor_encoder = encoder
        if not self.share_features_extractor:
            actor_encoder = self.make_features_extractor()
            share_running_statistics(actor_encoder, encoder)
        self.actor = self.make_actor(actor_encoder).to(self.device)
        q_networks = self.make_q_networks(encoder.features_dim, get_action_dim(self.action_space))
        self.critic = VSimbaCritic(
            self.observation_space,
            self.action_space,
            encoder,
            q_networks,
            normalize_images=self.normalize_images,
        ).to(self.device)
        self.critic_target = copy.deepcopy(self.critic.q_networks)
        self.critic_target.requires_grad_(False)
        self.critic_target.train(False)
        # SB3's code reads critic_target.features_extractor: here that is the online encoder, which the TD target
        # reads (there is no target encoder). A plain attribute, not a submodule: the target's parameters stay the
        # heads' alone.
        self.critic_target.__dict__["features_extractor"] = encoder
        self.actor.optimizer = self.optimizer_class(self.actor_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.critic.optimizer = self.optimizer_class(
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )  # type: ignore[call-arg]

    def make_actor(self, encoder: BaseFeaturesExtractor) -> VSimbaActor:
        """The actor on its encoder; comparison policies (``sb3_vsimba.baselines``) override it.

        :param encoder: the actor's features extractor (the critic's, unless ``share_features_extractor=False``)
        :return: the actor
        """
        return VSimbaActor(
            self.observation_space,
            self.action_space,
            encoder,
            encoder.features_dim,
            normalize_images=self.normalize_images,
            use_layer_norm=self.ablations["use_layer_norm"],
            layer_norm_affine=self.ablations["layer_norm_affine"],
            use_residual=self.ablations["use_residual"],
            **self.actor_kwargs,
        )

    def make_q_networks(self, features_dim: int, action_dim: int) -> VSimbaQNetworks:
        """The critic heads (the part with a target copy); comparison policies override it.

        :param features_dim: encoder output width
        :param action_dim: action dimension
        :return: the critic heads
        """
        return VSimbaQNetworks(features_dim, action_dim, **self.q_networks_kwargs, **self.ablations)

    @property
    def encoder(self) -> BaseFeaturesExtractor:
        """The critic's features extractor, shared with the actor unless ``share_features_extractor=False``."""
        return self.critic.features_extractor

    def actor_parameters(self) -> list[nn.Parameter]:
        """The actor's own parameters: everything of the actor except the critic's encoder (with
        ``share_features_extractor=False`` the actor's own encoder is included)."""
        encoder_params = {id(p) for p in self.encoder.parameters()}
        return [p for p in self.actor.parameters() if id(p) not in encoder_params]

    def actor_features(self, observations: PyTorchObs, critic_features: th.Tensor) -> th.Tensor:
        """The actor's input for a batch whose critic-encoder features are ``critic_features``: those features
        when the encoder is shared (the actor detaches them), else the actor's own encoder's (with gradient).

        :param observations: the (augmented) observations the critic features were computed from
        :param critic_features: the critic encoder's features of ``observations``
        :return: the actor's input features
        """
        if self.share_features_extractor:
            return critic_features
        return self.actor.extract_features(observations, self.actor.features_extractor)

    def switch_input_normalization(self, value: str | dict[str, str]) -> None:
        """Make the image encoders' input normalisation ``value`` in place, the critic's encoder and the actor's own
        (``share_features_extractor=False``), keeping the learned parameters
        (:meth:`~sb3_vsimba.torch_layers.VSimbaEncoder.switch_input_normalization`: between ``"channel"`` and
        ``"frame"``). ``VSimbaSAC``'s ``"auto"`` uses it when the frames show that its choice would be blind.

        :param value: one normalisation for every image key, or a dict of one per image key
        """
        for extractor in {id(e): e for e in (self.critic.features_extractor, self.actor.features_extractor)}.values():
            encoders = image_encoders(extractor)
            modes = value if isinstance(value, dict) else dict.fromkeys(encoders, value)
            for key, encoder in encoders.items():
                if encoder.input_normalization != modes[key]:
                    encoder.switch_input_normalization(modes[key])
        self.ablations["input_normalization"] = value
        if "input_normalization" in self.features_extractor_kwargs:
            self.features_extractor_kwargs["input_normalization"] = value

    def reset_noise(self, batch_size: int = 1) -> None:
        """Sample new gSDE exploration matrices (SB3's ``SACPolicy.reset_noise``).

        :param batch_size: number of exploration matrices
        """
        self.actor.reset_noise(batch_size=batch_size)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            lr_schedule=self._dummy_schedule,
            actor_hidden_dim=self.actor_kwargs["hidden_dim"],
            actor_num_blocks=self.actor_kwargs["num_blocks"],
            critic_hidden_dim=self.q_networks_kwargs["hidden_dim"],
            critic_num_blocks=self.q_networks_kwargs["num_blocks"],
            action_embed_dim=self.q_networks_kwargs["action_embed_dim"],
            activation_fn=self.activation_fn,
            use_sde=self.use_sde,
            log_std_init=self.actor_kwargs["log_std_init"],
            use_expln=self.actor_kwargs["use_expln"],
            clip_mean=self.actor_kwargs["clip_mean"],
            share_features_extractor=self.share_features_extractor,
            n_critics=self.q_networks_kwargs["n_critics"],
            critic_type=self.q_networks_kwargs["critic_type"],
            n_atoms=self.q_networks_kwargs["n_atoms"],
            v_min=self.q_networks_kwargs["v_min"],
            v_max=self.q_networks_kwargs["v_max"],
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
            **self.ablations,
        )
        return data

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode


class CnnPolicy(VSimbaPolicy):
    """:class:`VSimbaPolicy` with the V-Simba image encoder (the paper's agent)."""

    def __init__(self, *args, features_extractor_class: type[BaseFeaturesExtractor] = VSimbaEncoder, **kwargs):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MlpPolicy(VSimbaPolicy):
    """:class:`VSimbaPolicy` on vector observations: running-statistics normalisation and shift-and-L2-norm
    (SimbaV2's state input) instead of the image encoder."""

    def __init__(self, *args, features_extractor_class: type[BaseFeaturesExtractor] = SimbaStateExtractor, **kwargs):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class MultiInputPolicy(VSimbaPolicy):
    """:class:`VSimbaPolicy` on ``Dict`` observations: a V-Simba encoder per image key, the vector keys
    normalised as in :class:`MlpPolicy`."""

    def __init__(
        self, *args, features_extractor_class: type[BaseFeaturesExtractor] = VSimbaCombinedExtractor, **kwargs
    ):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
