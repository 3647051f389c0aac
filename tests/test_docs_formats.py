"""Every complete example in docs/formats.md parses with mbq's own readers (study, budget, bit map)."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


def _blocks() -> list[str]:
    return re.findall(r"```toml\n(.*?)```", DOC.read_text(), re.S)


def test_the_page_has_one_example_per_format():
    assert len(_blocks()) == 3


def test_the_study_example_parses():
    from mbq.study.spec import parse_study

    spec = parse_study(_blocks()[0], "docs/formats.md")
    assert spec.name == "mywm" and spec.model == "mywm" and [s.name for s in spec.stages] == ["frontier", "more-seeds"]
    assert len(spec.comparisons) == 1 and list(spec.report_formats) == ["markdown"]


def test_the_budget_example_parses_and_frameskip_follows_the_model_only_where_left_out():
    from mbq.plan import parse_budgets

    b = parse_budgets(_blocks()[1], "docs/formats.md")
    assert set(b) == {"quick", "quick_fs5"}
    assert b["quick"].frameskip_from_model and not b["quick_fs5"].frameskip_from_model
    assert (b["quick"].samples, b["quick"].topk) == (100, 10)


def test_the_bitmap_example_parses_and_resolves():
    from mbq.model import build_model
    from mbq.quant import resolve_variant
    from mbq.quant.variants import parse_bitmap_text

    spec = parse_bitmap_text(_blocks()[2], "toml", "late-encoder-fp")
    assert spec.name == "late-encoder-fp" and spec.default == 4 and spec.rules[0] == ("encoder.blocks.1[01].*", 32)
    model = build_model("wall-small", seed=1)  # 12 encoder blocks, as DINO-WM's
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "late-encoder-fp.toml"
        f.write_text(_blocks()[2])
        rv = resolve_variant(str(f), model)
    assert rv.bitmap and set(rv.bitmap.values()) <= {4, 6, 32}
