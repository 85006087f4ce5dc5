"""Every documented policy switch on every policy, as one table (docs/guide/sac_compat.md, "Every switch on every
policy"): a new switch or policy must get a row or column here, so no component can miss it unnoticed.

A cell builds the policy with one switch and either checks on the built modules that the switch took effect
everywhere docs/recipe.md ("Ablations") and the policy docstrings say (actor, critic, target heads and every features
extractor: no LayerNorm left, no residual add, the scalar head, the widths), or checks that the combination is refused
with an ``InvalidValueError`` that names the policy, the switch and the fix. The default column also checks the
parameter counts of docs/recipe.md ("Parameter counts") at 84x84. The last column is an algorithm keyword,
``VSimbaSAC(compile="update")``: its cells train a small model with the policy and check it against eager training.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from test_compiled_update import captured_matches_eager
from torch import nn

from sb3_vsimba.baselines import DrQv2Policy, ImpalaPolicy
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, VSimbaPolicy
from sb3_vsimba.torch_layers import ResidualMLPBlock, RunningObsNormalizer, VSimbaConvBlock, VSimbaEncoder

ACTIONS = spaces.Box(-1, 1, (2,), np.float32)
IMAGE = spaces.Box(0, 255, (3, 32, 32), np.uint8)
VECTOR = spaces.Box(-np.inf, np.inf, (5,), np.float32)
SPACES = {
    CnnPolicy: IMAGE,
    MlpPolicy: VECTOR,
    MultiInputPolicy: spaces.Dict(image=IMAGE, vector=spaces.Box(-np.inf, np.inf, (4,), np.float32)),
    DrQv2Policy: IMAGE,
    ImpalaPolicy: IMAGE,
}
POLICIES = tuple(SPACES)
VSIMBA = (CnnPolicy, MlpPolicy, MultiInputPolicy)
#: Small heads for the cells (the default column counts the paper's sizes separately).
SMALL = {
    policy: dict(actor_hidden_dim=16, critic_hidden_dim=32, action_embed_dim=8)
    if policy in VSIMBA
    else dict(trunk_dim=8, hidden_dim=16)
    for policy in POLICIES
}


@pytest.fixture
def no_orthogonal_init(monkeypatch):
    """Structure does not depend on the (slow) QR decompositions of orthogonal initialisation."""
    monkeypatch.setattr(nn.init, "orthogonal_", lambda tensor, gain=1.0: tensor)


def build(policy: type[VSimbaPolicy], **kwargs: Any) -> VSimbaPolicy:
    return policy(SPACES[policy], ACTIONS, lambda _: 1e-4, **{**SMALL[policy], **kwargs})


def n_params(*modules: nn.Module) -> int:
    return sum(p.numel() for p in {id(p): p for m in modules for p in m.parameters()}.values())


def is_norm(module: nn.Module) -> bool:
    """A LayerNorm of any kind: ``nn.LayerNorm``, ``nn.GroupNorm`` or a wrapper such as ``ChannelLayerNorm``."""
    return isinstance(module, (nn.LayerNorm, nn.GroupNorm)) or type(module).__name__.endswith("LayerNorm")


def norms(module: nn.Module) -> list[nn.Module]:
    """The normalisation layers of ``module``, a wrapper counted once (not with the ``nn.LayerNorm`` inside it)."""
    found: list[nn.Module] = []
    for sub in module.modules():
        if is_norm(sub) and not any(sub in list(outer.modules()) for outer in found):
            found.append(sub)
    return found


def encoders(policy: VSimbaPolicy) -> list[nn.Module]:
    """Every features extractor of the policy (the actor's own with ``share_features_extractor=False``)."""
    return list({id(e): e for e in (policy.critic.features_extractor, policy.actor.features_extractor)}.values())


def image_encoders(policy: VSimbaPolicy) -> list[VSimbaEncoder]:
    return [m for e in encoders(policy) for m in e.modules() if isinstance(m, VSimbaEncoder)]


def head_outputs(policy: VSimbaPolicy) -> list[th.Tensor]:
    """The critic's and the target's outputs ``(n_critics, B, n_outputs)`` on zero features and actions."""
    features = th.zeros(3, policy.encoder.features_dim)
    actions = th.zeros(3, ACTIONS.shape[0])
    with th.no_grad():
        return [policy.critic.q_networks(features, actions), policy.critic_target(features, actions)]


def residual_adds(policy: VSimbaPolicy) -> list[bool]:
    """For every block with a skip switch (encoder blocks and residual MLP blocks): whether it adds its input. With
    the block's last layer zeroed, its output depends on its input only through a skip connection."""
    found = []
    for module in policy.modules():
        if not isinstance(module, (VSimbaConvBlock, ResidualMLPBlock)):
            continue
        block = copy.deepcopy(module)
        last = block.pointwise2 if isinstance(block, VSimbaConvBlock) else block.fc2
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        if isinstance(block, VSimbaConvBlock):
            x1, x2 = th.randn(2, block.conv.in_channels, 8, 8), th.randn(2, block.conv.in_channels, 8, 8)
        else:
            x1, x2 = th.randn(2, block.fc1.in_features), th.randn(2, block.fc1.in_features)
        with th.no_grad():
            found.append(not th.allclose(block(x1), block(x2)))
    return found


def weight_decays(policy: VSimbaPolicy) -> set[float]:
    return {
        group["weight_decay"] for opt in (policy.actor.optimizer, policy.critic.optimizer) for group in opt.param_groups
    }


# --- What each accepted cell checks --------------------------------------------------------------------------------


def check_default(policy: VSimbaPolicy, kind: type) -> None:
    assert policy.actor.features_extractor is policy.critic.features_extractor
    assert head_outputs(policy)[0].shape[0] == (2 if kind in (DrQv2Policy, ImpalaPolicy) else 1)
    if kind in VSIMBA:
        assert norms(policy) and all(residual_adds(policy)) and len(residual_adds(policy)) >= 3
        assert weight_decays(policy) == {1e-2}
        assert head_outputs(policy)[0].shape[-1] == 101
    else:
        assert weight_decays(policy) == {0.0}
        assert head_outputs(policy)[0].shape[-1] == 1


def check_no_layer_norm(policy: VSimbaPolicy, kind: type) -> None:
    assert norms(policy) == []  # encoder(s), actor, critic and target heads
    assert len(norms(build(kind))) > 0


def check_input_normalization(value: bool | str) -> Callable[[VSimbaPolicy, type], None]:
    """The image encoders' input normalisation and the critic's action-embedding LayerNorm; on vectors the running
    statistics and shift-and-L2-norm. Everything else keeps its LayerNorms."""
    names = {"channel": "ChannelLayerNorm", "shift": "ShiftChannelLayerNorm", "frame": "FrameLayerNorm"}
    expected = {True: "ChannelLayerNorm", False: None, "shift-l2": "ShiftL2Norm", **names}[value]

    def check(policy: VSimbaPolicy, kind: type) -> None:
        for encoder in image_encoders(policy):
            name = type(encoder.input_norm).__name__
            assert (None if isinstance(encoder.input_norm, nn.Identity) else name) == expected
            assert is_norm(encoder.stem_norm)
            # the shift's constant adds a channel
            assert encoder.stem.in_channels == IMAGE.shape[0] + (value in ("shift", "shift-l2"))
        for heads in (policy.critic.q_networks.heads, policy.critic_target.heads):
            assert all(is_norm(head.action_embed[1]) is (value is not False) for head in heads)
            assert all(is_norm(head.trunk[1]) for head in heads)
        vector = [m for e in encoders(policy) for m in e.modules() if type(m).__name__ == "SimbaStateExtractor"]
        for extractor in vector:
            assert extractor.input_normalization is (value is not False)
        if kind is MlpPolicy:
            assert policy.encoder.features_dim == VECTOR.shape[0] + (value is not False)

    return check


def check_no_affine(policy: VSimbaPolicy, kind: type) -> None:
    assert norms(policy)
    assert all(not list(norm.parameters()) for norm in norms(policy))


def check_no_residual(policy: VSimbaPolicy, kind: type) -> None:
    adds = residual_adds(policy)
    assert adds and not any(adds)
    if kind in (CnnPolicy, MultiInputPolicy):
        assert all(not block.use_residual for e in image_encoders(policy) for block in e.blocks)


def check_no_weight_decay(policy: VSimbaPolicy, kind: type) -> None:
    assert weight_decays(policy) == {0.0}


def check_mse(policy: VSimbaPolicy, kind: type) -> None:
    assert all(out.shape[-1] == 1 for out in head_outputs(policy))
    assert not policy.critic.q_networks.categorical and not policy.critic_target.categorical


def check_three_critics(policy: VSimbaPolicy, kind: type) -> None:
    assert [out.shape[0] for out in head_outputs(policy)] == [3, 3]


def check_own_actor_extractor(policy: VSimbaPolicy, kind: type) -> None:
    actor_encoder, critic_encoder = policy.actor.features_extractor, policy.critic.features_extractor
    assert actor_encoder is not critic_encoder
    actor_params = {id(p) for group in policy.actor.optimizer.param_groups for p in group["params"]}
    critic_params = {id(p) for group in policy.critic.optimizer.param_groups for p in group["params"]}
    assert {id(p) for p in actor_encoder.parameters()} <= actor_params - critic_params
    assert {id(p) for p in critic_encoder.parameters()} <= critic_params - actor_params
    # running observation statistics stay shared: they describe the collected data
    stats = [
        {id(m) for m in e.modules() if isinstance(m, RunningObsNormalizer)} for e in (actor_encoder, critic_encoder)
    ]
    assert stats[0] == stats[1]
    # the actor loss reaches the actor's own extractor (it is not read detached) and not the critic's
    space = SPACES[kind]
    if isinstance(space, spaces.Dict):
        batch: Any = {key: np.stack([sub.sample() for _ in range(2)]) for key, sub in space.spaces.items()}
    else:
        batch = np.stack([space.sample() for _ in range(2)])
    obs, _ = policy.obs_to_tensor(batch)
    policy.actor.action_log_prob(obs)[1].sum().backward()
    assert all(p.grad is None for p in critic_encoder.parameters())
    assert any(p.grad is not None for p in actor_encoder.parameters()) or not list(actor_encoder.parameters())


def check_net_arch(policy: VSimbaPolicy, kind: type) -> None:
    def widths(trunk: nn.Module) -> tuple[int, int]:
        return trunk[0].out_features, sum(type(m).__name__ == "ResidualMLPBlock" for m in trunk)

    assert widths(policy.actor.trunk) == (24, 1)
    for heads in (policy.critic.q_networks.heads, policy.critic_target.heads):
        assert [widths(head.trunk) for head in heads] == [(40, 2)]


def check_extractor_width(policy: VSimbaPolicy, kind: type) -> None:
    assert policy.encoder.features_dim == 64 and policy.encoder.projection is not None
    assert policy.actor.trunk[0].in_features == 64


def check_extractor_own_keyword(policy: VSimbaPolicy, kind: type) -> None:
    encoder = policy.encoder
    if kind is CnnPolicy:
        assert encoder.stem.out_channels == 16 and encoder.features_dim == 16 * 2 * 2
    elif kind is MlpPolicy:
        assert not encoder.input_normalization and encoder.features_dim == 5
    elif kind is MultiInputPolicy:
        assert [e.features_dim for e in encoder.encoders.values()] == [64] and encoder.features_dim == 64 + 5
    elif kind is DrQv2Policy:
        convs = [m for m in encoder.modules() if isinstance(m, nn.Conv2d)]
        assert [c.out_channels for c in convs] == [16] * 4 and encoder.features_dim == 16 * 9 * 9
    else:
        assert encoder.features_dim == 16 * 8 * 8


def check_support(policy: VSimbaPolicy, kind: type) -> None:
    assert all(out.shape[-1] == 51 for out in head_outputs(policy))
    for q_networks in (policy.critic.q_networks, policy.critic_target):
        th.testing.assert_close(q_networks.support, th.linspace(-10.0, 10.0, 51))


def check_compile_update(policy: VSimbaPolicy, kind: type) -> None:
    """``VSimbaSAC(kind, compile="update")`` (an algorithm keyword, so built here) trains as the eager model does."""
    captured_matches_eager(kind)


#: Each policy's own extractor keyword for the "features_extractor_kwargs" column.
OWN_EXTRACTOR_KEYWORD = {
    CnnPolicy: dict(hidden_channels=16),
    MlpPolicy: dict(input_normalization=False),
    MultiInputPolicy: dict(cnn_output_dim=64),
    DrQv2Policy: dict(channels=16),
    ImpalaPolicy: dict(channels=(8, 16)),
}

#: The image input normalisations named by ``input_normalization`` (a column each).
IMAGE_MODES = ("channel", "shift", "frame", "shift-l2")

#: The columns: the switch as policy keywords (or per policy), and what an accepting cell checks.
COLUMNS: dict[str, tuple[dict[str, Any] | Callable[[type], dict[str, Any]], Callable[[VSimbaPolicy, type], None]]] = {
    "default": ({}, check_default),
    "(a) use_layer_norm=False": (dict(use_layer_norm=False), check_no_layer_norm),
    "(b) input_normalization=True": (dict(input_normalization=True), check_input_normalization(True)),
    "(b) input_normalization=False": (dict(input_normalization=False), check_input_normalization(False)),
    **{
        f"input_normalization={mode!r}": (dict(input_normalization=mode), check_input_normalization(mode))
        for mode in IMAGE_MODES
    },
    "(c) layer_norm_affine=False": (dict(layer_norm_affine=False), check_no_affine),
    "(d) use_residual=False": (dict(use_residual=False), check_no_residual),
    "(e) weight_decay=0": (dict(optimizer_kwargs=dict(weight_decay=0.0)), check_no_weight_decay),
    "(f) critic_type='mse'": (dict(critic_type="mse"), check_mse),
    "n_critics=3": (dict(n_critics=3), check_three_critics),
    "share_features_extractor=False": (dict(share_features_extractor=False), check_own_actor_extractor),
    "net_arch": (
        dict(net_arch=dict(pi=[24], qf=[40, 40]), actor_hidden_dim=None, critic_hidden_dim=None),
        check_net_arch,
    ),
    "features_extractor_kwargs features_dim": (
        dict(features_extractor_kwargs=dict(features_dim=64)),
        check_extractor_width,
    ),
    "features_extractor_kwargs (own keyword)": (
        lambda kind: dict(features_extractor_kwargs=OWN_EXTRACTOR_KEYWORD[kind]),
        check_extractor_own_keyword,
    ),
    "support n_atoms/v_min/v_max": (dict(n_atoms=51, v_min=-10.0, v_max=10.0), check_support),
    "support with critic_type='mse'": (dict(critic_type="mse", n_atoms=51), check_support),
    "VSimbaSAC(compile='update')": ({}, check_compile_update),
}

A = "accepts"
#: The refusals: a regular expression the message must match (the policy, the switch and the fix).
DRQ_NO = r"{policy}: {switch}=.* does not apply: .* Drop it, or use CnnPolicy"
EXTRACTOR_NO = (
    r"{policy}: features_extractor_kwargs=.* has 'features_dim', which \w+ does not take: drop it\. Its keywords: "
)
BASELINE = {
    "default": A,
    "(a) use_layer_norm=False": DRQ_NO.format(policy="{policy}", switch="use_layer_norm"),
    "(b) input_normalization=True": DRQ_NO.format(policy="{policy}", switch="input_normalization"),
    "(b) input_normalization=False": DRQ_NO.format(policy="{policy}", switch="input_normalization"),
    **{
        f"input_normalization={mode!r}": DRQ_NO.format(policy="{policy}", switch="input_normalization")
        for mode in IMAGE_MODES
    },
    "(c) layer_norm_affine=False": DRQ_NO.format(policy="{policy}", switch="layer_norm_affine"),
    "(d) use_residual=False": DRQ_NO.format(policy="{policy}", switch="use_residual"),
    "(e) weight_decay=0": A,
    "(f) critic_type='mse'": A,
    "n_critics=3": A,
    "share_features_extractor=False": A,
    "net_arch": DRQ_NO.format(policy="{policy}", switch="net_arch"),
    "features_extractor_kwargs features_dim": EXTRACTOR_NO,
    "features_extractor_kwargs (own keyword)": A,
    "support n_atoms/v_min/v_max": DRQ_NO.format(policy="{policy}", switch="n_atoms"),
    "support with critic_type='mse'": DRQ_NO.format(policy="{policy}", switch="n_atoms"),
    "VSimbaSAC(compile='update')": A,
}
VSIMBA_ROW = {
    **{column: A for column in COLUMNS},
    "support with critic_type='mse'": r"{policy}: n_atoms=51 configures the categorical critic's return support, .* "
    r"drop it, or pass critic_type='categorical'",
}
#: The table: (policy, column) -> "accepts" or the refusal's message pattern.
EXPECTED: dict[tuple[type, str], str] = {
    **{(kind, column): outcome for kind in VSIMBA for column, outcome in VSIMBA_ROW.items()},
    **{(kind, column): outcome for kind in (DrQv2Policy, ImpalaPolicy) for column, outcome in BASELINE.items()},
    (MlpPolicy, "features_extractor_kwargs features_dim"): EXTRACTOR_NO,
    **{
        (MlpPolicy, f"input_normalization={mode!r}"): rf"input_normalization='{mode}' names an image input "
        r"normalisation, .* \(SimbaStateExtractor, MlpPolicy\): pass True or 'auto'"
        for mode in IMAGE_MODES
    },
    (MultiInputPolicy, "features_extractor_kwargs features_dim"): r"MultiInputPolicy: features_extractor_kwargs has "
    r"features_dim=64; .* Pass cnn_output_dim instead",
}


def run_cell(kind: type, column: str) -> str:
    kwargs, check = COLUMNS[column]
    kwargs = kwargs(kind) if callable(kwargs) else kwargs
    if kind not in VSIMBA:
        kwargs = {k: v for k, v in kwargs.items() if k not in ("actor_hidden_dim", "critic_hidden_dim")}
    expected = EXPECTED[(kind, column)]
    if expected != A:
        with pytest.raises(InvalidValueError, match=expected.format(policy=kind.__name__)):
            build(kind, **kwargs)
        return "refuses"
    check(build(kind, **kwargs), kind)
    return A


def test_every_switch_on_every_policy(no_orthogonal_init, capsys):
    assert set(EXPECTED) == {(kind, column) for kind in POLICIES for column in COLUMNS}
    outcomes = {cell: run_cell(*cell) for cell in EXPECTED}
    accepted = sum(outcome == A for outcome in outcomes.values())
    with capsys.disabled():
        print(
            f"\nconfiguration matrix: {len(POLICIES)} policies x {len(COLUMNS)} columns = {len(outcomes)} cells, "
            f"{accepted} accept, {len(outcomes) - accepted} refuse"
        )
    assert (len(outcomes), accepted) == (100, 65)  # the counts docs/guide/sac_compat.md gives


@pytest.mark.parametrize("action_dim", [1, 6])
def test_default_cells_have_the_documented_parameter_counts(no_orthogonal_init, action_dim):
    """docs/recipe.md, Parameter counts, at 84x84 with 3 stacked RGB frames: actor and critic, the shared encoder
    once, no target network."""
    space = spaces.Box(0, 255, (9, 84, 84), np.uint8)
    actions = spaces.Box(-1, 1, (action_dim,), np.float32)
    vsimba = CnnPolicy(space, actions, lambda _: 1e-4, input_normalization=True)
    assert n_params(vsimba.actor, vsimba.critic) == 5_004_663 + 386 * action_dim
    drqv2 = DrQv2Policy(space, actions, lambda _: 1e-4)
    assert n_params(drqv2.actor, drqv2.critic) == 7_258_190 + 4_098 * action_dim
    impala = ImpalaPolicy(space, actions, lambda _: 1e-4)
    # Espeholt et al. 2018, Figure 3, per stage: conv(c_in -> c) and two residual blocks of two conv(c -> c).
    assert n_params(impala.encoder) == 98_464


def test_dict_observation_ablations_reach_the_image_encoders(no_orthogonal_init):
    """MultiInputPolicy with Table 1 (a), (c) and (d): the image encoder loses its LayerNorms, their affine and its
    residual adds too, not only the heads."""
    space = spaces.Dict(image=spaces.Box(0, 255, (3, 32, 32), np.uint8), vector=spaces.Box(-1, 1, (4,), np.float32))
    ablated = MultiInputPolicy(space, ACTIONS, lambda _: 1e-4, use_layer_norm=False, use_residual=False)
    (encoder,) = image_encoders(ablated)
    assert norms(encoder) == [] and norms(ablated) == []
    assert not any(block.use_residual for block in encoder.blocks)
    assert not any(residual_adds(ablated))
    no_affine = MultiInputPolicy(space, ACTIONS, lambda _: 1e-4, layer_norm_affine=False)
    (encoder,) = image_encoders(no_affine)
    assert norms(encoder) and all(not list(norm.parameters()) for norm in norms(encoder))
