"""World-model structure against the DINO-WM specification: names, shapes, counts, mask, rollout."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from mbq.errors import InputError
from mbq.model import (
    PRESETS,
    EncoderConfig,
    ModelConfig,
    Normalization,
    PredictorConfig,
    build_model,
    param_counts,
)
from mbq.plan.protocol import Latent, WorldModel


def _dinov2_names(depth: int) -> set[str]:
    names = {"cls_token", "pos_embed", "mask_token", "patch_embed.proj.weight", "patch_embed.proj.bias"}
    names |= {"norm.weight", "norm.bias"}
    for i in range(depth):
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            names |= {f"blocks.{i}.{m}.weight", f"blocks.{i}.{m}.bias"}
        names |= {f"blocks.{i}.ls1.gamma", f"blocks.{i}.ls2.gamma"}
    return names


def _dinowm_predictor_names(depth: int) -> set[str]:
    names = {"pos_embedding", "transformer.norm.weight", "transformer.norm.bias"}
    for i in range(depth):
        p = f"transformer.layers.{i}"
        names |= {f"{p}.0.norm.weight", f"{p}.0.norm.bias", f"{p}.0.to_qkv.weight"}
        names |= {f"{p}.0.to_out.0.weight", f"{p}.0.to_out.0.bias"}
        for k in (0, 1, 4):
            names |= {f"{p}.1.net.{k}.weight", f"{p}.1.net.{k}.bias"}
    return names


def test_dinowm_shape_on_meta_device_has_the_exact_counts():
    m = build_model("dinowm", device="meta")
    assert all(p.is_meta for p in m.parameters())
    c = param_counts(m)
    assert c["encoder"]["linear"] == 21_233_664
    assert c["predictor"]["linear"] == 19_857_408
    assert c["encoder"]["params"] == 22_056_576
    assert c["predictor"]["params"] == 19_964_232
    assert c["decoder"]["params"] == 10_140_163
    assert c["decoder"]["values"] - c["decoder"]["params"] == 1_574_912  # codebook buffers
    assert c["proprio_encoder"]["params"] == 30 and c["action_encoder"]["params"] == 110
    assert sum(t.numel() for t in m.state_dict().values()) == 53_736_023


def test_dinowm_names_and_shapes_are_dinov2_and_dino_wm():
    sd = build_model("dinowm", device="meta").state_dict()
    enc = {k.removeprefix("encoder."): v for k, v in sd.items() if k.startswith("encoder.")}
    pred = {k.removeprefix("predictor."): v for k, v in sd.items() if k.startswith("predictor.")}
    assert set(enc) == _dinov2_names(12)
    assert set(pred) == _dinowm_predictor_names(6)
    assert enc["pos_embed"].shape == (1, 1370, 384)
    assert enc["mask_token"].shape == (1, 384)
    assert enc["patch_embed.proj.weight"].shape == (384, 3, 14, 14)
    assert enc["blocks.0.attn.qkv.weight"].shape == (1152, 384)
    assert enc["blocks.0.mlp.fc1.weight"].shape == (1536, 384)
    assert pred["pos_embedding"].shape == (1, 196, 404)
    assert pred["transformer.layers.0.0.to_qkv.weight"].shape == (3072, 404)
    assert pred["transformer.layers.0.0.to_out.0.weight"].shape == (404, 1024)
    assert pred["transformer.layers.0.1.net.1.weight"].shape == (2048, 404)
    assert pred["transformer.layers.0.1.net.4.weight"].shape == (404, 2048)
    assert sd["proprio_encoder.patch_embed.weight"].shape == (10, 2, 1)
    assert sd["action_encoder.patch_embed.weight"].shape == (10, 10, 1)
    assert sd["decoder.quantize_b.embed"].shape == (384, 2048)
    assert sd["decoder.dec.blocks.8.weight"].shape == (192, 3, 4, 4)
    # The causal mask and the normalisation statistics are not part of the state dict.
    assert not any("attn_mask" in k or k.endswith("_mean") or k.endswith("_std") for k in sd)


def test_a_stored_position_grid_is_interpolated_to_the_run_time_grid():
    # DINOv2 stores 37 x 37 at 518 px and runs at 14 x 14; the same mechanism at a small size.
    cfg = ModelConfig(
        encoder=EncoderConfig(img_size=28, patch_size=14, dim=12, depth=1, heads=2, pos_grid=5), decoder=None
    )
    m = build_model(cfg)
    assert m.encoder.pos_embed.shape == (1, 26, 12)
    out = m.encode_visual(torch.zeros(3, 28, 28, 3, dtype=torch.uint8))
    assert out.shape == (3, 4, 12)
    pos = m.encoder.pos_embedding(2, 2)
    assert pos.shape == (1, 5, 12)
    assert torch.equal(pos[:, 0], m.encoder.pos_embed[:, 0])  # the CLS position is kept as it is


@pytest.mark.parametrize("name", ["tiny", "wall-small"])
def test_presets_build_and_implement_the_protocol(name):
    m = build_model(name).eval()
    assert isinstance(m, WorldModel)
    cfg = PRESETS[name]
    assert m.frameskip == 5 and m.action_dim == 2 and m.img_size == cfg.img_size
    assert cfg.token_dim == cfg.encoder.dim + 20


def test_wall_small_is_sized_for_the_study():
    cfg = PRESETS["wall-small"]
    assert cfg.encoder.depth == 12  # 25/50/75 % retention keeps 3/6/9 blocks
    c = param_counts(build_model("wall-small", device="meta"))
    ratio = c["encoder"]["linear"] / c["predictor"]["linear"]
    assert 0.5 <= ratio <= 2.0, ratio


def _num_hist_model(num_hist: int) -> torch.nn.Module:
    cfg = ModelConfig(
        encoder=EncoderConfig(img_size=16, patch_size=8, dim=8, depth=1, heads=2),
        predictor=PredictorConfig(depth=2, heads=2, dim_head=4, mlp_dim=16),
        decoder=None,
        num_hist=num_hist,
    )
    return build_model(cfg, seed=3).eval()


def test_the_causal_mask_blocks_future_frames():
    m = _num_hist_model(3)
    P, D = m.config.num_patches, m.config.token_dim
    x = torch.randn(2, 3, P, D, generator=torch.Generator().manual_seed(0))
    noise = torch.randn(2, P, D, generator=torch.Generator().manual_seed(1))
    y = x.clone()
    y[:, 2] += noise  # change only frame 2 (not a constant shift, which LayerNorm would remove)
    with torch.no_grad():
        a, b = m.predict(x), m.predict(y)
    assert torch.equal(a[:, :2], b[:, :2])  # frames 0-1 do not see frame 2
    assert not torch.allclose(a[:, 2], b[:, 2])
    z = x.clone()
    z[:, 0] += noise  # a change in frame 0 reaches every later frame
    with torch.no_grad():
        c = m.predict(z)
    assert not torch.allclose(a[:, 2], c[:, 2])


def _reference_rollout(m, z0: Latent, actions: torch.Tensor) -> Latent:
    """DINO-WM's rollout written out plainly: predict, take the last frame, overwrite its actions."""
    Dv, Dp = m.config.visual_dim, m.config.proprio_emb_dim
    act = m.action_encoder(actions)
    T0 = z0.visual.shape[1]
    hist_act = torch.cat([m.action_encoder(torch.zeros_like(actions[:, :1])).expand(-1, T0 - 1, -1), act[:, :1]], 1)
    z = m.tokens(z0.visual, z0.proprio, hist_act)
    for t in range(actions.shape[1]):
        new = m.predict(z[:, -m.num_hist :])[:, -1:]
        if t + 1 < actions.shape[1]:
            new = torch.cat([new[..., : Dv + Dp], act[:, t + 1, None, None].expand(-1, 1, new.shape[2], -1)], -1)
        z = torch.cat([z, new], dim=1)
    z = z[:, T0 - 1 :]
    return Latent(z[..., :Dv], z[:, :, 0, Dv : Dv + Dp])


@pytest.mark.parametrize("num_hist", [1, 3])
def test_rollout_follows_dino_wm(num_hist):
    m = _num_hist_model(num_hist)
    g = torch.Generator().manual_seed(1)
    B, H, T0 = 4, 5, min(num_hist, 2)
    z0 = Latent(torch.randn(B, T0, m.config.num_patches, 8, generator=g), torch.randn(B, T0, 10, generator=g))
    actions = torch.randn(B, H, 10, generator=g)
    with torch.no_grad():
        out = m.rollout(z0, actions)
        ref = _reference_rollout(m, z0, actions)
    assert out.visual.shape == (B, H + 1, m.config.num_patches, 8) and out.proprio.shape == (B, H + 1, 10)
    assert torch.equal(out.visual[:, 0], z0.visual[:, -1]) and torch.equal(out.proprio[:, 0], z0.proprio[:, -1])
    torch.testing.assert_close(out.visual, ref.visual)
    torch.testing.assert_close(out.proprio, ref.proprio)


def test_rollout_of_a_batch_equals_rollouts_of_its_members():
    m = build_model("tiny", seed=2).eval()
    g = torch.Generator().manual_seed(4)
    imgs = torch.randint(0, 256, (6, 16, 16, 3), dtype=torch.uint8, generator=g)
    prop = torch.rand(6, 2, generator=g) * 50 + 7
    actions = torch.randn(6, 3, 10, generator=g)
    with torch.no_grad():
        both = m.rollout(m.encode(imgs, prop), actions)
        for i in range(6):
            one = m.rollout(m.encode(imgs[i : i + 1], prop[i : i + 1]), actions[i : i + 1])
            torch.testing.assert_close(one.visual, both.visual[i : i + 1], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(one.proprio, both.proprio[i : i + 1], rtol=1e-5, atol=1e-5)


def test_action_normalisation_is_time_major_and_invertible():
    norm = Normalization((0.5, -1.0), (2.0, 4.0), (32.0, 32.0), (10.0, 10.0))
    m = build_model("tiny", norm=norm)
    raw = torch.arange(2 * 10 * 2, dtype=torch.float32).reshape(2, 10, 2)  # 2 model steps of 5 env steps
    z = m.normalize_actions(raw)
    assert z.shape == (2, 2, 10)
    # model action 1 of sample 0 holds env steps 5..9, x then y for each, z-scored per coordinate
    assert torch.allclose(z[0, 1, :2], (raw[0, 5] - torch.tensor([0.5, -1.0])) / torch.tensor([2.0, 4.0]))
    assert torch.allclose(z[0, 1, 8:], (raw[0, 9] - torch.tensor([0.5, -1.0])) / torch.tensor([2.0, 4.0]))
    torch.testing.assert_close(m.denormalize_actions(z), raw)
    assert m.normalization == norm


def test_encode_checks_its_input_and_normalises_proprio_inside():
    norm = Normalization((0.0, 0.0), (1.0, 1.0), (30.0, 20.0), (5.0, 10.0))
    m = build_model("tiny", norm=norm).eval()
    with pytest.raises(InputError):
        m.encode(torch.zeros(2, 32, 32, 3, dtype=torch.uint8), torch.zeros(2, 2))
    with pytest.raises(InputError):
        m.encode(torch.zeros(2, 16, 16, 3, dtype=torch.uint8), torch.zeros(3, 2))
    z = m.encode(torch.zeros(2, 16, 16, 3, dtype=torch.uint8), torch.tensor([[30.0, 20.0], [35.0, 30.0]]))
    assert z.visual.shape == (2, 1, 4, 16) and z.proprio.shape == (2, 1, 10)
    # raw (30, 20) is the mean, so its embedding is the proprio encoder's bias alone
    torch.testing.assert_close(z.proprio[0, 0], m.proprio_encoder.patch_embed.bias)


def test_building_is_deterministic_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = build_model("tiny", seed=5)
    after = torch.rand(1)
    b = build_model("tiny", seed=5)
    c = build_model("tiny", seed=6)
    assert torch.equal(before, after)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_the_model_core_does_not_import_the_front_end():
    code = (
        "import sys, mbq.model, mbq.model.train; "
        "bad = [m for m in ('typer', 'rich', 'sqlmodel', 'matplotlib', 'mbq.db') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
