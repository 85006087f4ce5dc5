"""Random-shift image augmentation (DrQ; paper, section 3.2; docs/recipe.md, Augmentation)."""

from __future__ import annotations

import torch as th


def random_shift(images: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """Shift each image of a batch by a random integer offset in ``[-pad, pad]`` on both axes, filling the
    border by replicating the edge pixels: the same result as DrQ's replicate-pad by ``pad`` followed by a
    random ``H x W`` crop, one offset per sample shared by all of its channels (all frames of a stack).

    Replicate padding is index clamping, so the whole operation is one gather on the input (:func:`shift_images`):
    no padded copy, no float conversion (uint8 batches stay uint8, four times cheaper to move than floats), and it
    runs wherever the batch lives. The result is in ``channels_last`` memory format, the layout the V-Simba encoder
    uses.

    :param images: ``(B, C, H, W)`` batch, any dtype
    :param pad: maximal shift in pixels (4 in DrQ and V-Simba)
    :param generator: optional random generator (on the batch's device) for reproducible shifts
    :return: the shifted ``(B, C, H, W)`` batch
    """
    if images.dim() != 4:
        raise ValueError(f"random_shift expects a (B, C, H, W) batch, got shape {tuple(images.shape)}.")
    if pad == 0:
        return images
    shifts = th.randint(0, 2 * pad + 1, (images.shape[0], 2), device=images.device, generator=generator) - pad
    return shift_images(images, shifts)


def shift_images(images: th.Tensor, shifts: th.Tensor) -> th.Tensor:
    """The shift of :func:`random_shift` with its offsets given (``compile="update"`` draws them into buffers before
    its captured step, :mod:`sb3_vsimba.compiled_update`): image ``i`` moved by ``shifts[i]`` (rows, columns), the
    edges replicated.

    :param images: ``(B, C, H, W)`` batch, any dtype
    :param shifts: ``(B, 2)`` integer offsets, in ``[-pad, pad]``
    :return: the shifted ``(B, C, H, W)`` batch, ``channels_last``
    """
    batch, _, height, width = images.shape
    device = images.device
    rows = (th.arange(height, device=device).unsqueeze(0) + shifts[:, :1]).clamp_(0, height - 1)
    cols = (th.arange(width, device=device).unsqueeze(0) + shifts[:, 1:]).clamp_(0, width - 1)
    batch_index = th.arange(batch, device=device).view(batch, 1, 1)
    # Advanced indices separated by a slice move to the front: the gather yields (B, H, W, C).
    shifted = images[batch_index, :, rows.unsqueeze(2), cols.unsqueeze(1)]
    return shifted.permute(0, 3, 1, 2)
