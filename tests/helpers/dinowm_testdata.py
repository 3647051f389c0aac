"""Test-data generator: synthetic DINO-WM run folders at tiny sizes.

`make_run(tmp_path, ...)` writes a temporary Python package with classes at DINO-WM's import paths
(models.vit.ViTPredictor, models.vqvae.VQVAE, models.proprio.ProprioceptiveEmbedding) and a fake
accelerate optimiser wrapper at accelerate.optimizer.AcceleratedOptimizer, builds the modules at tiny
sizes with DINO-WM's parameter names and shapes, saves a checkpoint dict of WHOLE modules with
torch.save as DINO-WM's trainer does (plus optimisers and "epoch"), writes a matching hydra.yaml and a
tiny DINOv2-shaped state dict, computes reference outputs with the original modules, and then removes
the package from sys.path and sys.modules (and deletes its files), so that nothing but mbq's restricted
unpickler can read the checkpoint afterwards.

The fake classes are written here from DINO-WM's published structure (reference/dino-wm.md §2, §4):
same attribute names, same layer order, the same maths (manual attention with a frame-block-causal mask
kept as a plain tensor attribute, as the original does).
"""

from __future__ import annotations

import shutil
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

FAKE_SOURCES: dict[str, str] = {
    "models/__init__.py": "",
    "models/vit.py": '''
        import torch
        from torch import nn

        NUM_FRAMES = 1
        NUM_PATCHES = 1


        def frame_block_mask(npatch, nframes):
            # 1 where attention is allowed: a token of frame i sees every token of frames 0..i
            frame = torch.arange(nframes).repeat_interleave(npatch)
            return (frame[None, :] <= frame[:, None]).float()[None, None]


        class FeedForward(nn.Module):
            def __init__(self, dim, hidden_dim, dropout=0.0):
                super().__init__()
                self.net = nn.Sequential(
                    nn.LayerNorm(dim), nn.Linear(dim, hidden_dim), nn.GELU(), nn.Dropout(dropout),
                    nn.Linear(hidden_dim, dim), nn.Dropout(dropout),
                )

            def forward(self, x):
                return self.net(x)


        class Attention(nn.Module):
            def __init__(self, dim, heads=8, dim_head=64, dropout=0.0):
                super().__init__()
                inner = dim_head * heads
                self.heads = heads
                self.scale = dim_head ** -0.5
                self.norm = nn.LayerNorm(dim)
                self.attend = nn.Softmax(dim=-1)
                self.dropout = nn.Dropout(dropout)
                self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
                self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
                self.bias = frame_block_mask(NUM_PATCHES, NUM_FRAMES)  # a plain attribute, not a buffer

            def forward(self, x):
                B, T, C = x.shape
                x = self.norm(x)
                q, k, v = self.to_qkv(x).chunk(3, dim=-1)
                q, k, v = (t.reshape(B, T, self.heads, -1).transpose(1, 2) for t in (q, k, v))
                dots = torch.matmul(q, k.transpose(-1, -2)) * self.scale
                dots = dots.masked_fill(self.bias[:, :, :T, :T] == 0, float("-inf"))
                attn = self.dropout(self.attend(dots))
                out = torch.matmul(attn, v).transpose(1, 2).reshape(B, T, -1)
                return self.to_out(out)


        class Transformer(nn.Module):
            def __init__(self, dim, depth, heads, dim_head, mlp_dim, dropout=0.0):
                super().__init__()
                self.norm = nn.LayerNorm(dim)
                self.layers = nn.ModuleList([])
                for _ in range(depth):
                    self.layers.append(nn.ModuleList([
                        Attention(dim, heads=heads, dim_head=dim_head, dropout=dropout),
                        FeedForward(dim, mlp_dim, dropout=dropout),
                    ]))

            def forward(self, x):
                for attn, ff in self.layers:
                    x = attn(x) + x
                    x = ff(x) + x
                return self.norm(x)


        class ViTPredictor(nn.Module):
            def __init__(self, *, num_patches, num_frames, dim, depth, heads, mlp_dim, pool="cls", dim_head=64,
                         dropout=0.0, emb_dropout=0.0):
                super().__init__()
                global NUM_FRAMES, NUM_PATCHES
                NUM_FRAMES, NUM_PATCHES = num_frames, num_patches
                self.pos_embedding = nn.Parameter(torch.randn(1, num_frames * num_patches, dim))
                self.dropout = nn.Dropout(emb_dropout)
                self.transformer = Transformer(dim, depth, heads, dim_head, mlp_dim, dropout)
                self.pool = pool

            def forward(self, x):
                b, n, _ = x.shape
                x = x + self.pos_embedding[:, :n]
                return self.transformer(self.dropout(x))
    ''',
    "models/proprio.py": '''
        from torch import nn


        class ProprioceptiveEmbedding(nn.Module):
            def __init__(self, num_frames=16, tubelet_size=1, in_chans=8, emb_dim=384, use_3d_pos=False):
                super().__init__()
                self.num_frames, self.tubelet_size, self.in_chans, self.emb_dim = num_frames, tubelet_size, in_chans, emb_dim
                self.patch_embed = nn.Conv1d(in_chans, emb_dim, kernel_size=tubelet_size, stride=tubelet_size)

            def forward(self, x):  # (B, T, D)
                return self.patch_embed(x.permute(0, 2, 1)).permute(0, 2, 1)
    ''',
    "models/vqvae.py": '''
        import torch
        from torch import nn


        class Quantize(nn.Module):
            def __init__(self, dim, n_embed, decay=0.99, eps=1e-5):
                super().__init__()
                self.dim, self.n_embed, self.decay, self.eps = dim, n_embed, decay, eps
                embed = torch.randn(dim, n_embed)
                self.register_buffer("embed", embed)
                self.register_buffer("cluster_size", torch.zeros(n_embed))
                self.register_buffer("embed_avg", embed.clone())


        class ResBlock(nn.Module):
            def __init__(self, in_channel, channel):
                super().__init__()
                self.conv = nn.Sequential(
                    nn.ReLU(), nn.Conv2d(in_channel, channel, 3, padding=1), nn.ReLU(inplace=True),
                    nn.Conv2d(channel, in_channel, 1),
                )

            def forward(self, x):
                out = self.conv(x)
                out += x
                return out


        class Decoder(nn.Module):
            def __init__(self, in_channel, out_channel, channel, n_res_block, n_res_channel, stride):
                super().__init__()
                blocks = [nn.Conv2d(in_channel, channel, 3, padding=1)]
                for _ in range(n_res_block):
                    blocks.append(ResBlock(channel, n_res_channel))
                blocks.append(nn.ReLU(inplace=True))
                blocks.extend([
                    nn.ConvTranspose2d(channel, channel // 2, 4, stride=2, padding=1),
                    nn.ReLU(inplace=True),
                    nn.ConvTranspose2d(channel // 2, out_channel, 4, stride=2, padding=1),
                ])
                self.blocks = nn.Sequential(*blocks)

            def forward(self, x):
                return self.blocks(x)


        class VQVAE(nn.Module):
            def __init__(self, in_channel=3, channel=128, n_res_block=2, n_res_channel=32, emb_dim=64, n_embed=512,
                         decay=0.99, quantize=True):
                super().__init__()
                self.quantize = quantize
                self.quantize_b = Quantize(emb_dim, n_embed)
                if not quantize:
                    for p in self.quantize_b.parameters():
                        p.requires_grad = False
                self.upsample_b = Decoder(emb_dim, emb_dim, channel, n_res_block, n_res_channel, stride=4)
                self.dec = Decoder(emb_dim, in_channel, channel, n_res_block, n_res_channel, stride=4)
                self.info = f"in_channel: {in_channel}, channel: {channel}"

            def decode(self, quant_b):
                return self.dec(self.upsample_b(quant_b))
    ''',
    "accelerate/__init__.py": "",
    "accelerate/utils/__init__.py": "",
    "accelerate/utils/dataclasses.py": '''
        import enum


        class DistributedType(str, enum.Enum):
            NO = "NO"
            MULTI_GPU = "MULTI_GPU"
    ''',
    "accelerate/state.py": '''
        import torch
        from accelerate.utils.dataclasses import DistributedType


        class AcceleratorState:
            _shared_state = {}

            def __init__(self):
                self.__dict__ = self._shared_state
                self.distributed_type = DistributedType.NO
                self.device = torch.device("cpu")
                self.mixed_precision = "no"
                self.num_processes = 1


        class GradientState:
            def __init__(self):
                self.sync_gradients = True
                self.plugin_kwargs = {"num_steps": 1}
    ''',
    "accelerate/optimizer.py": '''
        from accelerate.state import AcceleratorState, GradientState


        class AcceleratedOptimizer:
            """Stands in for accelerate's wrapper: holds the torch optimiser and accelerate's state."""

            def __init__(self, optimizer, device_placement=True, scaler=None):
                self.optimizer = optimizer
                self.scaler = scaler
                self.accelerator_state = AcceleratorState()
                self.gradient_state = GradientState()
                self.device_placement = device_placement
                self._is_overflow = False

            def step(self):
                self.optimizer.step()
    ''',
}


@dataclass
class Tiny:
    """Tiny sizes of a synthetic run (DINO-WM's layout, small numbers)."""

    img_size: int = 32  # DINO-WM image size; the encoder sees (32 // 16) * patch = 2 x 2 patches
    patch: int = 4
    enc_dim: int = 64  # DINOv2 heads are 64 wide, so this is one head
    enc_depth: int = 2
    enc_mlp: int = 128
    pos_grid: int = 3  # stored DINOv2 grid (1 + 9 tokens), resized to 2 x 2 at run time
    frameskip: int = 2
    raw_action: int = 2
    proprio_dim: int = 2
    action_emb_dim: int = 4
    proprio_emb_dim: int = 3
    num_hist: int = 3
    pred_depth: int = 2
    pred_heads: int = 2
    dim_head: int = 8
    pred_mlp: int = 32
    dec_channel: int = 16
    dec_res_blocks: int = 1
    dec_res_channel: int = 8
    n_embed: int = 12
    env_name: str = "wall"  # hydra.yaml's env.name: the run's world (pusht: proprio_dim 4)

    @property
    def num_patches(self) -> int:
        return (self.img_size // 16) ** 2

    @property
    def token_dim(self) -> int:
        return self.enc_dim + self.action_emb_dim + self.proprio_emb_dim


@dataclass
class Run:
    """A synthetic run folder and the reference outputs computed with the original modules."""

    run_dir: Path
    dinov2: Path
    sizes: Tiny
    stats: dict[str, list[float]]
    inputs: dict[str, torch.Tensor] = field(default_factory=dict)
    outputs: dict[str, torch.Tensor] = field(default_factory=dict)
    module_state: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    epoch: int = 0


HYDRA_TEMPLATE = """\
ckpt_base_path: ./
training:
  seed: 0
  epochs: 100
  batch_size: 32
  save_every_x_epoch: 1
  encoder_lr: 1.0e-06
  decoder_lr: 0.0003
  predictor_lr: 0.0005
  action_encoder_lr: 0.0005
img_size: {img_size}
frameskip: {frameskip}
concat_dim: 1
normalize_action: true
action_emb_dim: {action_emb_dim}
num_action_repeat: 1
proprio_emb_dim: {proprio_emb_dim}
num_proprio_repeat: 1
num_hist: {num_hist}
num_pred: 1
has_predictor: true
has_decoder: true
model:
  _target_: models.visual_world_model.VWorldModel
  image_size: {img_size}
  num_hist: {num_hist}
  num_pred: 1
  train_encoder: false
  train_predictor: true
  train_decoder: true
debug: false
saved_folder: /checkpoint/outputs/wall_run  # where the original trainer ran
env:
  name: {env_name}
  args: []
  kwargs: {{}}
  dataset:
    _target_: datasets.wall_dset.load_wall_slice_train_val
    n_rollout: null
    normalize_action: true
    data_path: ${{oc.env:DATASET_DIR}}/wall_single
    split_ratio: 0.9
  decoder_path: null
  num_workers: 16
encoder:
  _target_: models.dino.DinoV2Encoder
  name: dinov2_vits14
  feature_key: x_norm_patchtokens
action_encoder:
  _target_: models.proprio.ProprioceptiveEmbedding
  num_frames: 1
  tubelet_size: 1
  use_3d_pos: false
proprio_encoder:
  _target_: models.proprio.ProprioceptiveEmbedding
  num_frames: 1
  tubelet_size: 1
  use_3d_pos: false
decoder:
  _target_: models.vqvae.VQVAE
  channel: {dec_channel}
  n_embed: {n_embed}
  n_res_block: {dec_res_blocks}
  n_res_channel: {dec_res_channel}
  quantize: false
predictor:
  _target_: models.vit.ViTPredictor
  depth: {pred_depth}
  heads: {pred_heads}
  mlp_dim: {pred_mlp}
  dropout: 0.1
  emb_dropout: 0
  pool: mean
wandb:
  project: dino_wm
  tags:
  - wall
  - 'frameskip={frameskip}'
"""


def hydra_text(s: Tiny) -> str:
    """A hydra.yaml in the layout OmegaConf writes for DINO-WM's trainer, with the given sizes."""
    return HYDRA_TEMPLATE.format(**{k: getattr(s, k) for k in s.__dataclass_fields__})


def dinov2_state_dict(s: Tiny, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """A DINOv2-shaped state dict (names of dinov2_vits14_pretrain.pth) at tiny sizes."""
    d, r = s.enc_dim, lambda *shape: torch.randn(*shape, generator=gen) * 0.2
    sd = {
        "cls_token": r(1, 1, d),
        "pos_embed": r(1, s.pos_grid**2 + 1, d),
        "mask_token": r(1, d),
        "patch_embed.proj.weight": r(d, 3, s.patch, s.patch),
        "patch_embed.proj.bias": r(d),
    }
    for i in range(s.enc_depth):
        p = f"blocks.{i}."
        sd.update({
            p + "norm1.weight": 1 + r(d), p + "norm1.bias": r(d),
            p + "attn.qkv.weight": r(3 * d, d), p + "attn.qkv.bias": r(3 * d),
            p + "attn.proj.weight": r(d, d), p + "attn.proj.bias": r(d),
            p + "ls1.gamma": r(d), p + "norm2.weight": 1 + r(d), p + "norm2.bias": r(d),
            p + "mlp.fc1.weight": r(s.enc_mlp, d), p + "mlp.fc1.bias": r(s.enc_mlp),
            p + "mlp.fc2.weight": r(d, s.enc_mlp), p + "mlp.fc2.bias": r(d),
            p + "ls2.gamma": r(d),
        })
    sd["norm.weight"], sd["norm.bias"] = 1 + r(d), r(d)
    return sd


def write_fake_package(root: Path) -> None:
    """Write the fake `models` and `accelerate` packages under root."""
    for rel, src in FAKE_SOURCES.items():
        f = root / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(textwrap.dedent(src).lstrip())


def _purge_modules() -> None:
    for name in list(sys.modules):
        if name.split(".")[0] in ("models", "accelerate"):
            del sys.modules[name]


def make_run(tmp_path: Path, sizes: Tiny | None = None, *, seed: int = 0, batch: int = 3, horizon: int = 3,
             with_decoder: bool = True, hydra_override: str | None = None) -> Run:
    """Write a synthetic DINO-WM run under tmp_path/run and return it with reference outputs.

    Reference outputs (computed with the original modules before they are deleted):
    'predictor' (B, num_hist*P, D) on random tokens, 'proprio'/'action' embeddings, 'decoder' images, and
    'rollout_visual'/'rollout_proprio': DINO-WM's rollout from given visual features.
    """
    s = sizes or Tiny()
    gen = torch.Generator().manual_seed(seed)
    pkg = tmp_path / "fake_dinowm_src"
    write_fake_package(pkg)
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    _purge_modules()
    sys.path.insert(0, str(pkg))
    try:
        from accelerate.optimizer import AcceleratedOptimizer
        from models.proprio import ProprioceptiveEmbedding
        from models.vit import ViTPredictor
        from models.vqvae import VQVAE

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            predictor = ViTPredictor(
                num_patches=s.num_patches, num_frames=s.num_hist, dim=s.token_dim, depth=s.pred_depth,
                heads=s.pred_heads, mlp_dim=s.pred_mlp, pool="mean", dim_head=s.dim_head, dropout=0.1,
            )
            proprio = ProprioceptiveEmbedding(num_frames=1, tubelet_size=1, in_chans=s.proprio_dim, emb_dim=s.proprio_emb_dim)
            action = ProprioceptiveEmbedding(
                num_frames=1, tubelet_size=1, in_chans=s.raw_action * s.frameskip, emb_dim=s.action_emb_dim
            )
            decoder = VQVAE(channel=s.dec_channel, n_res_block=s.dec_res_blocks, n_res_channel=s.dec_res_channel,
                            emb_dim=s.enc_dim, n_embed=s.n_embed, quantize=False) if with_decoder else None
            # make LayerNorms and biases non-trivial, then train one step so the optimisers hold state
            with torch.no_grad():
                for m in (predictor, proprio, action) + ((decoder,) if decoder else ()):
                    for p in m.parameters():
                        p.add_(torch.randn(p.shape, generator=gen) * 0.05)
            mods = [predictor, proprio, action] + ([decoder] if decoder else [])
            opt_pred = AcceleratedOptimizer(torch.optim.AdamW(predictor.parameters(), lr=5e-4))
            opt_act = AcceleratedOptimizer(torch.optim.AdamW(list(action.parameters()) + list(proprio.parameters()), lr=5e-4))
            x = torch.randn(2, s.num_hist * s.num_patches, s.token_dim, generator=gen)
            loss = predictor(x).pow(2).mean() + action(torch.randn(2, 1, s.raw_action * s.frameskip)).sum()
            loss = loss + proprio(torch.randn(2, 1, s.proprio_dim)).sum()
            loss.backward()
            opt_pred.step()
            opt_act.step()
            for m in mods:
                m.eval()
        epoch = 7
        ckpt: dict[str, Any] = {"epoch": epoch, "predictor": predictor, "predictor_optimizer": opt_pred,
                                "action_encoder": action, "proprio_encoder": proprio,
                                "action_encoder_optimizer": opt_act}
        if decoder is not None:
            ckpt["decoder"] = decoder
            ckpt["decoder_optimizer"] = AcceleratedOptimizer(torch.optim.AdamW(decoder.parameters(), lr=3e-4))
        torch.save(ckpt, run_dir / "checkpoints" / "model_latest.pth")

        stats = {"action_mean": [0.1, -0.2], "action_std": [0.9, 1.1],
                 "proprio_mean": ([30.0, 31.0] + [250.0, 0.0] * s.proprio_dim)[: s.proprio_dim],
                 "proprio_std": ([12.0, 13.0] + [120.0, 1.0] * s.proprio_dim)[: s.proprio_dim]}
        run = Run(run_dir, tmp_path / "dinov2_vits14_pretrain.pth", s, stats, epoch=epoch)
        with torch.no_grad():
            tokens = torch.randn(batch, s.num_hist * s.num_patches, s.token_dim, generator=gen)
            run.inputs["predictor"] = tokens
            run.outputs["predictor"] = predictor(tokens)
            pr = torch.randn(batch, 1, s.proprio_dim, generator=gen)
            ac = torch.randn(batch, horizon, s.raw_action * s.frameskip, generator=gen)
            run.inputs["proprio"], run.inputs["action"] = pr, ac
            run.outputs["proprio"], run.outputs["action"] = proprio(pr), action(ac)
            if decoder is not None:
                zmap = torch.randn(batch, s.enc_dim, s.img_size // 16, s.img_size // 16, generator=gen)
                run.inputs["decoder"] = zmap
                run.outputs["decoder"] = decoder.decode(zmap)
            vis = torch.randn(batch, 1, s.num_patches, s.enc_dim, generator=gen)
            run.inputs["rollout_visual0"] = vis
            rv, rp = dinowm_rollout(predictor, proprio, action, vis, pr, ac, s.num_hist)
            run.outputs["rollout_visual"], run.outputs["rollout_proprio"] = rv, rp
        for key, m in (("predictor", predictor), ("proprio_encoder", proprio), ("action_encoder", action)) + (
            (("decoder", decoder),) if decoder is not None else ()
        ):
            run.module_state[key] = {k: v.clone() for k, v in m.state_dict().items()}
    finally:
        sys.path.remove(str(pkg))
        _purge_modules()
        shutil.rmtree(pkg)
    (run_dir / "hydra.yaml").write_text(hydra_override if hydra_override is not None else hydra_text(s))
    torch.save(dinov2_state_dict(s, gen), run.dinov2)
    return run


def dinowm_rollout(predictor, proprio_enc, action_enc, vis0, proprio0, actions, num_hist):
    """DINO-WM's rollout from one observed frame, written out: (B,1,P,Dv), (B,1,Dp_in), (B,H,A) ->
    visual (B, H+1, P, Dv) and proprio embeddings (B, H+1, Dp) of every frame."""
    B, _, P, Dv = vis0.shape
    pe, ae = proprio_enc(proprio0), action_enc(actions)  # (B,1,Dp), (B,H,Da)
    Dp = pe.shape[-1]

    def tile(e):  # (B, T, E) -> (B, T, P, E)
        return e[:, :, None].expand(-1, -1, P, -1)

    z = torch.cat([vis0, tile(pe), tile(ae[:, :1])], dim=-1)  # the first action goes with the observation
    for t in range(1, actions.shape[1] + 1):
        window = z[:, -num_hist:]
        T = window.shape[1]
        pred = predictor(window.reshape(B, T * P, -1)).reshape(B, T, P, -1)[:, -1:]
        if t < actions.shape[1]:
            pred = torch.cat([pred[..., : Dv + Dp], tile(ae[:, t : t + 1])], dim=-1)
        z = torch.cat([z, pred], dim=1)
    return z[..., :Dv], z[:, :, 0, Dv : Dv + Dp]
