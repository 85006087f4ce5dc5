"""Network building blocks of V-Simba (paper, section 4.3 "V-Simba Architecture"; docs/recipe.md, Encoder and
Predictor heads).

The encoder keeps its feature maps in ``channels_last`` memory format from the first convolution on. A
LayerNorm over the channel axis is then a plain ``layer_norm`` over the last dimension of an NHWC *view*
(no copy), and the block's two pointwise convolutions are two matrix products on that same view. Written
the textbook way (NCHW, ``permute`` + ``contiguous`` around every LayerNorm) the encoder spends most of its
time copying feature maps.

The input end, where the maps are largest (``(B, 9, 84, 84)``), computes the same function with fewer passes
over them (``tests/test_fast_path.py`` checks it against the textbook encoder):

- a LayerNorm ignores a constant shift and turns a scale into its epsilon, so
  ``LN(x / 255 - 0.5; eps) = LN(x; 255^2 eps)``: uint8 pixels are normalised as they are, without the
  ``/ 255`` and ``- 0.5`` passes (policies hand them over unscaled, see ``scales_uint8_images``);
- the input LayerNorm's per-channel scale and bias are folded into the stem convolution (a convolution is
  linear in its input): ``conv(w * xhat + b) = conv_{W * w}(xhat) + conv_W(b)``, the second term a
  constant map except on the edges that read the zero padding. ``xhat`` then needs no gradient, which saves
  the stem convolution's input gradient and the LayerNorm backward.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from sb3_vsimba.errors import InvalidValueError

#: The constant appended before L2 normalisation (SimbaV2's "shift"); docs/recipe.md, Predictor heads.
SHIFT_CONSTANT = 3.0


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights (gain 1) and zero biases for every conv and linear layer (docs/recipe.md, Encoder).

    :param module: a module, as ``nn.Module.apply`` passes it; other modules than ``Linear`` and ``Conv2d`` are left as
        they are
    """
    if isinstance(module, (nn.Linear, nn.Conv2d)):
        nn.init.orthogonal_(module.weight, gain=1.0)
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def make_layer_norm(dim: int, use_layer_norm: bool = True, affine: bool = True, eps: float = 1e-6) -> nn.Module:
    """A ``LayerNorm`` over the last axis, or ``Identity`` for the paper's "No Normalization Layers" ablation
    (Table 1 (a)); ``affine=False`` is the "LN w/o gamma, beta" ablation (Table 1 (c)).

    :param dim: size of the normalised last axis
    :param use_layer_norm: ``False`` returns ``Identity``
    :param affine: learnable scale and bias
    :param eps: numerical epsilon (1e-6, docs/recipe.md, Encoder)
    :return: the normalisation module
    """
    if not use_layer_norm:
        return nn.Identity()
    return nn.LayerNorm(dim, eps=eps, elementwise_affine=affine)


class ChannelAffine(nn.Module):
    """A learnable scale and bias per channel of an ``(N, C, H, W)`` map (initialised to 1 and 0): the affine of
    :class:`ShiftL2Norm`, whose normalisation has none of its own, held where :class:`InputNorm` finds it.

    :param num_channels: number of channels ``C``
    :param affine: ``False`` keeps no parameters (the identity)
    """

    def __init__(self, num_channels: int, affine: bool = True):
        super().__init__()
        self.weight = nn.Parameter(th.ones(num_channels)) if affine else None
        self.bias = nn.Parameter(th.zeros(num_channels)) if affine else None

    def forward(self, x: th.Tensor) -> th.Tensor:
        if self.weight is None or self.bias is None:
            return x
        return x * self.weight.view(1, -1, 1, 1) + self.bias.view(1, -1, 1, 1)


class InputNorm(nn.Module):
    """A normalisation around ``self.norm`` whose scale and bias the encoder can fold into the stem convolution: it
    exposes them and the number of channels it outputs; each subclass's ``standardize(x, scale, offset)`` is the
    normalisation of ``x / scale - offset`` before them."""

    norm: nn.LayerNorm | nn.GroupNorm | ChannelAffine
    #: Channels of the output (the stem convolution's input).
    out_channels: int

    @property
    def weight(self) -> nn.Parameter | None:
        return self.norm.weight

    @property
    def bias(self) -> nn.Parameter | None:
        return self.norm.bias


class ChannelLayerNorm(InputNorm):
    """LayerNorm over the channel axis at each pixel of an ``(N, C, H, W)`` map.

    On a ``channels_last`` input the NHWC permutation is a free view, so the normalisation runs without
    copying the map; the output is ``channels_last`` as well.

    As the encoder's input normalisation (``input_normalization="channel"``, the public port's) it keeps hue and
    the differences between stacked frames, but maps every pixel whose channels are equal (gray, white, black, any
    single-channel image) to one value: such content is invisible behind it (docs/recipe.md, Encoder).

    :param num_channels: number of channels ``C``
    :param affine: learnable per-channel scale and bias
    :param eps: numerical epsilon (1e-6, docs/recipe.md, Encoder)
    """

    def __init__(self, num_channels: int, affine: bool = True, eps: float = 1e-6):
        super().__init__()
        self.norm = nn.LayerNorm(num_channels, eps=eps, elementwise_affine=affine)
        self.out_channels = num_channels

    def standardize(self, x: th.Tensor, scale: float = 1.0, offset: float = 0.0) -> th.Tensor:
        """The normalisation of ``x / scale - offset`` before the affine, computed from ``x`` itself: a LayerNorm
        ignores a shift and turns a scale into its epsilon, ``LN(x / s - o; eps) = LN(x; s^2 eps)``.

        :param x: an ``(N, C, H, W)`` map (``channels_last`` for a copy-free view)
        :param scale: the divisor of the input (255 for uint8 pixels)
        :param offset: subtracted after the division (no effect here)
        :return: the standardised map, ``channels_last`` when ``x`` is
        """
        eps = self.norm.eps * scale**2
        return F.layer_norm(x.permute(0, 2, 3, 1), self.norm.normalized_shape, eps=eps).permute(0, 3, 1, 2)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class ShiftChannelLayerNorm(InputNorm):
    """The paper footnote's "shift-and-LN" read literally on images (paper, section 4.1, footnote): the constant
    ``shift`` (SimbaV2's) is appended to each pixel's channels, then a LayerNorm over the ``C + 1`` values; the output
    has ``C + 1`` channels (``input_normalization="shift"``). SimbaV2 itself divides by the l2 norm instead
    (:class:`ShiftL2Norm`, ``"shift-l2"``), which keeps brightness where this does not.

    What it keeps: a LayerNorm of ``[x, c]`` depends only on the direction of ``x - c`` (the pixel's channels minus
    the shift), not on its length. A coloured pixel's brightness moves that direction, so hue, saturation and their
    brightness survive. A pixel whose channels are equal (gray, a single channel, a static gray pixel across stacked
    frames) keeps only the sign of ``value - shift``; with the shift 3.0 and pixels scaled to ``[-0.5, 0.5]`` that sign
    never changes, so such content is as invisible as behind :class:`ChannelLayerNorm`, except where ``|value -
    shift|`` comes down to the epsilon (never, here).

    :param num_channels: number of input channels ``C``
    :param affine: learnable scale and bias of the ``C + 1`` outputs
    :param shift: the appended constant (3.0, SimbaV2's), in the units of the scaled pixels (``x / 255 - 0.5``)
    :param eps: numerical epsilon (1e-6, docs/recipe.md, Encoder)
    """

    def __init__(self, num_channels: int, affine: bool = True, shift: float = SHIFT_CONSTANT, eps: float = 1e-6):
        super().__init__()
        self.shift = shift
        self.norm = nn.LayerNorm(num_channels + 1, eps=eps, elementwise_affine=affine)
        self.out_channels = num_channels + 1

    def standardize(self, x: th.Tensor, scale: float = 1.0, offset: float = 0.0) -> th.Tensor:
        """The normalisation of ``[x / scale - offset, shift]`` before the affine, computed as that of
        ``[x, scale * (shift + offset)]`` with epsilon ``scale^2 eps`` (the same value: a LayerNorm of ``a * y + b``
        with epsilon ``a^2 eps`` is that of ``y``).

        :param x: an ``(N, C, H, W)`` map (``channels_last`` for a copy-free view)
        :param scale: the divisor of the input (255 for uint8 pixels)
        :param offset: subtracted after the division (0.5 for pixels)
        :return: the standardised ``(N, C + 1, H, W)`` map, ``channels_last``
        """
        hwc = x.permute(0, 2, 3, 1)
        constant = hwc.new_full((*hwc.shape[:-1], 1), scale * (self.shift + offset))
        eps = self.norm.eps * scale**2
        return F.layer_norm(th.cat([hwc, constant], dim=-1), self.norm.normalized_shape, eps=eps).permute(0, 3, 1, 2)

    def forward(self, x: th.Tensor) -> th.Tensor:
        hwc = x.permute(0, 2, 3, 1)
        return self.norm(th.cat([hwc, hwc.new_full((*hwc.shape[:-1], 1), self.shift)], dim=-1)).permute(0, 3, 1, 2)


class ShiftL2Norm(InputNorm):
    """SimbaV2's shift-and-l2 on each pixel (``input_normalization="shift-l2"``): the constant ``shift`` is appended to
    the pixel's scaled channels and the ``C + 1`` values are divided by their l2 norm, then a learnable scale and
    bias per output channel (the affine every input normalisation of the encoder has). It is the state path's
    :func:`shift_and_l2_normalize`, applied per pixel; the output has ``C + 1`` channels.

    What it keeps: the direction of ``[x, c]`` changes with ``x``'s length as well as its direction, so a gray pixel's
    value rises with its level (``[g, g, g, c] / sqrt(3 g^2 + c^2)``), a single channel keeps its value, and a
    coloured pixel keeps hue and brightness. Unlike a LayerNorm it does not subtract the pixel's mean, so nothing of
    the pixel is normalised away except its overall length.

    :param num_channels: number of input channels ``C``
    :param affine: learnable scale and bias of the ``C + 1`` outputs
    :param shift: the appended constant (3.0, SimbaV2's), in the units of the scaled pixels (``x / 255 - 0.5``)
    :param eps: floor of the norm (1e-8, as :func:`shift_and_l2_normalize`)
    """

    def __init__(self, num_channels: int, affine: bool = True, shift: float = SHIFT_CONSTANT, eps: float = 1e-8):
        super().__init__()
        self.shift, self.eps = shift, eps
        self.norm = ChannelAffine(num_channels + 1, affine=affine)
        self.out_channels = num_channels + 1

    def standardize(self, x: th.Tensor, scale: float = 1.0, offset: float = 0.0) -> th.Tensor:
        """The shift-and-l2 of ``x / scale - offset`` before the affine, computed as that of
        ``[x - scale * offset, scale * shift]`` (l2 normalisation ignores a common positive factor).

        :param x: an ``(N, C, H, W)`` map (``channels_last`` for a copy-free view)
        :param scale: the divisor of the input (255 for uint8 pixels)
        :param offset: subtracted after the division (0.5 for pixels)
        :return: the ``(N, C + 1, H, W)`` map, ``channels_last``
        """
        hwc = x.permute(0, 2, 3, 1)
        if offset:
            hwc = hwc - scale * offset
        constant = hwc.new_full((*hwc.shape[:-1], 1), scale * self.shift)
        return F.normalize(th.cat([hwc, constant], dim=-1), dim=-1, eps=self.eps * scale).permute(0, 3, 1, 2)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(self.standardize(x))


class FrameLayerNorm(InputNorm):
    """LayerNorm over each sample's whole ``(C, H, W)`` input, with a learnable scale and bias per channel
    (``GroupNorm`` with one group; ``input_normalization="frame"``).

    It keeps brightness outright: a pixel is measured against the mean and spread of its whole frame stack, so a
    white square on a black background, a gray arm on a gray table (of another gray) or a single-channel depth image
    stay visible. Only an affine change of the whole observation (a global exposure and contrast) is normalised away.

    :param num_channels: number of channels ``C``
    :param affine: learnable per-channel scale and bias
    :param eps: numerical epsilon (1e-6, as the channel LayerNorm's)
    """

    def __init__(self, num_channels: int, affine: bool = True, eps: float = 1e-6):
        super().__init__()
        self.norm = nn.GroupNorm(1, num_channels, eps=eps, affine=affine)
        self.out_channels = num_channels

    def standardize(self, x: th.Tensor, scale: float = 1.0, offset: float = 0.0) -> th.Tensor:
        """The normalisation of ``x / scale - offset`` before the affine: that of ``x`` with epsilon
        ``scale^2 eps``.

        :param x: an ``(N, C, H, W)`` map
        :param scale: the divisor of the input (255 for uint8 pixels)
        :param offset: subtracted after the division (no effect here)
        :return: the standardised map
        """
        return F.group_norm(x, 1, eps=self.norm.eps * scale**2)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(x)


#: The encoder's image input normalisations (``input_normalization``; docs/recipe.md, Encoder).
IMAGE_INPUT_NORMALIZATIONS: dict[str, type[InputNorm]] = {
    "channel": ChannelLayerNorm,
    "shift": ShiftChannelLayerNorm,
    "frame": FrameLayerNorm,
    "shift-l2": ShiftL2Norm,
}
#: What ``input_normalization="auto"`` means where nothing tells the paper's envs apart (a policy or an encoder
#: built on its own): the normalisation that keeps brightness. ``VSimbaSAC`` resolves ``"auto"`` to ``"channel"`` on
#: the paper's envs with colour frames (``sb3_vsimba.guards``), so their runs compute what the paper's port computes.
AUTO_IMAGE_INPUT_NORMALIZATION = "frame"
#: The per-pixel LayerNorms, which map every pixel whose channels are equal (gray, white, black, a single channel) to
#: one value: content of that kind is invisible behind them.
GRAY_BLIND_INPUT_NORMALIZATIONS = frozenset({"channel", "shift"})


def image_input_normalization(value: bool | str) -> str | None:
    """The encoder's input normalisation named by ``input_normalization``.

    :param value: ``"channel"``, ``"shift"``, ``"frame"``, ``"shift-l2"``, ``"auto"``
        (:data:`AUTO_IMAGE_INPUT_NORMALIZATION`), ``True`` (``"channel"``, what the encoder computed before the other
        choices existed) or ``False`` (none: Table 1 (b))
    :return: a key of :data:`IMAGE_INPUT_NORMALIZATIONS`, or ``None`` for no input normalisation
    """
    if value is True:
        return "channel"
    if value is False:
        return None
    if value == "auto":
        return AUTO_IMAGE_INPUT_NORMALIZATION
    if isinstance(value, str) and value in IMAGE_INPUT_NORMALIZATIONS:
        return value
    raise InvalidValueError(
        f"input_normalization={value!r} is not an image input normalisation: pass 'auto' (the default), "
        f"{', '.join(repr(k) for k in IMAGE_INPUT_NORMALIZATIONS)}, True (= 'channel') or False (none, Table 1 (b))."
    )


def make_channel_norm(num_channels: int, use_layer_norm: bool = True, affine: bool = True) -> nn.Module:
    """:class:`ChannelLayerNorm`, or ``Identity`` when normalisation layers are ablated.

    :param num_channels: number of channels ``C``
    :param use_layer_norm: ``False`` returns ``Identity`` (Table 1 (a))
    :param affine: learnable per-channel scale and bias (Table 1 (c) sets False)
    :return: the normalisation module
    """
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
    """Spatial size after the stem (stride-2 conv, then max-pool) and ``num_blocks`` max-pooling blocks.

    :param size: input height or width in pixels
    :param num_blocks: number of encoder blocks
    :return: the output height or width (0 when the input is too small)
    """
    size = (size + 1) // 2  # 3x3 conv, stride 2, padding 1
    for _ in range(num_blocks + 1):  # the stem's pool, then one per block
        size //= 2
    return size


class AddOnEdges(th.autograd.Function):
    """``maps + edges`` in place, for a ``(1, C, H, W)`` ``edges`` that is zero except on the given edge rows and
    columns of the ``(B, C, H, W)`` ``maps``.

    Written by hand because autograd treats in-place additions to slices as copies of the whole gradient
    (``CopySlices``), and an out-of-place addition of the full map costs a pass over ``maps`` and a batch
    reduction of its gradient; here the gradient of ``maps`` passes through and that of ``edges`` is summed over
    the edge rows and columns only. The slices are taken on NHWC views, contiguous for ``channels_last`` maps.
    """

    @staticmethod
    def forward(ctx, maps: th.Tensor, edges: th.Tensor, rows: list[slice], cols: list[slice]) -> th.Tensor:
        ctx.rows, ctx.cols = rows, cols
        ctx.mark_dirty(maps)
        maps_hwc, edges_hwc = maps.permute(0, 2, 3, 1), edges.permute(0, 2, 3, 1)
        for index in AddOnEdges._regions(maps.shape[2], rows, cols):
            maps_hwc[index] += edges_hwc[index]
        return maps

    @staticmethod
    def backward(ctx, grad: th.Tensor) -> tuple[th.Tensor, th.Tensor | None, None, None]:
        grad_edges = None
        if ctx.needs_input_grad[1]:
            grad_edges = grad.new_zeros((1, *grad.shape[1:]))
            grad_hwc, grad_edges_hwc = grad.permute(0, 2, 3, 1), grad_edges.permute(0, 2, 3, 1)
            for index in AddOnEdges._regions(grad.shape[2], ctx.rows, ctx.cols):
                grad_edges_hwc[index] = grad_hwc[index].sum(0, keepdim=True)
        return grad, grad_edges, None, None

    @staticmethod
    def _regions(height: int, rows: list[slice], cols: list[slice]) -> list[tuple[slice, ...]]:
        """Disjoint ``(N, H, W, C)`` index regions: the edge rows, then the edge columns between them."""
        inner_rows = slice(1, height - (len(rows) - 1))
        return [(slice(None), r) for r in rows] + [(slice(None), inner_rows, c) for c in cols]


def padded_edges(size: int, out_size: int) -> list[slice]:
    """The output rows (or columns) of a 3x3, stride-2, padding-1 convolution over ``size`` input rows that read
    the zero padding: the first, and the last when ``size`` is odd.

    :param size: input rows (or columns)
    :param out_size: output rows (or columns) of the convolution
    :return: one slice per edge row (or column)
    """
    edges = [slice(0, 1)]
    if 2 * (out_size - 1) + 1 >= size:
        edges.append(slice(out_size - 1, out_size))
    return edges


class VSimbaEncoder(BaseFeaturesExtractor):
    """The V-Simba image encoder (paper, section 4.3 and Figure 3; docs/recipe.md, Encoder).

    ``x / 255 - 0.5`` -> input normalisation -> Conv3x3/2 (C -> 32) -> channel LayerNorm -> MaxPool 2x2/2 ->
    ``num_blocks`` x :class:`VSimbaConvBlock` -> flatten. For ``(9, 84, 84)`` input: 84 -> 42 -> 21 -> 10 -> 5,
    ``features_dim = 5 * 5 * 32 = 800``.

    The input normalisation is one of :data:`IMAGE_INPUT_NORMALIZATIONS`: the public port's per-pixel channel
    LayerNorm (``"channel"``: blind to gray content), the paper footnote's "shift-and-LN" read as a LayerNorm after
    the shift (``"shift"``: blind to gray content too, see :class:`ShiftChannelLayerNorm`), SimbaV2's own per-pixel
    shift and l2 normalisation (``"shift-l2"``: keeps brightness, :class:`ShiftL2Norm`) or a LayerNorm over the whole
    frame stack (``"frame"``: keeps brightness). ``"auto"`` is ``"frame"`` here; ``VSimbaSAC`` makes it ``"channel"``
    on the paper's envs with colour frames (docs/recipe.md, Encoder).

    Accepts channel-first images of any channel count (a frame stack) whose height and width survive the
    downsampling: with the default two blocks, at least 15 pixels on each side (the output size is
    ``floor(ceil(s / 2) / 8)``); smaller images are rejected with an error. SB3 transposes channel-last image
    environments for the policy (``VecTransposeImage``), so both layouts work from ``learn()`` and ``predict()``.
    The ``/ 255`` scaling is SB3's (``normalize_images=True``); already-normalised float images are accepted
    only when the policy is told so (``normalize_images=False``), and then the ``- 0.5`` shift is skipped.
    The encoder also takes the uint8 pixels themselves (``scales_uint8_images``: V-Simba's policies pass them
    unscaled) and then computes the same function without the scaling passes (see the module docstring).

    :param observation_space: a channel-first image ``Box`` (uint8 in [0, 255] unless ``normalized_image``)
    :param hidden_channels: channels of the stem and blocks (32, paper Table 2)
    :param num_blocks: number of encoder blocks (2, paper Table 2)
    :param expansion: pointwise inverted-bottleneck expansion (4, paper section 4.3)
    :param use_layer_norm: keep all LayerNorms (Table 1 (a) "No Normalization Layers" sets False)
    :param input_normalization: the input normalisation: ``"auto"``, ``"channel"``, ``"shift"``, ``"frame"``, ``True``
        (``"channel"``) or ``False`` (Table 1 (b) "No Input Normalization"); see :func:`image_input_normalization`
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c) sets False)
    :param use_residual: keep the blocks' skip connections (Table 1 (d) sets False)
    :param normalized_image: the observations are already scaled floats (set by the policy from
        ``normalize_images=False``)
    :param features_dim: output width (SB3's ``features_extractor_kwargs=dict(features_dim=N)``). ``None`` or the
        natural size (``hidden_channels`` times the final map's area) keeps the paper's encoder; another value adds
        ``Linear(natural -> N)`` and a LayerNorm after the flatten, which is not the paper's architecture
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        hidden_channels: int = 32,
        num_blocks: int = 2,
        expansion: int = 4,
        use_layer_norm: bool = True,
        input_normalization: bool | str = "auto",
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        normalized_image: bool = False,
        features_dim: int | None = None,
    ):
        input_mode = image_input_normalization(input_normalization)
        check_image_space(observation_space, normalized_image)
        n_channels, height, width = observation_space.shape
        out_h, out_w = encoder_output_size(height, num_blocks), encoder_output_size(width, num_blocks)
        if out_h < 1 or out_w < 1:
            min_size = 2 ** (num_blocks + 2) - 1
            raise InvalidValueError(
                f"VSimbaEncoder: images of {height}x{width} pixels are too small for {num_blocks} blocks "
                f"(the feature map would be {out_h}x{out_w}); height and width must be at least {min_size}. "
                "Render larger images (the paper uses 84x84) or pass fewer `num_blocks`."
            )
        natural_dim = hidden_channels * out_h * out_w
        if features_dim is not None and features_dim < 1:
            raise InvalidValueError(f"VSimbaEncoder: features_dim must be a positive int or None, got {features_dim}.")
        super().__init__(observation_space, features_dim=features_dim or natural_dim)
        self.offset = 0.0 if normalized_image else 0.5
        #: The input normalisation in use (a key of :data:`IMAGE_INPUT_NORMALIZATIONS`), ``None`` without one.
        self.input_normalization = input_mode if use_layer_norm else None
        self.input_norm: nn.Module = nn.Identity()
        if self.input_normalization is not None:
            self.input_norm = IMAGE_INPUT_NORMALIZATIONS[self.input_normalization](n_channels, affine=layer_norm_affine)
        stem_in = self.input_norm.out_channels if isinstance(self.input_norm, InputNorm) else n_channels
        self.stem = nn.Conv2d(stem_in, hidden_channels, kernel_size=3, stride=2, padding=1)
        self.stem_norm = make_channel_norm(hidden_channels, use_layer_norm, layer_norm_affine)
        self.stem_pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.blocks = nn.Sequential(
            *(
                VSimbaConvBlock(hidden_channels, expansion, use_layer_norm, layer_norm_affine, use_residual)
                for _ in range(num_blocks)
            )
        )
        self.projection: nn.Module | None = None
        if self.features_dim != natural_dim:
            self.projection = nn.Sequential(
                nn.Linear(natural_dim, self.features_dim),
                make_layer_norm(self.features_dim, use_layer_norm, layer_norm_affine),
            )
        self.apply(orthogonal_init)
        # Elements per sample of the largest map: the input, the stem's output or the first block's expansion.
        stem_h, stem_w = (height + 1) // 2, (width + 1) // 2
        expanded = expansion * hidden_channels * (stem_h // 2) * (stem_w // 2) if num_blocks else 0
        self._largest_map = max(n_channels * height * width, hidden_channels * stem_h * stem_w, expanded)

    def switch_input_normalization(self, mode: str) -> None:
        """Replace the input normalisation by ``mode`` in place, keeping its learned scale and bias (the same
        parameter objects, so optimisers and state-dict keys stay valid). Only between normalisations with the same
        output channels and parameters: ``"channel"`` and ``"frame"``, the two that ``"auto"`` chooses from.

        :param mode: a key of :data:`IMAGE_INPUT_NORMALIZATIONS`
        """
        old = self.input_norm
        if not isinstance(old, (ChannelLayerNorm, FrameLayerNorm)) or mode not in ("channel", "frame"):
            raise InvalidValueError(
                f"VSimbaEncoder: input_normalization {self.input_normalization!r} cannot become {mode!r} in place "
                "(only 'channel' and 'frame' share their parameters): build a new model with it."
            )
        new = IMAGE_INPUT_NORMALIZATIONS[mode](old.out_channels, affine=old.weight is not None)
        if old.weight is not None:
            new.norm.weight, new.norm.bias = old.norm.weight, old.norm.bias
        self.input_norm, self.input_normalization = new.to(self.stem.weight.device), mode

    def normalized_input(self, observations: th.Tensor) -> th.Tensor:
        """The input normalisation's output (after its scale and bias) for ``observations`` as :meth:`forward` takes
        them: what the stem convolution sees, for diagnostics.

        :param observations: uint8 pixels, or images scaled to [0, 1]
        :return: the ``(B, C', H, W)`` map
        """
        x = observations.to(self.stem.weight.dtype)
        x = x / 255.0 - self.offset if observations.dtype == th.uint8 else x - self.offset
        return self.input_norm(x.contiguous(memory_format=th.channels_last))

    #: uint8 images may be passed unscaled: the encoder maps them to ``x / 255`` itself (see the module docstring).
    scales_uint8_images = True
    #: On the CPU, a batch goes through the encoder in chunks whose largest feature map takes at most this many
    #: bytes (0: whole batches). glibc hands freed blocks above 32 MB back to the OS, so batch-sized maps (65 MB at
    #: batch 256) would be page-faulted in afresh at every call; chunk-sized ones are recycled. The extra parallel
    #: regions cost more than that on an oversubscribed CPU with OpenMP's default spinning waits
    #: (``OMP_WAIT_POLICY=PASSIVE`` fixes it), and where the allocator keeps freed memory anyway
    #: (``MALLOC_MMAP_MAX_=0``) chunks do not pay: set 0 there. Timings by chunk size, thread count and allocator:
    #: benchmarks/README.md, "What makes (a) fast". The samples are independent: same result.
    cpu_chunk_bytes = 16 * 2**20

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """Features ``(B, features_dim)`` of images scaled to [0, 1] (SB3's preprocessing) or of uint8 pixels."""
        chunk = self._chunk_size(observations)
        if chunk < observations.shape[0]:
            return th.cat([self._features(part) for part in observations.split(chunk)])
        return self._features(observations)

    def _chunk_size(self, observations: th.Tensor) -> int:
        # torch.compile plans its own memory: chunks would only multiply its graphs.
        if observations.device.type != "cpu" or self.cpu_chunk_bytes <= 0 or th.compiler.is_compiling():
            return observations.shape[0]
        return max(1, self.cpu_chunk_bytes // (self._largest_map * self.stem.weight.element_size()))

    def _features(self, observations: th.Tensor) -> th.Tensor:
        raw = observations.dtype == th.uint8
        x = observations.to(self.stem.weight.dtype if raw else observations.dtype, memory_format=th.channels_last)
        if self.input_normalization is not None:
            x = self._normalized_stem(x, scale=255.0 if raw else 1.0)
        else:
            x = self.stem(x / 255.0 - self.offset if raw else x - self.offset)
        x = self.blocks(self.stem_pool(self.stem_norm(x)))
        # Flatten in (C, H, W) order, as a channel-first implementation would.
        x = x.flatten(1)
        return x if self.projection is None else self.projection(x)

    def _normalized_stem(self, x: th.Tensor, scale: float) -> th.Tensor:
        """``stem(input_norm(x / scale - offset))`` computed with the input normalisation's affine folded into the
        stem convolution (module docstring); ``x`` is ``channels_last``."""
        norm = self.input_norm
        x_hat = norm.standardize(x, scale, self.offset)
        stem = self.stem
        if norm.weight is None:
            return stem(x_hat)
        weight = stem.weight * norm.weight.view(1, -1, 1, 1)
        # conv_W of the constant bias image: one value per output channel inside (it joins the stem's bias), other
        # values on the edges that read the zero padding.
        bias_image = norm.bias.view(1, -1, 1, 1).expand(1, -1, *x_hat.shape[2:])
        bias_map = F.conv2d(bias_image, stem.weight, None, stem.stride, stem.padding)
        inside = bias_map[:, :, 1, 1]
        out = F.conv2d(x_hat, weight, stem.bias + inside[0], stem.stride, stem.padding)
        edges = bias_map - inside[:, :, None, None]
        if th.compiler.is_compiling():
            return out + edges  # fused into the convolution's epilogue by the compiler
        rows, cols = padded_edges(x.shape[2], out.shape[2]), padded_edges(x.shape[3], out.shape[3])
        return AddOnEdges.apply(out, edges, rows, cols)


class ImageSpaceError(InvalidValueError, AssertionError):
    """A space an image encoder cannot read: a ``ValueError``, and an ``AssertionError`` as SB3's ``NatureCNN``
    raises for the same spaces (code written for SB3, its tests included, catches that)."""


def check_image_space(observation_space: spaces.Space, normalized_image: bool = False) -> None:
    """Raise a ``ValueError`` that names the problem and the fix unless ``observation_space`` is a
    channel-first image the V-Simba encoder can read (:class:`ImageSpaceError` where SB3's ``NatureCNN`` would
    fail its assertion).

    :param observation_space: the space to check
    :param normalized_image: the images are already scaled floats (``normalize_images=False``)
    """
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
        raise ImageSpaceError(
            f"VSimbaEncoder needs image observations of shape (C, H, W), got {observation_space}. "
            "For vector observations use 'MlpPolicy'; for pixels wrap the env with "
            "sb3_vsimba.vec_env.VecPixelObservation or use sb3_vsimba.make_vsimba_env."
        )
    if not is_image_space(observation_space, check_channels=False, normalized_image=normalized_image):
        raise ImageSpaceError(
            f"VSimbaEncoder expects uint8 images with bounds [0, 255], got dtype {observation_space.dtype} with "
            f"bounds [{np.min(observation_space.low)}, {np.max(observation_space.high)}]. If the images are already "
            "scaled floats, pass policy_kwargs=dict(normalize_images=False); otherwise emit uint8 frames."
        )
    shape = observation_space.shape
    if int(np.argmin(shape)) != 0:
        raise InvalidValueError(
            f"VSimbaEncoder expects channel-first images (C, H, W), got shape {shape}. SB3 transposes channel-last "
            "image envs automatically inside learn(); outside it, wrap the VecEnv with VecTransposeImage."
        )


class ResidualMLPBlock(nn.Module):
    """Pre-LN residual MLP block ``x + Linear(4h -> h)(ReLU(Linear(h -> 4h)(LN(x))))`` (Simba;
    docs/recipe.md, Predictor heads).

    :param hidden_dim: width ``h``
    :param use_layer_norm: keep the LayerNorm (Table 1 (a))
    :param layer_norm_affine: learnable LayerNorm scale and bias (Table 1 (c))
    :param use_residual: keep the skip connection (Table 1 (d))
    :param activation_fn: the activation between the two linear layers (ReLU in the paper)
    """

    def __init__(
        self,
        hidden_dim: int,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        self.use_residual = use_residual
        self.norm = make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine)
        self.fc1 = nn.Linear(hidden_dim, 4 * hidden_dim)
        self.act = activation_fn()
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
    :param activation_fn: the blocks' activation (ReLU in the paper; SB3's ``activation_fn``)
    """

    def __init__(
        self,
        input_dim: int,
        hidden_dim: int,
        num_blocks: int,
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
    ):
        super().__init__(
            nn.Linear(input_dim, hidden_dim),
            make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine),
            *(
                ResidualMLPBlock(hidden_dim, use_layer_norm, layer_norm_affine, use_residual, activation_fn)
                for _ in range(num_blocks)
            ),
            make_layer_norm(hidden_dim, use_layer_norm, layer_norm_affine),
        )
        self.output_dim = hidden_dim


def shift_and_l2_normalize(x: th.Tensor, shift: float = SHIFT_CONSTANT, eps: float = 1e-8) -> th.Tensor:
    """Append the constant ``shift`` and project onto the unit sphere (SimbaV2's input embedding; docs/recipe.md,
    Predictor heads): the norm of the result is 1 and the direction still encodes the input's magnitude.

    :param x: ``(..., D)`` inputs
    :param shift: the appended constant (3.0)
    :param eps: floor of the norm
    :return: ``(..., D + 1)`` unit-norm vectors
    """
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
    (SimbaV2's state input; docs/recipe.md, ``MlpPolicy``). ``features_dim = obs_dim + 1``.

    :param observation_space: a flat (or flattenable) ``Box``
    :param input_normalization: keep the normalisation (``True`` or ``"auto"``; Table 1 (b) "No Input
        Normalization" sets False: the observations are then only flattened). The image normalisations'
        names are refused: they configure an image encoder, which this extractor is not
    """

    def __init__(self, observation_space: spaces.Box, input_normalization: bool | str = True):
        if not isinstance(observation_space, spaces.Box):
            raise InvalidValueError(f"SimbaStateExtractor needs a Box observation space, got {observation_space}.")
        if not (isinstance(input_normalization, bool) or input_normalization == "auto"):
            raise InvalidValueError(
                f"input_normalization={input_normalization!r} names an image input normalisation, but the observations "
                f"{observation_space} are vectors (SimbaStateExtractor, MlpPolicy): pass True or 'auto' (running "
                "statistics and shift-and-L2-norm) or False (Table 1 (b))."
            )
        dim = math.prod(observation_space.shape)
        input_normalization = input_normalization is not False
        self.input_normalization = input_normalization
        super().__init__(observation_space, features_dim=dim + 1 if input_normalization else dim)
        self.normalizer = RunningObsNormalizer(dim)

    def update_statistics(self, observations: th.Tensor) -> None:
        """Feed newly collected observations to the running statistics.

        :param observations: ``(B, *shape)`` observations
        """
        self.normalizer.update(observations.float().flatten(1))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        x = observations.float().flatten(1)
        if not self.input_normalization:
            return x
        return shift_and_l2_normalize(self.normalizer(x))


def per_key_input_normalization(
    value: bool | str | dict[str, bool | str], image_keys: list[str]
) -> dict[str, bool | str]:
    """The input normalisation of each image key of a ``Dict`` observation, checked.

    :param value: one for every key (:func:`image_input_normalization`), or a dict with one per image key
    :param image_keys: the observation's image keys
    :return: ``{key: value}``
    :raises InvalidValueError: for an unknown name, or a dict whose keys are not the image keys
    """
    if not isinstance(value, dict):
        image_input_normalization(value)  # refused here even without image keys
        return dict.fromkeys(image_keys, value)
    missing, unknown = sorted(set(image_keys) - set(value)), sorted(set(value) - set(image_keys), key=str)
    if missing or unknown:
        problems = ([f"it misses the image keys {missing}"] if missing else []) + (
            [f"{unknown} are not image keys of the observations"] if unknown else []
        )
        raise InvalidValueError(
            f"input_normalization={value!r}: {'; '.join(problems)}. A dict names every image key once: "
            f"{sorted(image_keys)} (or pass one value for all of them)."
        )
    for mode in value.values():
        image_input_normalization(mode)
    return dict(value)


class VSimbaCombinedExtractor(BaseFeaturesExtractor):
    """``MultiInputPolicy`` features for ``Dict`` observations: a :class:`VSimbaEncoder` per image key, and the
    vector keys concatenated (in sorted key order) through one :class:`SimbaStateExtractor`; the parts are
    concatenated, images first.

    :param observation_space: a ``Dict`` of image and vector ``Box`` spaces
    :param normalized_image: image keys hold already-scaled floats
    :param encoder_kwargs: keyword arguments of each :class:`VSimbaEncoder`
    :param input_normalization: the encoders' input normalisation (:func:`image_input_normalization`), or a dict of
        one per image key (``VSimbaSAC``'s ``"auto"`` decides per key); the vector extractor keeps its normalisation
        unless it is ``False`` (Table 1 (b))
    :param use_layer_norm: forwarded to the encoders (Table 1 (a)); named here, not left to ``encoder_kwargs``, so
        that the policy, which forwards the switches an extractor's signature names, reaches the encoders
    :param layer_norm_affine: forwarded to the encoders (Table 1 (c))
    :param use_residual: forwarded to the encoders (Table 1 (d))
    :param cnn_output_dim: output width of each image encoder, as for SB3's ``CombinedExtractor``; ``None`` (the
        paper) keeps their natural size, another value projects each to it (:class:`VSimbaEncoder`'s
        ``features_dim``)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        normalized_image: bool = False,
        input_normalization: bool | str | dict[str, bool | str] = "auto",
        use_layer_norm: bool = True,
        layer_norm_affine: bool = True,
        use_residual: bool = True,
        cnn_output_dim: int | None = None,
        **encoder_kwargs,
    ):
        if not isinstance(observation_space, spaces.Dict):
            raise InvalidValueError(f"MultiInputPolicy needs a Dict observation space, got {observation_space}.")
        if "features_dim" in encoder_kwargs:
            raise InvalidValueError(
                f"MultiInputPolicy: features_extractor_kwargs has features_dim={encoder_kwargs['features_dim']!r}; "
                "VSimbaCombinedExtractor's width is the sum of its parts. Pass cnn_output_dim instead (each image "
                "encoder's width, as for SB3's CombinedExtractor)."
            )
        image_keys = sorted(k for k, s in observation_space.spaces.items() if is_image_space(s, normalized_image=True))
        vector_keys = sorted(k for k in observation_space.spaces if k not in image_keys)
        per_key = per_key_input_normalization(input_normalization, image_keys)
        encoders = {
            key: VSimbaEncoder(
                observation_space[key],
                normalized_image=normalized_image,
                input_normalization=per_key[key],
                use_layer_norm=use_layer_norm,
                layer_norm_affine=layer_norm_affine,
                use_residual=use_residual,
                features_dim=cnn_output_dim,
                **encoder_kwargs,
            )
            for key in image_keys
        }
        # SB3's preprocessing one-hot encodes Discrete keys before the extractor: their width is the flattened one.
        vector_dim = sum(get_flattened_obs_dim(observation_space[k]) for k in vector_keys)
        vector_space = spaces.Box(-np.inf, np.inf, (vector_dim,), np.float32)
        vector = SimbaStateExtractor(vector_space, input_normalization is not False) if vector_keys else None
        features_dim = sum(e.features_dim for e in encoders.values()) + (vector.features_dim if vector else 0)
        super().__init__(observation_space, features_dim=features_dim)
        self.image_keys, self.vector_keys = image_keys, vector_keys
        self.encoders = nn.ModuleDict(encoders)
        self.vector = vector

    def _vector_input(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return th.cat([observations[k].float().flatten(1) for k in self.vector_keys], dim=1)

    def update_statistics(self, observations: dict[str, th.Tensor]) -> None:
        """Feed newly collected observations to the vector keys' running statistics, preprocessed as SB3 preprocesses
        them for the forward pass (``Discrete`` keys one-hot encoded).

        :param observations: a batch of ``Dict`` observations
        """
        if self.vector is not None:
            spaces_ = self._observation_space.spaces  # type: ignore[attr-defined]
            processed = {k: preprocess_obs(observations[k], spaces_[k]) for k in self.vector_keys}
            self.vector.update_statistics(self._vector_input(processed))

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        parts = [self.encoders[k](observations[k]) for k in self.image_keys]
        if self.vector is not None:
            parts.append(self.vector(self._vector_input(observations)))
        return th.cat(parts, dim=1)


def image_encoders(extractor: nn.Module) -> dict[str, VSimbaEncoder]:
    """The V-Simba image encoders of a features extractor by image key: ``{"": extractor}`` for a
    :class:`VSimbaEncoder`, one per image key for a :class:`VSimbaCombinedExtractor`, none otherwise.

    :param extractor: a features extractor
    :return: ``{key: encoder}``
    """
    if isinstance(extractor, VSimbaEncoder):
        return {"": extractor}
    if isinstance(extractor, VSimbaCombinedExtractor):
        return {key: extractor.encoders[key] for key in extractor.image_keys}  # type: ignore[misc]
    return {}
