import pytest
import torch as th
from torch.nn import functional as F

from sb3_vsimba.augmentations import random_shift


def reference_shift(images, shifts, pad):
    """DrQ: replicate-pad by `pad`, then crop H x W at offset (pad + dy, pad + dx)."""
    padded = F.pad(images.double(), (pad,) * 4, mode="replicate")
    h, w = images.shape[-2:]
    out = [padded[b, :, pad + dy : pad + dy + h, pad + dx : pad + dx + w] for b, (dy, dx) in enumerate(shifts.tolist())]
    return th.stack(out).to(images.dtype)


def test_matches_pad_and_crop():
    images = th.randint(0, 256, (16, 9, 20, 24), dtype=th.uint8, generator=th.Generator().manual_seed(0))
    out = random_shift(images, pad=4, generator=th.Generator().manual_seed(1))
    shifts = th.randint(0, 9, (16, 2), generator=th.Generator().manual_seed(1)) - 4
    assert out.dtype == th.uint8 and out.shape == images.shape
    th.testing.assert_close(out, reference_shift(images, shifts, 4))


def test_same_shift_for_all_frames_and_full_range():
    base = th.arange(12 * 12, dtype=th.float32).view(1, 1, 12, 12)
    images = base.repeat(512, 9, 1, 1)
    out = random_shift(images, pad=4, generator=th.Generator().manual_seed(3))
    assert th.equal(out, out[:, :1].expand_as(out))  # every channel shifted alike
    # the pixel that lands at the centre reveals each sample's shift
    centre = out[:, 0, 6, 6]
    dy, dx = (centre // 12 - 6).long(), (centre % 12 - 6).long()
    assert set(dy.tolist()) == set(range(-4, 5)) and set(dx.tolist()) == set(range(-4, 5))


def test_pad_zero_is_identity_and_bad_shape():
    images = th.zeros(2, 3, 8, 8)
    assert random_shift(images, pad=0) is images
    with pytest.raises(ValueError, match="B, C, H, W"):
        random_shift(th.zeros(3, 8, 8))
