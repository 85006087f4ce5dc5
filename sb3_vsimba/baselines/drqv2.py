"""DrQ-v2's networks as a :class:`~sb3_vsimba.VSimbaSAC` policy (paper, Figure 2 and appendix "Metric analysis";
Yarats et al. 2021, ``facebookresearch/drqv2``, ``drqv2.py``).

The paper puts architectures side by side under one SAC: only the networks change. This module rebuilds DrQ-v2's:

- encoder: ``x / 255 - 0.5``, four 3x3 convolutions with 32 channels (the first with stride 2, no padding), a ReLU
  after each, flattened: 84 -> 41 -> 39 -> 37 -> 35, ``32 * 35 * 35 = 39,200`` features;
- one trunk per head, ``Linear(39200 -> 50)``, ``LayerNorm(50)``, ``tanh``;
- actor: ``Linear(50 -> 1024)``, ReLU, ``Linear(1024 -> 1024)``, ReLU, then the mean ``Linear(1024 -> A)``;
- critic: two Q-networks on ``[trunk(features), action]``: ``Linear(50 + A -> 1024)``, ReLU,
  ``Linear(1024 -> 1024)``, ReLU, ``Linear(1024 -> 1)``; the target and the actor use their minimum and the loss
  is the sum of their mean squared errors (VSimbaSAC's ``"mse"`` critic);
- initialisation: orthogonal weights (gain 1 for linear layers, ``sqrt(2)`` for convolutions), zero biases.

The encoder is trained by the critic loss only and the actor reads detached features; the target network is the
critic's trunk and Q-networks, without the encoder: DrQ-v2's own routing, which VSimbaPolicy already implements.

DrQ-v2 is DDPG: its actor outputs only a mean, and those networks have ``7,258,190 + 3,073 * A`` parameters
(docs/recipe.md, Parameter counts). A SAC actor needs a standard deviation: as in DrQ (Kostrikov et al. 2020, DrQ-v2's
SAC predecessor) the last actor layer gets ``A`` more outputs, here a separate ``log_std = Linear(1024 -> A)`` head
bounded to ``[-10, 2]`` like V-Simba's (and DrQ's). That adds ``1,025 * A`` parameters: ``7,258,190 + 4,098 * A`` in
all.

DrQ-v2 trains with Adam (no weight decay; V-Simba's weight decay is one of the components the paper adds), so the
policy's default optimiser is AdamW with ``weight_decay=0``, i.e. Adam; VSimbaSAC's temperature uses it as well.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.policies import VSimbaActor, VSimbaPolicy
from sb3_vsimba.torch_layers import check_image_space

#: V-Simba's policy keywords that DrQ-v2's networks have no component for, with the reason (refused by
#: :class:`DrQv2Policy` rather than ignored).
VSIMBA_ONLY = {
    "use_layer_norm": "DrQ-v2's networks have one LayerNorm, in each head's trunk, which is part of DrQ-v2 "
    "(Table 1 (a) removes V-Simba's).",
    "input_normalization": "the encoder has no input normalisation (DrQ-v2 scales pixels to x / 255 - 0.5; "
    "Table 1 (b)).",
    "layer_norm_affine": "DrQ-v2's trunk LayerNorm is DrQ-v2's own (Table 1 (c) ablates V-Simba's).",
    "use_residual": "the predictors have no residual connections (Table 1 (d) ablates V-Simba's; IMPALA's encoder "
    "blocks are IMPALA's).",
    "n_atoms": "the scalar critic has no return support.",
    "v_min": "the scalar critic has no return support.",
    "v_max": "the scalar critic has no return support.",
    "net_arch": "the heads are DrQ-v2's: set their widths with trunk_dim and hidden_dim.",
    "actor_hidden_dim": "the heads are DrQ-v2's: set their widths with trunk_dim and hidden_dim.",
    "actor_num_blocks": "DrQ-v2's heads have no residual blocks.",
    "critic_hidden_dim": "the heads are DrQ-v2's: set their widths with trunk_dim and hidden_dim.",
    "critic_num_blocks": "DrQ-v2's heads have no residual blocks.",
    "action_embed_dim": "DrQ-v2's critic reads the raw action, without an embedding.",
    "activation_fn": "DrQ-v2's heads use ReLU and tanh as published.",
}


def drqv2_init(module: nn.Module) -> None:
    """DrQ-v2's ``utils.weight_init``: orthogonal weights, gain 1 for linear layers and ``sqrt(2)`` (ReLU's gain) for
    convolutions; zero biases.

    :param module: a module, as ``nn.Module.apply`` passes it
    """
    if isinstance(module, (nn.Linear, nn.Conv2d)):
        gain = nn.init.calculate_gain("relu") if isinstance(module, nn.Conv2d) else 1.0
        nn.init.orthogonal_(module.weight, gain=gain)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def check_pixel_space(observation_space: spaces.Space, normalized_image: bool, encoder_name: str) -> None:
    """V-Simba's image-space check (channel-first uint8 images; see
    :func:`sb3_vsimba.torch_layers.check_image_space`), its errors naming ``encoder_name``.

    :param observation_space: the space to check
    :param normalized_image: the images are already scaled floats
    :param encoder_name: the encoder named in the errors
    """
    try:
        check_image_space(observation_space, normalized_image)
    except ValueError as error:
        raise ValueError(str(error).replace("VSimbaEncoder", encoder_name)) from None


class DrQv2Encoder(BaseFeaturesExtractor):
    """DrQ-v2's image encoder: ``x / 255 - 0.5`` (the ``/ 255`` is SB3's preprocessing), four ``Conv 3x3`` with 32
    channels (stride 2, then 1, 1, 1; no padding), each followed by a ReLU, flattened in ``(C, H, W)`` order.
    ``features_dim = 32 * 35 * 35 = 39,200`` for ``84 x 84`` images; height and width must be at least 15.

    :param observation_space: a channel-first image ``Box`` (uint8 in [0, 255] unless ``normalized_image``)
    :param channels: channels of every convolution (32)
    :param normalized_image: the observations are already scaled floats: the ``- 0.5`` shift is skipped (set by the
        policy from ``normalize_images=False``)
    """

    def __init__(self, observation_space: spaces.Box, channels: int = 32, normalized_image: bool = False):
        check_pixel_space(observation_space, normalized_image, type(self).__name__)
        n_channels, height, width = observation_space.shape
        # Stride-2 then three stride-1 unpadded 3x3 convolutions: s -> (s - 3) // 2 + 1 - 6.
        out_h, out_w = (height - 3) // 2 - 5, (width - 3) // 2 - 5
        if out_h < 1 or out_w < 1:
            raise ValueError(
                f"DrQv2Encoder: images of {height}x{width} pixels are too small for its four unpadded 3x3 "
                "convolutions; height and width must be at least 15 (DrQ-v2 uses 84x84)."
            )
        super().__init__(observation_space, features_dim=channels * out_h * out_w)
        self.offset = 0.0 if normalized_image else 0.5
        layers: list[nn.Module] = []
        for index in range(4):
            layers += [nn.Conv2d(n_channels if index == 0 else channels, channels, 3, stride=2 if index == 0 else 1)]
            layers += [nn.ReLU()]
        self.convnet = nn.Sequential(*layers)
        self.apply(drqv2_init)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.convnet(observations - self.offset).flatten(1)


def drqv2_trunk(features_dim: int, trunk_dim: int = 50) -> nn.Sequential:
    """DrQ-v2's per-head trunk ``Linear(features_dim -> trunk_dim)``, ``LayerNorm``, ``tanh``.

    :param features_dim: encoder output width
    :param trunk_dim: trunk width (50)
    :return: the trunk
    """
    return nn.Sequential(nn.Linear(features_dim, trunk_dim), nn.LayerNorm(trunk_dim), nn.Tanh())


def drqv2_mlp(input_dim: int, hidden_dim: int = 1024, output_dim: int | None = None) -> nn.Sequential:
    """DrQ-v2's two hidden layers ``Linear(input_dim -> h)``, ReLU, ``Linear(h -> h)``, ReLU, and the output layer
    ``Linear(h -> output_dim)`` unless ``output_dim`` is ``None``.

    :param input_dim: input width
    :param hidden_dim: hidden width ``h`` (1024)
    :param output_dim: output width, or ``None`` for the hidden layers only
    :return: the MLP
    """
    layers: list[nn.Module] = [
        nn.Linear(input_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.ReLU(),
    ]
    if output_dim is not None:
        layers.append(nn.Linear(hidden_dim, output_dim))
    return nn.Sequential(*layers)


class DrQv2Actor(VSimbaActor):
    """DrQ-v2's actor as a SAC actor: ``trunk`` = DrQ-v2's trunk and hidden layers, then ``mu = Linear(1024 -> A)``
    (DrQ-v2's output layer) and ``log_std = Linear(1024 -> A)`` (the std a SAC actor needs, DrQ's choice), a
    tanh-squashed Gaussian. :class:`~sb3_vsimba.policies.VSimbaActor`'s sampling methods are reused unchanged.

    :param observation_space: observation space
    :param action_space: a ``Box`` action space
    :param features_extractor: the shared encoder (its output is detached)
    :param features_dim: its output width
    :param trunk_dim: trunk width (50)
    :param hidden_dim: width of the hidden layers (1024)
    :param normalize_images: divide uint8 images by 255 (SB3's preprocessing)
    :param share_features_extractor: the encoder is the critic's (DrQ-v2): its output is detached here
    """

    init_weights = staticmethod(drqv2_init)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        trunk_dim: int = 50,
        hidden_dim: int = 1024,
        normalize_images: bool = True,
        share_features_extractor: bool = True,
    ):
        self.trunk_dim = trunk_dim  # read by make_trunk, which VSimbaActor.__init__ calls
        super().__init__(
            observation_space,
            action_space,
            features_extractor,
            features_dim,
            hidden_dim=hidden_dim,
            normalize_images=normalize_images,
            share_features_extractor=share_features_extractor,
        )

    def make_trunk(self) -> nn.Module:
        return nn.Sequential(drqv2_trunk(self.features_dim, self.trunk_dim), drqv2_mlp(self.trunk_dim, self.hidden_dim))


class DrQv2QNetworks(nn.Module):
    """DrQ-v2's critic on encoder features (the part with a target copy): one trunk, ``n_critics`` scalar
    Q-networks on ``[trunk(features), action]``. The interface of :class:`~sb3_vsimba.policies.VSimbaQNetworks`
    with ``critic_type="mse"``: ``forward`` gives ``(n_critics, B, 1)``, :meth:`q_values` ``(n_critics, B)``.

    :param features_dim: encoder output width
    :param action_dim: action dimension ``A``
    :param n_critics: Q-networks (2: DrQ-v2's clipped double Q)
    :param trunk_dim: trunk width (50)
    :param hidden_dim: width of the hidden layers (1024)
    """

    critic_type = "mse"
    categorical = False

    def __init__(
        self, features_dim: int, action_dim: int, n_critics: int = 2, trunk_dim: int = 50, hidden_dim: int = 1024
    ):
        super().__init__()
        if n_critics < 1:
            raise ValueError(f"n_critics must be at least 1 (DrQ-v2 uses 2), got {n_critics}.")
        self.trunk = drqv2_trunk(features_dim, trunk_dim)
        self.heads = nn.ModuleList(drqv2_mlp(trunk_dim + action_dim, hidden_dim, 1) for _ in range(n_critics))
        self.apply(drqv2_init)

    def forward(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        inputs = th.cat([self.trunk(features), actions], dim=1)
        return th.stack([head(inputs) for head in self.heads])

    def q_values(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.expected(self(features, actions))

    def expected(self, outputs: th.Tensor) -> th.Tensor:
        """Q-values of head outputs.

        :param outputs: ``(..., B, 1)`` head outputs
        :return: ``(..., B)`` Q-values
        """
        return outputs.squeeze(-1)


class DrQv2Policy(VSimbaPolicy):
    """VSimbaSAC policy with DrQ-v2's networks (:class:`DrQv2Encoder`, :class:`DrQv2Actor`,
    :class:`DrQv2QNetworks`): the paper's comparison architecture (Figure 2; appendix "Metric analysis").

    The encoder is shared and trained by the critic loss only, the target network copies the critic's trunk and
    Q-networks (DrQ-v2's routing). Parameters: ``7,258,190 + 4,098 * A`` at 84x84 (DrQ-v2's DDPG networks,
    ``7,258,190 + 3,073 * A``, plus the SAC actor's ``log_std`` head; see the module docstring).

    :param observation_space: observation space (channel-first images)
    :param action_space: a ``Box`` action space
    :param lr_schedule: learning-rate schedule
    :param trunk_dim: width of each head's trunk (50, DrQ-v2's ``feature_dim``)
    :param hidden_dim: width of the actor's and Q-networks' hidden layers (1024)
    :param n_critics: Q-networks (2: clipped double Q, as DrQ-v2)
    :param features_extractor_class: the shared encoder (:class:`DrQv2Encoder`)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide uint8 images by 255; set False for images that are already scaled floats
    :param optimizer_class: optimiser of actor, critic + encoder and temperature (AdamW)
    :param optimizer_kwargs: its keyword arguments (DrQ-v2's Adam: no weight decay, eps 1e-8, by default)
    :param use_sde: not supported
    :param share_features_extractor: ``True`` (DrQ-v2): one encoder, trained by the critic loss, read detached by the
        actor; ``False``: the actor gets its own encoder, trained by the actor loss (as in SB3's SAC)
    :param critic_type: ``"mse"``, the only critic DrQ-v2 has (accepted so that a configuration naming it works)
    :param vsimba_only: V-Simba's switches (Table 1 (a)-(d), the return support, ``net_arch`` and the like): refused
        with a message that names the switch and the fix, as these networks have none of those components
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        trunk_dim: int = 50,
        hidden_dim: int = 1024,
        n_critics: int = 2,
        features_extractor_class: type[BaseFeaturesExtractor] = DrQv2Encoder,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
        share_features_extractor: bool = True,
        critic_type: str = "mse",
        **vsimba_only: Any,
    ):
        name = type(self).__name__
        if vsimba_only:
            switch, value = next(iter(vsimba_only.items()))
            if switch not in VSIMBA_ONLY:
                raise TypeError(f"{name}.__init__() got an unexpected keyword argument {switch!r}")
            raise InvalidValueError(
                f"{name}: {switch}={value!r} does not apply: {VSIMBA_ONLY[switch]} Drop it, or use CnnPolicy (the "
                "V-Simba networks) for it."
            )
        if critic_type != "mse":
            raise InvalidValueError(
                f"{name}: critic_type={critic_type!r} does not apply: DrQ-v2's critic is scalar (mean squared error). "
                "Drop it, or use CnnPolicy for the categorical critic."
            )
        self.trunk_dim, self.hidden_dim = trunk_dim, hidden_dim
        if optimizer_kwargs is None:
            optimizer_kwargs = dict(weight_decay=0.0, betas=(0.9, 0.999), eps=1e-8)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            n_critics=n_critics,
            critic_type="mse",
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            use_sde=use_sde,
            share_features_extractor=share_features_extractor,
        )

    def make_actor(self, encoder: BaseFeaturesExtractor) -> DrQv2Actor:
        return DrQv2Actor(
            self.observation_space,
            self.action_space,
            encoder,
            encoder.features_dim,
            trunk_dim=self.trunk_dim,
            hidden_dim=self.hidden_dim,
            normalize_images=self.normalize_images,
            share_features_extractor=self.share_features_extractor,
        )

    def make_q_networks(self, features_dim: int, action_dim: int) -> DrQv2QNetworks:  # type: ignore[override]
        return DrQv2QNetworks(
            features_dim,
            action_dim,
            n_critics=self.q_networks_kwargs["n_critics"],
            trunk_dim=self.trunk_dim,
            hidden_dim=self.hidden_dim,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # VSimbaPolicy's version lists V-Simba's switches, which these networks do not have.
        data = BasePolicy._get_constructor_parameters(self)
        data.update(
            lr_schedule=self._dummy_schedule,
            trunk_dim=self.trunk_dim,
            hidden_dim=self.hidden_dim,
            n_critics=self.q_networks_kwargs["n_critics"],
            share_features_extractor=self.share_features_extractor,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data
