"""The restricted unpickler: same tensors as torch's weights-only loader, module state without module
code, and refusal of everything outside the allow-list (a pickle that would run a shell command)."""

from __future__ import annotations

import collections
import io
import os
import pickle
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from torch import nn

from mbq.errors import IntegrityError, MbqError, UnsafePickleError
from mbq.ingest import safe_pickle as sp


def _same(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape and a.stride() == b.stride()
    assert torch.equal(a, b)


def test_plain_state_dict_matches_torch_weights_only(tmp_path):
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 5, generator=g)
    sd = {
        "w": base,
        "view": base[1:5:2, ::2],  # a strided view sharing base's storage
        "t": base.t(),
        "half": torch.randn(3, 4, generator=g).half(),
        "bf16": torch.randn(2, 3, generator=g).to(torch.bfloat16),
        "long": torch.arange(7),
        "bool": torch.tensor([True, False, True]),
        "scalar": torch.tensor(3.5, dtype=torch.float64),
        "empty": torch.zeros(0, 4),
        "u16": torch.zeros(3, dtype=torch.uint16),
        "nested": collections.OrderedDict(a=[torch.ones(2), (torch.zeros(1), 3)], b={"c": 1.5, "d": None}),
        "param": nn.Parameter(torch.randn(2, 2, generator=g)),
    }
    f = tmp_path / "sd.pth"
    torch.save(sd, f)
    ours, ref = sp.load_tensors(f), torch.load(f, weights_only=True)
    assert list(ours) == list(ref)
    for k in ("w", "view", "t", "half", "bf16", "long", "bool", "scalar", "empty", "u16", "param"):
        _same(ours[k], ref[k])
    _same(ours["nested"]["a"][0], ref["nested"]["a"][0])
    assert ours["nested"]["a"][1][1] == 3 and ours["nested"]["b"] == {"c": 1.5, "d": None}
    assert isinstance(ours["nested"], collections.OrderedDict)
    # views of one storage stay views of one storage, as torch.load gives them
    assert ours["view"].untyped_storage().data_ptr() == ours["w"].untyped_storage().data_ptr()


def test_module_becomes_a_shim_with_the_same_state(tmp_path):
    m = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4, eps=1e-3), nn.GELU(approximate="tanh"))
    m.register_buffer("kept", torch.ones(2))
    m.register_buffer("skipped", torch.zeros(2), persistent=False)
    f = tmp_path / "m.pth"
    torch.save({"model": m, "epoch": 4}, f)
    with pytest.raises(UnsafePickleError, match="torch.nn.modules.container.Sequential"):
        sp.load(f)  # the tensors-only policy admits no module class
    obj = sp.load(f, sp.DINOWM_POLICY)
    shim = obj["model"]
    assert isinstance(shim, sp.ModuleShim) and shim.source == "torch.nn.modules.container.Sequential"
    assert obj["epoch"] == 4
    ours, ref = shim.state_dict(), m.state_dict()
    assert list(ours) == list(ref)  # same names, same order; the non-persistent buffer is left out
    for k in ref:
        _same(ours[k], ref[k])
    assert shim.child("1").attrs["eps"] == 1e-3 and shim.child("2").attrs["approximate"] == "tanh"
    assert shim.child("0").attrs["in_features"] == 3


class _Evil:
    """Pickles as os.system(<command>): unpickling it with pickle/torch.load runs the command."""

    def __init__(self, cmd: str):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


def test_pickle_that_runs_a_shell_command_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    f = tmp_path / "evil.pth"
    torch.save({"predictor": _Evil(f"touch {marker}"), "w": torch.ones(2)}, f)
    for policy in (sp.TENSOR_POLICY, sp.DINOWM_POLICY):
        with pytest.raises(UnsafePickleError, match=r"refused global (posix|os|nt)\.system"):
            sp.load(f, policy)
    assert not marker.exists()
    assert f"{os.system.__module__}.system" in sp.pickle_globals(f)  # inspection reads opcodes only
    assert not marker.exists()
    # the file really is dangerous: a plain, unrestricted unpickler of its data.pkl runs the command
    with zipfile.ZipFile(f) as z:
        data = z.read([n for n in z.namelist() if n.endswith("data.pkl")][0])

    class Plain(pickle.Unpickler):
        def persistent_load(self, pid):
            return None

    with pytest.raises(AttributeError):  # the command runs first; the tensor after it has no storage here
        Plain(io.BytesIO(data)).load()
    assert marker.exists()


def _archive(tmp_path: Path, payload: bytes, records: dict[str, bytes] | None = None, name: str = "x.pth") -> Path:
    """A torch-style zip archive with the given data.pkl (and data/<key> records)."""
    f = tmp_path / name
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", payload)
        z.writestr("archive/byteorder", sys.byteorder)
        for k, v in (records or {}).items():
            z.writestr(f"archive/data/{k}", v)
    return f


def _proto(n: int) -> bytes:
    return pickle.PROTO + bytes([n])


def _stack_global(module: str, name: str) -> bytes:
    """Protocol 4: push two strings, then STACK_GLOBAL (names may be dotted attribute paths)."""
    out = _proto(4)
    for text in (module, name):
        b = text.encode()
        out += pickle.SHORT_BINUNICODE + bytes([len(b)]) + b + pickle.MEMOIZE
    return out + pickle.STACK_GLOBAL + pickle.STOP


@pytest.mark.parametrize(
    "payload, refused",
    [
        (_proto(2) + b"cbuiltins\neval\n(X\x06\x00\x00\x001+1==2tR.", "builtins.eval"),
        (_proto(2) + b"csubprocess\nPopen\n(X\x04\x00\x00\x00trueoR.", "subprocess.Popen"),
        (_proto(2) + b"c__builtin__\ngetattr\n.", "builtins.getattr"),
        # protocol 4 with a dotted name that would walk from an allowed module to os.system
        (_stack_global("torch._utils", "_rebuild_tensor.__globals__"), "torch._utils._rebuild_tensor.__globals__"),
        (_stack_global("models.vit", "os.system"), "models.vit.os.system"),
        (_proto(2) + b"ctorch\nload\n.", "torch.load"),
        (_proto(2) + b"ccopyreg\n_reconstructor\n.", "copyreg._reconstructor"),
    ],
)
def test_globals_outside_the_allow_list_are_refused(tmp_path, payload, refused):
    f = _archive(tmp_path, payload)
    with pytest.raises(UnsafePickleError) as e:
        sp.load(f, sp.DINOWM_POLICY)
    assert refused in str(e.value)


def test_allowed_callables_refuse_foreign_arguments(tmp_path):
    # _rebuild_tensor_v2 called with a string instead of a storage
    payload = _proto(2) + b"ctorch._utils\n_rebuild_tensor_v2\n(X\x03\x00\x00\x00abcK\x00)))\x89}tR."
    with pytest.raises(UnsafePickleError, match="instead of a storage"):
        sp.load(_archive(tmp_path, payload))
    # setting state on an allow-listed object (BUILD) is refused, so the allow-list cannot be altered
    payload = _proto(2) + b"ctorch\nFloatStorage\n}X\x05\x00\x00\x00dtypeK\x01sb."
    with pytest.raises(UnsafePickleError, match="set the state"):
        sp.load(_archive(tmp_path, payload, name="y.pth"))
    assert sp.TENSOR_POLICY.table[("torch", "FloatStorage")].dtype == torch.float32


def test_damaged_archives_raise_integrity_errors(tmp_path):
    f = tmp_path / "ok.pth"
    torch.save({"w": torch.arange(1000, dtype=torch.float32)}, f)
    sp.load_tensors(f)
    with zipfile.ZipFile(f) as z:
        names = z.namelist()
        pkl = z.read([n for n in names if n.endswith("data.pkl")][0])
        rec = [n for n in names if "/data/" in n][0]
        data = z.read(rec)
    # a storage record that is too short
    with pytest.raises(IntegrityError, match="holds"):
        sp.load_tensors(_archive(tmp_path, pkl, {"0": data[:-8]}, "short.pth"))
    # a missing storage record
    with pytest.raises(IntegrityError, match="missing"):
        sp.load_tensors(_archive(tmp_path, pkl, {}, "missing.pth"))
    # flipped bytes inside a storage: the CRC check catches them
    raw = bytearray(f.read_bytes())
    i = raw.find(data[400:432])
    raw[i : i + 4] = b"\xff\xff\xff\xff"
    bad = tmp_path / "flipped.pth"
    bad.write_bytes(bytes(raw))
    with pytest.raises(IntegrityError):
        sp.load_tensors(bad)
    # not a zip at all, and a truncated file
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"hello world")
    with pytest.raises(IntegrityError, match="not a torch checkpoint"):
        sp.load_tensors(junk)
    cut = tmp_path / "cut.pth"
    cut.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    with pytest.raises(MbqError):
        sp.load_tensors(cut)
    # an unknown persistent id
    with pytest.raises(IntegrityError, match="persistent id"):
        sp.load_tensors(_archive(tmp_path, _proto(2) + b"X\x03\x00\x00\x00zzzQ.", name="pid.pth"))


def test_legacy_format_is_refused_with_a_hint(tmp_path):
    f = tmp_path / "legacy.pth"
    torch.save({"w": torch.ones(2)}, f, _use_new_zipfile_serialization=False)
    with pytest.raises(MbqError, match="legacy"):
        sp.load_tensors(f)


def _valid_pickle() -> bytes:
    buf = io.BytesIO()
    torch.save({"w": torch.arange(6.0).reshape(2, 3), "n": [1, 2.0, "s"]}, buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as z:
        return z.read([n for n in z.namelist() if n.endswith("data.pkl")][0])


_VALID = _valid_pickle()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.one_of(
        st.binary(max_size=200),
        st.tuples(st.integers(0, len(_VALID) - 1), st.binary(min_size=1, max_size=4)).map(
            lambda t: _VALID[: t[0]] + t[1] + _VALID[t[0] + len(t[1]) :]
        ),
    )
)
def test_any_pickle_bytes_load_or_raise_an_mbq_error(tmp_path, payload):
    f = _archive(tmp_path, payload, {"0": torch.arange(6.0).numpy().tobytes()}, "fuzz.pth")
    try:
        sp.load(f, sp.DINOWM_POLICY)
    except MbqError:
        pass
