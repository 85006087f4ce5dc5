"""Network building blocks of V-Simba (paper, section 4.3 "V-Simba Architecture"; spec, "Encoder" and
"Predictor heads").

The encoder keeps its feature maps in ``channels_last`` memory format from the first convolution on. A
LayerNorm over the channel axis is then a plain ``layer_norm`` over the last dimension of an NHWC *view*
(no copy), and the block's two pointwise convolutions are two matrix products on that same view. Written
the textbook way (NCHW, ``permute`` + ``contiguous`` around every LayerNorm) the encoder spends most of its
time copying feature maps.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

#: The constant appended before L2 normalisation (SimbaV2's "shift"); spec, "Predictor heads".
SHIFT_CONSTANT = 3.0


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights (gain 1) and zero biases for every conv and linear layer (spec, "Encoder")."""
    if isinstance(module, (nn.Linear, nn.Conv2d)):
        nn.init.orthogonal_(module.weight, gain=1.0)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def make_layer_norm(dim: int, use_layer_norm: bool = True, affine: bool = True, eps: float = 1e-6) -> nn.Module:
    """A ``LayerNorm`` over the last axis, or ``Identity`` for the paper's "No Normalization Layers" ablation
    (Table 1 (a)); ``affine=False`` is the "LN w/o gamma, beta" ablation (Table 1 (c))."""
    if not use_layer_norm:
        return nn.Identity()
    return nn.LayerNorm(dim, eps=eps, elementwise_affine=affine)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channel axis at each pixel of an ``(N, C, H, W)`` map.

    On a ``channels_last`` input the NHWC permutation is a free view, so the normalisation runs without
    copying the map; the output is ``channels_last`` as well.

    :param num_channels: number of channels ``C``
    :param affine: learnable per-channel scale and bias
    :param eps: numerical epsilon (1e-6, spec)
    """

    def __init__(self, num_channels: int, affine: bool = True, eps: float = 1e-6):
        super().__init__()
        self.norm = nn.LayerNorm(num_channels, eps=eps, elementwise_affine=affine)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def make_channel_norm(num_channels: int, use_layer_norm: bool = True, affine: bool = True) -> nn.Module:
    """:class:`ChannelLayerNorm`, or ``Identity`` when normalisation layers are ablated."""
    return ChannelLayerNorm(num_channels, affine=affine) if use_layer_norm else nn.Identity()


class VSimbaConvBlock(nn.Module):
    """One encoder block (paper, section 4.3 "Encoder", steps 1-5):
    ``y = x + PW2(ReLU(PW1(LN(Conv3x3(x)))))``, then ``MaxPool 2x2/2`` and a channel LayerNorm.

    The pointwise (1x1) convolutions are :class:`~torch.nn.Linear` layers applied to the NHWC view of the
    map: the same function and the same parameters as a 1x1 ``Conv2d``, as one matrix product each.

    :param channels: channels of the input and output (32 in the paper)
    :param expansion: inverted-bottleneck expansion of the pointwise convolutions (4 in the paper)
    :param use_layer_norm: keep the LayerNorms (Table 1 (a) removes them)
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c) removes them)
    :param use_residual: keep the skip connection (Table 1 (d) removes it)
    """

    def __init__(
        self,
        channels: int,
        expansion: int = 4,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
    ):
        super().__init__()
        self.use_residual = use_residual
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, stride=1, padding=1)
        self.norm = make_layer_norm(channels, use_layer_norm, layer_norm_affine)
        self.pointwise1 = nn.Linear(channels, expansion * channels)
        self.act = nn.ReLU()
        self.pointwise2 = nn.Linear(expansion * channels, channels)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.out_norm = make_channel_norm(channels, use_layer_norm, layer_norm_affine)

    def forward(self, x: th.Tensor) -> th.Tensor:
        h = self.conv(x).permute(0, 2, 3, 1)
        h = self.pointwise2(self.act(self.pointwise1(self.norm(h)))).permute(0, 3, 1, 2)
        if self.use_residual:
            h = x + h
        return self.out_norm(self.pool(h))


def encoder_output_size(size: int, num_blocks: int) -> int:
    """Spatial size after the stem (stride-2 conv, then max-pool) and ``num_blocks`` max-pooling blocks."""
    size = (size + 1) // 2  # 3x3 conv, stride 2, padding 1
    for _ in range(num_blocks + 1):  # the stem's pool, then one per block
        size //= 2
    return size


class VSimbaEncoder(BaseFeaturesExtractor):
    """The V-Simba image encoder (paper, section 4.3 and Figure 3; spec, "Encoder").

    ``x / 255 - 0.5`` -> channel LayerNorm -> Conv3x3/2 (C -> 32) -> channel LayerNorm -> MaxPool 2x2/2 ->
    ``num_blocks`` x :class:`VSimbaConvBlock` -> flatten. For ``(9, 84, 84)`` input: 84 -> 42 -> 21 -> 10 -> 5,
    ``features_dim = 5 * 5 * 32 = 800``.

    Accepts channel-first images of any channel count (a frame stack) whose height and width survive the
    downsampling: with the default two blocks, at least 15 pixels on each side (the output size is
    ``floor(ceil(s / 2) / 8)``); smaller images are rejected with an error. SB3 transposes channel-last image
    environments for the policy (``VecTransposeImage``), so both layouts work from ``learn()`` and ``predict()``.
    The ``/ 255`` scaling is SB3's (``normalize_images=True``); already-normalised float images are accepted
    only when the policy is told so (``normalize_images=False``), and then the ``- 0.5`` shift is skipped.

    :param observation_space: a channel-first image ``Box`` (uint8 in [0, 255] unless ``normalized_image``)
    :param hidden_channels: channels of the stem and blocks (32, paper Table 3)
    :param num_blocks: number of encoder blocks (2, paper Table 3)
    :param expansion: pointwise inverted-bottleneck expansion (4, paper section 4.3)
    :param use_layer_norm: keep all LayerNorms (Table 1 (a) "No Normalization Layers" sets False)
    :param input_normalization: keep the input LayerNorm (Table 1 (b) "No Input Normalization" sets False)
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c) sets False)
    :param use_residual: keep the blocks' skip connections (Table 1 (d) sets False)
    :param normalized_image: the observations are already scaled floats (set by the policy from
        ``normalize_images=False``)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        hidden_channels: int = 32,
        num_blocks: int = 2,
        expansion: int = 4,
        use_layer_norm: bool = True,
        input_normalization: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        normalized_image: bool = False,
    ):
        check_image_space(observation_space, normalized_image)
        n_channels, height, width = observation_space.shape
        out_h, out_w = encoder_output_size(height, num_blocks), encoder_output_size(width, num_blocks)
        if out_h < 1 or out_w < 1:
            min_size = 2 ** (num_blocks + 2) - 1
            raise ValueError(
                f"VSimbaEncoder: images of {height}x{width} pixels are too small for {num_blocks} blocks "
                f"(the feature map would be {out_h}x{out_w}); height and width must be at least {min_size}. "
                "Render larger images (the paper uses 84x84) or pass fewer `num_blocks`."
            )
        super().__init__(observation_space, features_dim=hidden_channels * out_h * out_w)
        self.offset = 0.0 if normalized_image else 0.5
        use_input_norm = use_layer_norm and input_normalization
        self.input_norm = make_channel_norm(n_channels, use_input_norm, layer_norm_affine)
        self.stem = nn.Conv2d(n_channels, hidden_channels, kernel_size=3, stride=2, padding=1)
        self.stem_norm = make_channel_norm(hidden_channels, use_layer_norm, layer_norm_affine)
        self.stem_pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.blocks = nn.Sequential(
            *(
                VSimbaConvBlock(hidden_channels, expansion, use_layer_norm, layer_norm_affine, use_residual)
                for _ in range(num_blocks)
            )
        )
        self.apply(orthogonal_init)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        x = observations.contiguous(memory_format=th.channels_last) - self.offset
        x = self.stem_pool(self.stem_norm(self.stem(self.input_norm(x))))
        x = self.blocks(x)
        # Flatten in (C, H, W) order, as a channel-first implementation would.
        return x.flatten(1)


def check_image_space(observation_space: spaces.Space, normalized_image: bool = False) -> None:
    """Raise a ``ValueError`` that names the problem and the fix unless ``observation_space`` is a
    channel-first image the V-Simba encoder can read."""
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
        raise ValueError(
            f"VSimbaEncoder needs image observations of shape (C, H, W), got {observation_space}. "
            "For vector observations use 'MlpPolicy'; for pixels wrap the env with "
            "sb3_vsimba.vec_env.VecPixelObservation or use sb3_vsimba.make_vsimba_env."
        )
    if not is_image_space(observation_space, check_channels=False, normalized_image=normalized_image):
        raise ValueError(
            f"VSimbaEncoder expects uint8 images with bounds [0, 255], got dtype {observation_space.dtype} with "
            f"bounds [{np.min(observation_space.low)}, {np.max(observation_space.high)}]. If the images are already "
            "scaled floats, pass policy_kwargs=dict(normalize_images=False); otherwise emit uint8 frames."
        )
    shape = observation_space.shape
    if int(np.argmin(shape)) != 0:
        raise ValueError(
            f"VSimbaEncoder expects channel-first images (C, H, W), got shape {shape}. SB3 transposes channel-last "
            "image envs automatically inside learn(); outside it, wrap the VecEnv with VecTransposeImage."
        )


class ResidualMLPBlock(nn.Module):
    """Pre-LN residual MLP block ``x + Linear(4h -> h)(ReLU(Linear(h -> 4h)(LN(x))))`` (Simba; spec,
    "Predictor heads").

    :param hidden_dim: width ``h``
    :param use_layer_norm: keep the LayerNorm (Table 1 (a))
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep the skip connection (Table 1 (d))
    """

    def __init__(
        self,
        hidden_dim: int,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
    ):
        super().__init__()
        self.use_residual = use_residual
        self.norm = make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine)
        self.fc1 = nn.Linear(hidden_dim, 4 * hidden_dim)
        self.act = nn.ReLU()
        self.fc2 = nn.Linear(4 * hidden_dim, hidden_dim)

    def forward(self, x: th.Tensor) -> th.Tensor:
        h = self.fc2(self.act(self.fc1(self.norm(x))))
        return x + h if self.use_residual else h


class ResidualMLP(nn.Sequential):
    """The predictor trunk ``(in, hidden, blocks)``: ``Linear(in -> hidden)``, ``LayerNorm`` (no activation),
    ``num_blocks`` x :class:`ResidualMLPBlock`, a final ``LayerNorm`` (paper, section 4.3 "Predictor").

    :param input_dim: input width
    :param hidden_dim: trunk width (128 for the actor, 512 for the critic)
    :param num_blocks: residual blocks (1 for the actor, 2 for the critic)
    :param use_layer_norm: keep the LayerNorms (Table 1 (a))
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep the skip connections (Table 1 (d))
    """

    def __init__(
        self,
        input_dim: int,
        hidden_dim: int,
        num_blocks: int,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
    ):
        super().__init__(
            nn.Linear(input_dim, hidden_dim),
            make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine),
            *(ResidualMLPBlock(hidden_dim, use_layer_norm, layer_norm_affine, use_residual) for _ in range(num_blocks)),
            make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine),
        )
        self.output_dim = hidden_dim


def shift_and_l2_normalize(x: th.Tensor, shift: float = SHIFT_CONSTANT, eps: float = 1e-8) -> th.Tensor:
    """Append the constant ``shift`` and project onto the unit sphere (SimbaV2's input embedding; spec,
    "Predictor heads"): the norm of the result is 1 and the direction still encodes the input's magnitude."""
    x = th.cat([x, th.full_like(x[..., :1], shift)], dim=-1)
    return x / th.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(eps)


class RunningObsNormalizer(nn.Module):
    """Running mean / variance normaliser of vector observations (SimbaV2's state-input normalisation).

    Statistics are buffers (saved with the policy) and change only through :meth:`update`, which VSimbaSAC
    calls with each batch of collected observations; the forward pass is a pure function of them, so the
    actor, the critic and the TD target see the same normalisation within an update.

    :param dim: observation width
    :param epsilon: initial count (as SB3's ``RunningMeanStd``) and variance floor
    :param clip: bound of the normalised values
    """

    def __init__(self, dim: int, epsilon: float = 1e-4, clip: float = 10.0):
        super().__init__()
        self.epsilon = epsilon
        self.clip = clip
        self.register_buffer("obs_mean", th.zeros(dim))
        self.register_buffer("obs_var", th.ones(dim))
        self.register_buffer("obs_count", th.tensor(epsilon, dtype=th.float64))

    @th.no_grad()
    def update(self, batch: th.Tensor) -> None:
        """Merge a batch ``(B, dim)`` into the statistics (Chan et al.'s parallel update, as SB3's
        ``RunningMeanStd``)."""
        batch = batch.reshape(-1, self.obs_mean.shape[0]).to(self.obs_mean.dtype)
        batch_mean, batch_var, batch_count = batch.mean(0), batch.var(0, unbiased=False), batch.shape[0]
        total = self.obs_count + batch_count
        delta = batch_mean - self.obs_mean
        new_mean = self.obs_mean + delta * (batch_count / total).to(delta.dtype)
        m2 = self.obs_var * self.obs_count.to(delta.dtype) + batch_var * batch_count
        m2 = m2 + delta.square() * (self.obs_count * batch_count / total).to(delta.dtype)
        self.obs_mean.copy_(new_mean)
        self.obs_var.copy_(m2 / total.to(delta.dtype))
        self.obs_count.copy_(total)

    def forward(self, x: th.Tensor) -> th.Tensor:
        x = (x - self.obs_mean) / th.sqrt(self.obs_var + self.epsilon)
        return x.clamp(-self.clip, self.clip)


class SimbaStateExtractor(BaseFeaturesExtractor):
    """Vector-observation features for ``MlpPolicy``: running-statistics normalisation, then shift-and-L2-norm
    (SimbaV2's state input; issue "VSimbaSAC", ``MlpPolicy``). ``features_dim = obs_dim + 1``.

    :param observation_space: a flat (or flattenable) ``Box``
    :param input_normalization: keep the normalisation (Table 1 (b) "No Input Normalization" sets False;
        the observations are then only flattened)
    """

    def __init__(self, observation_space: spaces.Box, input_normalization: bool = True):
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(f"SimbaStateExtractor needs a Box observation space, got {observation_space}.")
        dim = math.prod(observation_space.shape)
        self.input_normalization = input_normalization
        super().__init__(observation_space, features_dim=dim + 1 if input_normalization else dim)
        self.normalizer = RunningObsNormalizer(dim)

    def update_statistics(self, observations: th.Tensor) -> None:
        """Feed newly collected observations ``(B, *shape)`` to the running statistics."""
        self.normalizer.update(observations.float().flatten(1))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        x = observations.float().flatten(1)
        if not self.input_normalization:
            return x
        return shift_and_l2_normalize(self.normalizer(x))


class VSimbaCombinedExtractor(BaseFeaturesExtractor):
    """``MultiInputPolicy`` features for ``Dict`` observations: a :class:`VSimbaEncoder` per image key, and the
    vector keys concatenated (in sorted key order) through one :class:`SimbaStateExtractor`; the parts are
    concatenated, images first.

    :param observation_space: a ``Dict`` of image and vector ``Box`` spaces
    :param normalized_image: image keys hold already-scaled floats
    :param encoder_kwargs: keyword arguments of each :class:`VSimbaEncoder`
    :param input_normalization: forwarded to the encoders and the vector extractor (Table 1 (b))
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        normalized_image: bool = False,
        input_normalization: bool = True,
        **encoder_kwargs,
    ):
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"MultiInputPolicy needs a Dict observation space, got {observation_space}.")
        image_keys = sorted(k for k, s in observation_space.spaces.items() if is_image_space(s, normalized_image=True))
        vector_keys = sorted(k for k in observation_space.spaces if k not in image_keys)
        encoders = {
            key: VSimbaEncoder(
                observation_space[key],
                normalized_image=normalized_image,
                input_normalization=input_normalization,
                **encoder_kwargs,
            )
            for key in image_keys
        }
        vector_dim = sum(math.prod(observation_space[k].shape) for k in vector_keys)
        vector_space = spaces.Box(-np.inf, np.inf, (vector_dim,), np.float32)
        vector = SimbaStateExtractor(vector_space, input_normalization) if vector_keys else None
        features_dim = sum(e.features_dim for e in encoders.values()) + (vector.features_dim if vector else 0)
        super().__init__(observation_space, features_dim=features_dim)
        self.image_keys, self.vector_keys = image_keys, vector_keys
        self.encoders = nn.ModuleDict(encoders)
        self.vector = vector

    def _vector_input(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([observations[k].float().flatten(1) for k in self.vector_keys], dim=1)

    def update_statistics(self, observations: dict[str, th.Tensor]) -> None:
        """Feed newly collected observations to the vector keys' running statistics."""
        if self.vector is not None:
            self.vector.update_statistics(self._vector_input(observations))

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        parts = [self.encoders[k](observations[k]) for k in self.image_keys]
        if self.vector is not None:
            parts.append(self.vector(self._vector_input(observations)))
        return th.cat(parts, dim=1)
