"""The one file format of mbq's datasets: named numpy tensors in a safetensors file whose metadata
carries a `format` name and a sha256 content hash of the tensors (both worlds' datasets use it)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from mbq.errors import IntegrityError, InputError


def content_hash(tensors: dict[str, np.ndarray]) -> str:
    """sha256 over the tensors in name order: name, dtype, shape and little-endian bytes of each."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        h.update(f"{name}|{a.dtype.str}|{list(a.shape)}|".encode())
        h.update(memoryview(a))  # the bytes without a copy (a dataset can be gigabytes)
    return h.hexdigest()


def write_tensors(tensors: dict[str, np.ndarray], meta: dict[str, str], path: str | Path) -> str:
    """Write the tensors with `meta` and their content hash (atomically: a partial file, then a rename);
    returns the hash."""
    from safetensors.numpy import save_file

    tensors = {k: np.ascontiguousarray(v) for k, v in tensors.items()}
    digest = content_hash(tensors)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    save_file(tensors, str(tmp), metadata={**meta, "content_hash": digest})
    tmp.replace(path)
    return digest


def read_tensors(path: str | Path, fmt: str, names: tuple[str, ...], what: str, make: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a file written by `write_tensors` with metadata format `fmt`.

    InputError when the file is missing (saying to run `make`); IntegrityError when it is not a
    readable safetensors file, is of another format (`what` names the expected one), lacks one of
    `names` or fails its content hash over them."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise InputError(f"dataset file {path} does not exist; make one with '{make} --out {path}'")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises its own error types and OSError for broken headers
        raise IntegrityError(f"{path} is not a readable safetensors dataset ({type(e).__name__}: {e})") from None
    if meta.get("format") != fmt:
        raise IntegrityError(f"{path} is not an mbq {what} dataset (format {meta.get('format')!r})")
    missing = [k for k in names if k not in tensors]
    if missing:
        raise IntegrityError(f"{path} lacks the tensors {missing}")
    stored = meta.get("content_hash", "")
    actual = content_hash({k: tensors[k] for k in names})
    if stored != actual:
        raise IntegrityError(
            f"{path} fails its content hash (stored {stored[:12] or 'none'}, computed {actual[:12]}): the file "
            f"was changed or damaged; generate it again with '{make}'"
        )
    return tensors, meta


__all__ = ["content_hash", "read_tensors", "write_tensors"]
