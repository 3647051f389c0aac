"""Variants as data: names, identities, retention ladders, bit-map files and their errors."""

from __future__ import annotations

import json

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mbq.errors import ConfigError, InputError, IntegrityError, MbqError, UnknownNameError
from mbq.quant import list_variant_names, resolve_variant
from mbq.quant.variants import ResolvedVariant, kept_blocks, parse_bitmap_text
from mbq.records import FAMILIES
from helpers.quant_synth import SynthWorld


@pytest.fixture(scope="module")
def model():
    return SynthWorld(blocks=12)


def kept(rv):
    """Encoder blocks whose layers are all at fp32."""
    blocks = {}
    for n, b in rv.bitmap.items():
        if n.startswith("encoder.blocks."):
            blocks.setdefault(int(n.split(".")[2]), set()).add(b)
    return sorted(i for i, s in blocks.items() if s == {32})


def test_every_listed_name_resolves(model):
    names = list_variant_names()
    linears = {k for k, m in model.named_modules() if isinstance(m, torch.nn.Linear)}
    for req in ["fp32", "fp16", "uniform_int3", "mixed_int8", "e8p4", "e6p4", "e4p8", "e4p6", "ret50_head"]:
        assert req in names
    for n in names:
        rv = resolve_variant(n, model)
        assert rv.name == n and rv.family in FAMILIES and len(rv.content_hash) == 64
        assert set(rv.bitmap) == linears  # SynthWorld has Linear layers only in encoder and predictor


def test_two_names_one_configuration(model):
    h = lambda n: resolve_variant(n, model).content_hash  # noqa: E731
    assert h("ret0_tail") == h("uniform_int4") == h("ret0_head") == h("encfp16_0") == h("e4p4")
    assert h("ret100_tail") == h("mixed_int4") == h("encfp16_100") == h("e32p4")
    assert h("encfp16_50") == h("ret50_tail") != h("ret50_head")
    assert h("fp16") != h("fp32")  # mbq's fp16 is real half storage, not the original's fp32
    assert h("uniform_int4") != h("uniform_int4_asym") != h("uniform_int4_g128")
    # duplicates: ret0/ret100 of both ladders (4) and the five encfp16 aliases
    assert len({h(n) for n in list_variant_names()}) == len(list_variant_names()) - 9


def test_retention_ladders_with_12_blocks(model):
    assert kept(resolve_variant("ret25_tail", model)) == [9, 10, 11]
    assert kept(resolve_variant("ret50_tail", model)) == [6, 7, 8, 9, 10, 11]
    assert kept(resolve_variant("ret75_tail", model)) == list(range(3, 12))
    assert kept(resolve_variant("ret25_head", model)) == [0, 1, 2]
    assert kept(resolve_variant("ret75_head", model)) == list(range(9))
    rv = resolve_variant("ret50_head", model)
    assert rv.retention_pct == 50 and rv.retention_order == "head" and rv.family == "retention"
    assert set(b for n, b in rv.bitmap.items() if n.startswith("predictor")) == {4}
    # the number of blocks comes from the model
    assert kept(resolve_variant("ret50_tail", SynthWorld(blocks=4))) == [2, 3]
    assert kept_blocks(6, 25, "tail") == [4, 5]  # 1.5 rounds half up to 2


def test_descriptors(model):
    rv = resolve_variant("e6p4", model)
    assert (rv.family, rv.encoder_bits, rv.predictor_bits) == ("asymmetric", 6, 4)
    rv = resolve_variant("mixed_int3", model)
    assert (rv.family, rv.encoder_bits, rv.predictor_bits) == ("mixed", None, 3)
    rv = resolve_variant("fp16", model)
    assert rv.family == "full" and rv.rest_bits == 16 and set(rv.bitmap.values()) == {16}
    assert resolve_variant("uniform_int5_asym_g64", model).options == {"group_size": 64, "symmetric": False}


def test_json_round_trip_and_tamper(model):
    rv = resolve_variant("ret25_head", model)
    back = ResolvedVariant.from_json(rv.to_json())
    assert back == rv and back.content_hash == rv.content_hash
    d = json.loads(rv.to_json())
    d["bitmap"]["predictor.transformer.layers.0.1.net.1"] = 8
    with pytest.raises(IntegrityError):
        ResolvedVariant.from_json(d)


@pytest.mark.parametrize("name", ["uniform_int9", "uniform_int1", "mixed_int16", "e9p4", "e4p1", "fp32_asym",
                                  "ret101_tail", "uniform_int4_g48", "nope", "", "ret50_middle",
                                  "uniform_int\u0664"])
def test_unknown_names_list_the_valid_ones(model, name):
    with pytest.raises(UnknownNameError) as e:
        resolve_variant(name, model)
    assert "uniform_int4" in str(e.value) and "ret50_tail" in str(e.value)


TOML = """
name = "late-fp"
default = 4
[bits]
"encoder.blocks.1[01].*" = 32
"encoder.blocks.11.mlp.fc2" = 8   # shadowed by the rule above: first match wins
"predictor.*" = 6
[method]
group_size = 32
symmetric = false
"""


def test_toml_bitmap(tmp_path, model):
    p = tmp_path / "map.toml"
    p.write_text(TOML)
    rv = resolve_variant(p, model)
    assert rv.name == "late-fp" and rv.family == "custom" and rv.source == str(p)
    assert rv.bitmap["encoder.blocks.11.mlp.fc2"] == 32
    assert rv.bitmap["encoder.blocks.3.attn.qkv"] == 4
    assert set(b for n, b in rv.bitmap.items() if n.startswith("predictor")) == {6}
    assert rv.options == {"group_size": 32, "symmetric": False}
    assert kept(rv) == [10, 11]


def test_json_bitmap_equal_to_named_shares_hash(tmp_path, model):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"bits": [["encoder.*", 32], ["predictor.*", 4]]}))
    rv = resolve_variant(str(p), model)
    assert rv.content_hash == resolve_variant("mixed_int4", model).content_hash
    assert rv.name == "m" and rv.family == "mixed"


@pytest.mark.parametrize(
    "text,fmt,match",
    [
        ('default = 4\n[bits]\n"encoder.*" = 4\n"decoder.*" = 8\n', "toml", "matches no quantizable layer"),
        ('[bits]\n"encoder.*" = 9\n', "toml", "valid: 2..8"),
        ('[bits]\n"encoder.*" = 12\n', "toml", "valid: 2..8"),
        ('[bits]\n"encoder.*" = nan\n', "toml", "non-finite"),
        ('default = inf\n', "toml", "non-finite"),
        ('[bits]\n"encoder.*" = 4.5\n', "toml", "integer"),
        ('default = 4\n[bits\n"x" = 1\n', "toml", "line 2"),
        ('{"default": 4,\n "bits": {"encoder.*": 4,}\n}', "json", "line 2"),
        ('{"bits": {"encoder.*": NaN}}', "json", "non-finite"),
        ('{"defualt": 4}', "json", "unknown key"),
        ('[1, 2]', "json", "top level"),
        ('[method]\nname = "gptq-9000"\n', "toml", "rtn"),
        ('[method]\ngroup_size = 100\n', "toml", "32, 64, 128"),
        ('rest_bits = 8\n', "toml", "16 or 32"),
    ],
)
def test_bad_bitmaps(tmp_path, model, text, fmt, match):
    p = tmp_path / f"bad.{fmt}"
    p.write_text(text)
    with pytest.raises((ConfigError, UnknownNameError), match=match):
        resolve_variant(p, model)


@pytest.mark.parametrize("text,fmt", [("a=" + "[" * 5000, "toml"), ("[" * 100000, "json"),
                                      ("a=" + "[" * 900 + "]" * 900, "toml")])
def test_deep_nesting_is_a_config_error(text, fmt):
    with pytest.raises(ConfigError):
        parse_bitmap_text(text, fmt)


def test_missing_file_and_bad_suffix(tmp_path, model):
    with pytest.raises(InputError):
        resolve_variant(tmp_path / "nothere.toml", model)
    (tmp_path / "x.yaml").write_text("a: 1")
    with pytest.raises(ConfigError, match=".toml, .json"):
        resolve_variant(tmp_path / "x.yaml", model)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-100, 100) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=12,
)
bitmap_like = st.fixed_dictionaries(
    {},
    optional={
        "name": json_values,
        "default": st.integers(0, 40) | json_values,
        "rest_bits": st.sampled_from([16, 32, 8]) | json_values,
        "bits": st.dictionaries(st.sampled_from(["encoder.*", "predictor.*", "encoder.blocks.1*", "x*", "[", ""]),
                                st.integers(0, 40) | json_values, max_size=4) | json_values,
        "method": st.fixed_dictionaries({}, optional={"name": st.sampled_from(["rtn", "x"]) | json_values,
                                                     "group_size": st.sampled_from([32, 64, 3, None]) | json_values,
                                                     "symmetric": json_values}) | json_values,
        "extra": json_values,
    },
)


@settings(max_examples=150, deadline=None)
@given(text=st.text(max_size=200), fmt=st.sampled_from(["toml", "json"]))
def test_fuzz_parser_raw_text(text, fmt):
    try:
        parse_bitmap_text(text, fmt)
    except MbqError:
        pass


_FUZZ_MODEL = SynthWorld(d=4, blocks=3, pred_layers=1)


@settings(max_examples=150, deadline=None)
@given(doc=bitmap_like)
def test_fuzz_parser_structured(doc):
    from mbq.quant.variants import resolve_bitmap

    try:
        spec = parse_bitmap_text(json.dumps(doc), "json")
        rv = resolve_bitmap(spec, _FUZZ_MODEL)
    except MbqError:
        return
    assert all(b in (2, 3, 4, 5, 6, 7, 8, 16, 32) for b in rv.bitmap.values())


def test_resolved_variant_is_immutable_picklable_and_json_friendly(model):
    import pickle

    rv = resolve_variant("uniform_int4_g32", model)
    back = pickle.loads(pickle.dumps(rv))
    assert back == rv and back.content_hash == rv.content_hash
    assert json.loads(json.dumps(rv.bitmap)) == dict(rv.bitmap)
    with pytest.raises(TypeError):
        rv.bitmap["encoder.blocks.0.attn.qkv"] = 8  # type: ignore[index]
    with pytest.raises(TypeError):
        rv.options.update(group_size=None)  # type: ignore[union-attr]
