"""The generic corpus and the self-distillation objective (DINO + iBOT) at tiny sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.errors import ConfigError
from mbq.model import build_model
from mbq.model.corpus import KINDS, CorpusSpec, generic_corpus
from mbq.model.pretrain import DinoSpec, DinoTrainer, colour_jitter, koleo, random_resized_crops, sinkhorn_knopp


def test_corpus_is_deterministic_varied_and_sized():
    spec = CorpusSpec(size=200, seed=5)
    a, b = generic_corpus(spec, 16), generic_corpus(spec, 16)
    assert a.shape == (200, 16, 16, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, generic_corpus(CorpusSpec(size=200, seed=6), 16))
    assert sum(spec.counts().values()) == 200 and set(spec.counts()) == set(KINDS)
    # not one picture repeated: nearly every image is distinct, and colours span the range
    assert len({im.tobytes() for im in a}) >= 195
    assert a.min() < 30 and a.max() > 225
    only_walls = generic_corpus(CorpusSpec(size=20, wall=1, shapes=0, textures=0, noise=0), 32)
    assert only_walls.shape == (20, 32, 32, 3)
    with pytest.raises(ConfigError):
        CorpusSpec(size=10, wall=-1)


def test_sinkhorn_rows_are_distributions_and_columns_balanced():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(64, 16, generator=g)
    q = sinkhorn_knopp(s, 0.1, iters=50)
    assert torch.allclose(q.sum(1), torch.ones(64), atol=1e-4)
    assert torch.allclose(q.sum(0), torch.full((16,), 4.0), atol=0.05)
    assert not torch.allclose(torch.softmax(s / 0.1, 1).sum(0), torch.full((16,), 4.0), atol=0.5)
    # identical rows would be uniform after a softmax-with-centre; Sinkhorn still spreads them
    assert (q >= 0).all()


def test_koleo_is_lower_for_spread_features():
    g = torch.Generator().manual_seed(0)
    spread = torch.eye(8)
    close = torch.ones(8, 8) + 0.01 * torch.randn(8, 8, generator=g)
    assert koleo(spread) < koleo(close)


def test_crops_and_jitter_keep_shapes_and_range():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(5, 3, 16, 16) * 2 - 1
    y = random_resized_crops(x, 8, (0.2, 0.5), g)
    assert y.shape == (5, 3, 8, 8)
    flat = torch.full((3, 3, 16, 16), 0.25)
    assert torch.allclose(random_resized_crops(flat, 8, (0.1, 1.0), g), torch.full((3, 3, 8, 8), 0.25))
    a = random_resized_crops(x, 8, (0.2, 0.5), torch.Generator().manual_seed(1))
    b = random_resized_crops(x, 8, (0.2, 0.5), torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and not torch.equal(a, y)
    j = colour_jitter(x, g)
    assert j.shape == x.shape and j.min() >= -1 and j.max() <= 1


def test_dino_trainer_steps_deterministically_and_the_teacher_follows():
    def run(seed):
        m = build_model("tiny", seed=0)
        g = torch.Generator().manual_seed(seed)
        tr = DinoTrainer(m.encoder, DinoSpec(prototypes=32, head_hidden=16, head_bottleneck=8, n_local=2), 4, g,
                         lr=1e-3, weight_decay=0.04, warmup_frac=0.1)
        x = torch.rand(8, 3, 16, 16, generator=torch.Generator().manual_seed(9)) * 2 - 1
        before = {k: v.clone() for k, v in tr.teacher_encoder.state_dict().items()}
        outs = [tr.step(x) for _ in range(4)]
        return m, tr, before, outs

    m, tr, before, outs = run(1)
    assert all(np.isfinite(list(o.values())).all() for o in outs)
    after = tr.teacher_encoder.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in after)  # the EMA moved the teacher
    st = m.encoder.state_dict()
    assert any(not torch.equal(st[k], after[k]) for k in st)  # but it is not the student
    m2, tr2, _, outs2 = run(1)
    assert outs == outs2 and all(torch.equal(v, tr2.teacher_encoder.state_dict()[k]) for k, v in after.items())
    _, _, _, outs3 = run(2)
    assert outs3 != outs
    with pytest.raises(ConfigError):
        DinoSpec(mask_ratio=(0.6, 0.2))
