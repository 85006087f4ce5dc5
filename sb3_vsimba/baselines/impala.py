"""IMPALA's residual encoder with DrQ-v2's predictors as a :class:`~sb3_vsimba.VSimbaSAC` policy (paper, appendix
"Metric analysis": "For IMPALA, we only employ the encoder with residual blocks, combined with DrQ-v2 predictors";
Espeholt et al. 2018, Figure 3, the "large" network).

Encoder: ``x / 255 - 0.5`` (DrQ-v2's input scaling), then per stage of ``(16, 32, 32)`` channels a ``Conv 3x3``
(stride 1, padding 1), ``MaxPool 3x3`` stride 2 (padding 1) and two residual blocks
``x + Conv3x3(ReLU(Conv3x3(ReLU(x))))``; a ReLU after the last stage, flattened: 84 -> 42 -> 21 -> 11,
``32 * 11 * 11 = 3,872`` features. IMPALA's own fully connected layer and LSTM are replaced by DrQ-v2's trunks and
heads (:class:`~sb3_vsimba.baselines.drqv2.DrQv2Policy`); initialisation is DrQ-v2's (orthogonal, ReLU gain for
convolutions).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_vsimba.baselines.drqv2 import DrQv2Policy, check_pixel_space, drqv2_init


class ImpalaResidualBlock(nn.Module):
    """``x + Conv3x3(ReLU(Conv3x3(ReLU(x))))`` with the channel count kept (Espeholt et al. 2018, Figure 3).

    :param channels: input and output channels
    """

    def __init__(self, channels: int):
        super().__init__()
        self.act1 = nn.ReLU()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.act2 = nn.ReLU()
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x + self.conv2(self.act2(self.conv1(self.act1(x))))


class ImpalaStage(nn.Sequential):
    """One IMPALA stage: ``Conv 3x3`` (stride 1, padding 1), ``MaxPool 3x3`` stride 2 (padding 1), then
    ``num_blocks`` :class:`ImpalaResidualBlock`. Halves the height and width (rounding up).

    :param in_channels: input channels
    :param channels: output channels
    :param num_blocks: residual blocks (2)
    """

    def __init__(self, in_channels: int, channels: int, num_blocks: int = 2):
        super().__init__(
            nn.Conv2d(in_channels, channels, 3, padding=1),
            nn.MaxPool2d(3, stride=2, padding=1),
            *(ImpalaResidualBlock(channels) for _ in range(num_blocks)),
        )


class ImpalaEncoder(BaseFeaturesExtractor):
    """IMPALA's residual image encoder (Espeholt et al. 2018): ``x / 255 - 0.5`` (the ``/ 255`` is SB3's
    preprocessing), :class:`ImpalaStage` per entry of ``channels``, a final ReLU, flattened in ``(C, H, W)``
    order. ``features_dim = 32 * 11 * 11 = 3,872`` for ``84 x 84`` images.

    :param observation_space: a channel-first image ``Box`` (uint8 in [0, 255] unless ``normalized_image``)
    :param channels: channels of the stages ((16, 32, 32))
    :param num_blocks: residual blocks per stage (2)
    :param normalized_image: the observations are already scaled floats: the ``- 0.5`` shift is skipped (set by the
        policy from ``normalize_images=False``)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        channels: Sequence[int] = (16, 32, 32),
        num_blocks: int = 2,
        normalized_image: bool = False,
    ):
        check_pixel_space(observation_space, normalized_image, type(self).__name__)
        if not channels:
            raise ValueError("ImpalaEncoder needs at least one stage: pass channels such as (16, 32, 32).")
        n_channels, height, width = observation_space.shape
        for _ in channels:  # each stage's pool: s -> ceil(s / 2)
            height, width = (height + 1) // 2, (width + 1) // 2
        super().__init__(observation_space, features_dim=channels[-1] * height * width)
        self.channels, self.num_blocks = tuple(channels), num_blocks
        self.offset = 0.0 if normalized_image else 0.5
        inputs = (n_channels, *channels[:-1])
        self.stages = nn.Sequential(*(ImpalaStage(i, c, num_blocks) for i, c in zip(inputs, channels, strict=True)))
        self.act = nn.ReLU()
        self.apply(drqv2_init)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.act(self.stages(observations - self.offset)).flatten(1)


class ImpalaPolicy(DrQv2Policy):
    """:class:`~sb3_vsimba.baselines.drqv2.DrQv2Policy` with :class:`ImpalaEncoder` as the shared encoder (paper,
    appendix "Metric analysis")."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = ImpalaEncoder, **kwargs: Any
    ):
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
