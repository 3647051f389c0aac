"""FLOPs of world-model rollouts, counted analytically from the shapes.

Only matrix products are counted, at 2 FLOPs per multiply-add (the convention of torch's
FlopCounterMode, which tests/test_bench_flops.py checks this against); norms, GELU, softmax and
residual adds are not counted. For one predictor forward over a window of n tokens (per sequence):

    per layer  = 2 n (3 D I + I D + 2 D M)      to_qkv (D -> 3I), to_out (I -> D), MLP (D -> M -> D)
               + 4 h n^2 d                      attention scores Q K^T and the weighted sum A V
    forward(n) = depth * per layer

with D the token width (visual + proprio + action embedding), h heads of width d, I = h d, M the
MLP width. Attention is counted dense (n x n) even under the frame-causal mask, as the fused kernel
is timed. A rollout of B sequences over H actions from one frame runs H forwards; step t sees
n_t = min(t + 1, num_hist) P tokens (P patches per frame), and the action encoder adds
2 B H A Da (A = frameskip * action_dim inputs, Da outputs):

    rollout(B, H) = B * (sum_t forward(n_t) + 2 H A Da)
"""

from __future__ import annotations

from mbq.model.config import ModelConfig


def predictor_forward_flops(cfg: ModelConfig, n_tokens: int) -> int:
    """FLOPs of one predictor forward over one sequence of n_tokens tokens (formula above)."""
    p = cfg.predictor
    d_model, inner = cfg.token_dim, p.heads * p.dim_head
    n = int(n_tokens)
    layer = 2 * n * (3 * d_model * inner + inner * d_model + 2 * d_model * p.mlp_dim)
    layer += 4 * p.heads * n * n * p.dim_head
    return p.depth * layer


def rollout_flops(cfg: ModelConfig, batch: int, horizon: int) -> int:
    """FLOPs of `WorldModelNet.rollout` of `batch` sequences over `horizon` actions from one frame."""
    per_seq = sum(predictor_forward_flops(cfg, min(t + 1, cfg.num_hist) * cfg.num_patches) for t in range(horizon))
    per_seq += 2 * horizon * cfg.model_action_dim * cfg.action_emb_dim
    return int(batch) * per_seq


def rollout_attention_flops(cfg: ModelConfig, batch: int, horizon: int) -> int:
    """The attention part of `rollout_flops` (Q K^T and A V); the rest is the Linear layers' GEMMs."""
    p = cfg.predictor
    ns = [min(t + 1, cfg.num_hist) * cfg.num_patches for t in range(horizon)]
    return int(batch) * sum(p.depth * 4 * p.heads * n * n * p.dim_head for n in ns)


def matmul_flops(n: int) -> int:
    """FLOPs of an n x n by n x n matrix product."""
    return 2 * n**3
