"""Stable identities: a configuration's hash covers what changes results, and a new field or method
option at its default value changes no hash. Every shipped budget and variant keeps the hash it has today
(pinned below: registries written before store their runs under these hashes)."""

from __future__ import annotations

import dataclasses

import pytest

from mbq.db import open_registry
from mbq.plan.budgets import _ADDED_LATER, BUILTIN_BUDGETS, Budget
from mbq.quant import list_variant_names, resolve_variant
from mbq.quant.methods import METHODS
from mbq.quant.variants import ResolvedVariant
from mbq.study.spec import list_shipped_studies, load_study

# content hashes of the shipped budgets (built in, and those of the shipped studies as "<study>:<name>")
BUDGET_HASHES = {
    "bA": "d050a6a6860f9454f550780ba2e0290be4bec664e1372ed8524db599784df323",
    "bB": "c491d2534f7acd52626b6fa6d54b190b50c4b01141b7a3d5a28ad0d8d84df39b",
    "bB_light": "2390188f2deaff507008d6c204abdfdeeb875c7a27a8ffe460e24d06b117e9c7",
    "dinowm": "f118e122c7176f06f4fa0c7f5772e9298081894e4b80c873d995699d1972c61d",
    "bA_nooracle": "a91823e2fdf33d61e9ba079eb2f92ac795ccec7d1fe9e186f65c8d69307e3353",
    "bB_nooracle": "e964d0f4c24089fff072b04cc43bd7e59e5ca9357f149bb026ce9d72e8e78694",
    "bB_light_nooracle": "9b7917015034e079f26e22dc6e17a34542ee5d0d64cf5759220b25cc21a5d5a7",
    "dinowm_nooracle": "c42c47dd8021fe627608c4c6f745fa3a14901e889eb47b8d93443248a1c1782c",
    "bA_anystep": "11fd6dd6db23d6c3d67abc9717e6a34565d09a7ee05d062aee3e851822fa6a6b",
    "bB_anystep": "3c01a5de57494f82ec8f7133e240eb2ce2060f8f0194533fb071ef0f706ade39",
    "bB_light_anystep": "0940350f1bb308a4312bbb36962593037f37ed93f6ac9777b29357cf69828d15",
    "dinowm_anystep": "97e3a9444344fb59f0be91c3997042831a863640b1d8ba857c3c35acce2c5904",
    "pusht": "a94d0528d1c662b336a0e6f31a6cd07c8f03831e540170739977131375bb344b",
    "pusht_study": "944899c73bace07416a876b4dff1932f5eaa6f353f9370b60998aa167519fbc7",
    "allocate:demoA": "7882861a8629713b4f17ce899610281b2c7385669e76d81ef1922d9579c888bc",
    "planners:demoA": "7882861a8629713b4f17ce899610281b2c7385669e76d81ef1922d9579c888bc",
    "planners:demoA_gd": "2218f80ee1e0f8535eeec08c9214f63dc66822fee8744864cd00b4a171ad10fc",
    "planners:demoA_mppi": "24e9c7d5b8647b92f9ff4b688c86b50845e88b9c1eaa778a67ef48c52395f354",
    "demo:demoA": "7882861a8629713b4f17ce899610281b2c7385669e76d81ef1922d9579c888bc",
    "activations:demoA": "7882861a8629713b4f17ce899610281b2c7385669e76d81ef1922d9579c888bc",
    "pusht-demo:pushtdemo": "d1b4aedaf9681b3b07c374ff89f075ef126ef1d69f1096f9db03473c2ef286ed",
    "demo:demoB": "3f6736ea8483d2fbe7e8c485d3a5e319f10a3b78d399979a7588ae7dbbd86058",
}

# content hashes of the shipped variants on the shipped default model (named ones and those the studies use)
VARIANT_HASHES = {
    "fp32": "9b09c0518f72f8bf543e1f808402bc1c2ccba8fa2ddd6a07f3189699c47769fc",
    "fp16": "be4001fbde380238734b5e334435b2742358449f7453148000d72f644564d97a",
    "uniform_int8": "99600eed130043d009f2143abead28ef737a46d6da2d3541684802a4b51bf8b9",
    "uniform_int7": "383c4ca0b3faea3652aa11f41e2d6682e4cf5f72caa7427dc73d0a0d80a29693",
    "uniform_int6": "fa8d9298d97676a2a44a1f4b6d75496f02e3b1a06593b0b101060260519acd46",
    "uniform_int5": "5d23dd5e1f6ff7b766bf8a7911f34a8407e4f7acc1e007ce22f9ff08d7847a30",
    "uniform_int4": "fd865f51d65dfc806240b7c1ae1641250f6ac0bb598e76af3f840bf91ee1c64b",
    "uniform_int3": "7ea28640ad98b4f87991ebdd5c488b6e9803a9118b60c540367d54f60a403b78",
    "uniform_int2": "8d6caa47ec407a6b99231e7f4f92f702b90ecaaf368fc7520426d0175bb110b3",
    "mixed_int8": "3bd1facc00c8e0274c7891f8c45071eefd74c3198a198d83e6c19047b07f416a",
    "mixed_int7": "cad03b976088a735971fff499b2a4e650fa1877890d7cb49e61f93b6f45c0c03",
    "mixed_int6": "3ced2a1fd63d57d56c84e9ea971934ac6458281e4d2020c4a5da3a0637749992",
    "mixed_int5": "d039e61c1f0445d97201594467f59c40726466f66662573231f9389cf90c7bff",
    "mixed_int4": "a03328f8d7fde3f053b3da19d208c1d692f43978590ac89afa5348e5ce669d45",
    "mixed_int3": "a9c736e9b869cf6e8798891cc04e7eaa3f970fd5240cfe51ac661b4b1dd4ab02",
    "mixed_int2": "c021eceec2ab234b7df792b14601d8bf5f20f6d514209535e19489fa3a8f40e3",
    "e8p4": "ee67a3753ff7c74248df49cda2dce946bbf874bb6cdef187c36d2b2336c49a35",
    "e6p4": "65a81796249c7c8030689926d2d5f4c4a1185c1d26677beb9f259eefa23bca1c",
    "e4p8": "fe479c49aabdbbdf11b2e9ea698b0ed3f841c06dd81de9d0e0c78e687438b670",
    "e4p6": "5fc29575bd24f6a70463b5280988c9c0369a8a1d6a6e65e4fe40b527429fafb8",
    "ret0_tail": "fd865f51d65dfc806240b7c1ae1641250f6ac0bb598e76af3f840bf91ee1c64b",
    "ret25_tail": "cf5a2152e733cd46f6e01b6c83f0f91feeefe06f88a6577be94ef2ca59717902",
    "ret50_tail": "329e432b28711f26a75ac6fbfe700482b4cca2539b8d5f22335d317deeaedac7",
    "ret75_tail": "c4cbb4874be7272124e1c981184d2784d916fae7a6fe6961f697383f8c6a50b0",
    "ret100_tail": "a03328f8d7fde3f053b3da19d208c1d692f43978590ac89afa5348e5ce669d45",
    "ret0_head": "fd865f51d65dfc806240b7c1ae1641250f6ac0bb598e76af3f840bf91ee1c64b",
    "ret25_head": "ec6d1c2392568aea61bb50be8ee2b3e9e2bd2910b3fb7b903d0a6f1abc35f172",
    "ret50_head": "e795328c05dfb9bff479d787b43ae1a15dbdc1c383630997832bad0ec5039c39",
    "ret75_head": "5487a741b8323c28202b3a5617aa45d0d59d009b06b293757c3af36d3d69690a",
    "ret100_head": "a03328f8d7fde3f053b3da19d208c1d692f43978590ac89afa5348e5ce669d45",
    "encfp16_0": "fd865f51d65dfc806240b7c1ae1641250f6ac0bb598e76af3f840bf91ee1c64b",
    "encfp16_25": "cf5a2152e733cd46f6e01b6c83f0f91feeefe06f88a6577be94ef2ca59717902",
    "encfp16_50": "329e432b28711f26a75ac6fbfe700482b4cca2539b8d5f22335d317deeaedac7",
    "encfp16_75": "c4cbb4874be7272124e1c981184d2784d916fae7a6fe6961f697383f8c6a50b0",
    "encfp16_100": "a03328f8d7fde3f053b3da19d208c1d692f43978590ac89afa5348e5ce669d45",
    "w8a8": "f48bdb763f5264453663fef27ae093e3be09cd17ddab05cb454e7905f7ff2a6d",
    "e6p4_awq": "47c3f32c563ff8f1ee05bde4741b3bf423ed22c7a27777fcf58c5eb40b3f55d9",
    "e6p4_gptq": "b297179926425f3e6918fd92a867bbf0d58af7e3067ae9f536b4431641f7eabd",
    "e6p4_hqq": "b99b27824e50fb02239de8b27b0c5d9de937f305f0ee4a3b94dae8db4f1a4c79",
    "uniform_int3_g32": "a97c00c48cd078abbb4152e9ab9ecbb864ba49ea2e764121e7d86244ca05afbc",
    "uniform_int4_g32": "c036c4200243ac16f2457d9d043c700449458d56c16ded0aa9f83e9480cd8c5e",
}


def _shipped_budgets(cls=Budget) -> dict[str, Budget]:
    out = {n: cls(**b.to_dict()) for n, b in BUILTIN_BUDGETS.items()}
    for study in list_shipped_studies():
        for n, table in load_study(study).budgets.items():
            out[f"{study}:{n}"] = cls.from_dict(n, table)
    return out


@pytest.fixture(scope="module")
def default_model():
    from mbq.model import load_model

    return load_model("default")


def _variant_hashes(model) -> dict[str, str]:
    return {n: resolve_variant(n, model).content_hash for n in VARIANT_HASHES}


def test_every_shipped_budget_keeps_its_hash():
    assert {n: b.content_hash for n, b in _shipped_budgets().items()} == BUDGET_HASHES


def test_the_shipped_studies_share_one_registry(tmp_path):
    # a registry refuses one setting under two names (and two settings under one), so every shipped
    # study must run beside every other in one registry
    with open_registry(tmp_path / "r.db") as reg:
        for b in _shipped_budgets().values():
            reg.upsert_budget(b.name, b.settings(), b.content_hash)


def test_every_shipped_variant_keeps_its_hash(default_model):
    assert set(list_variant_names()) <= set(VARIANT_HASHES)
    assert _variant_hashes(default_model) == VARIANT_HASHES


def test_a_new_budget_field_at_its_default_changes_no_hash(monkeypatch, tmp_path):
    @dataclasses.dataclass(frozen=True)
    class LaterBudget(Budget):  # a planner option added in a later release (say MPPI's temperature)
        temperature: float = 1.0

    reg = open_registry(tmp_path / "r.db")
    built_in = {n: b for n, b in _shipped_budgets().items() if n in BUILTIN_BUDGETS}
    before = {n: reg.upsert_budget(n, b.settings(), b.content_hash) for n, b in built_in.items()}
    monkeypatch.setitem(_ADDED_LATER, "temperature", 1.0)
    later = _shipped_budgets(LaterBudget)
    assert {n: b.content_hash for n, b in later.items()} == BUDGET_HASHES
    # a registry written before the field existed takes the budgets as they were (no refusal)
    assert {n: reg.upsert_budget(n, later[n].settings(), later[n].content_hash) for n in built_in} == before
    # ... and the field is part of the identity as soon as it changes what is planned
    hot = dataclasses.replace(later["bA"], temperature=0.5)
    assert hot.content_hash != BUDGET_HASHES["bA"]


def test_a_new_method_option_at_its_default_changes_no_hash(monkeypatch, default_model):
    for name in ("rtn", "gptq", "awq", "hqq"):
        m = METHODS[name]
        monkeypatch.setattr(m, "defaults", {**m.defaults, "new_option": 3})
        monkeypatch.setattr(m, "added_later", (*getattr(m, "added_later", ()), "new_option"), raising=False)
    assert _variant_hashes(default_model) == VARIANT_HASHES
    base = resolve_variant("uniform_int4", default_model)
    assert base.options["new_option"] == 3  # the option is there, with its default
    changed = ResolvedVariant(name="x", bitmap=base.bitmap, method="rtn", options={"new_option": 4})
    assert changed.content_hash != base.content_hash


def test_a_calibrated_variant_is_identified_by_its_calibration_set(default_model):
    base = resolve_variant("e6p4_gptq", default_model)
    same = ResolvedVariant(name="y", bitmap=base.bitmap, method="gptq", options=dict(base.options))
    assert same.content_hash == base.content_hash
    for change in ({"calib_seed": 1}, {"calib_episodes": 4}):
        other = ResolvedVariant(name="y", bitmap=base.bitmap, method="gptq", options={**base.options, **change})
        assert other.content_hash != base.content_hash, change
