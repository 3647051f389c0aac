"""Kernel probes: try an int8 / int4 / bf16 kernel in a child process before mbq uses it on this machine.

Why: the same torch build behaves very differently from one CPU to the next. On an AMD EPYC with
AVX2 only (no AVX-512, AMX or VNNI), `torch._weight_int8pack_mm` with float32 activations ran about
36x slower than float32 `F.linear`, bf16 `F.linear` about 6x slower, and `_weight_int8pack_mm` with
bf16 activations killed the process (segfault) at K = 404, 410, 412 and 420 (DINO-WM's predictor
width is 404). A crash cannot be caught in-process, so every kernel path is first run in a fresh
interpreter (`python -m mbq.kernels.probe`), at the shapes mbq is about to use, against the float32
computation it would replace:

- the child crashes (killed by a signal, or any non-zero exit) -> verdict "crashed";
- its result is not what the float32 path computes (within the kernel's tolerance) -> "wrong";
- it is slower than the float32 path (best-of-ROUNDS interleaved timings, ratio < MIN_SPEEDUP) -> "slow";
- the kernel does not exist in this torch -> "unavailable";
- else "ok", and mbq uses it.

Anything but "ok" makes mbq take the float32 path, with one warning line on stderr (once per kernel
per process). Verdicts are cached in a JSON file per machine and torch version (`cache_path()`:
$MBQ_KERNEL_CACHE, else $XDG_CACHE_HOME/mbq or ~/.cache/mbq, file kernels.json), keyed by the
machine (CPU model, vector extensions, torch and oneDNN versions), the kernel and the shapes, so the
probe runs once per machine, not once per process. `MBQ_KERNEL_PROBE=off` skips the child and trusts
every kernel (the behaviour before probes; for debugging only).

Kernels are data (`KERNELS`): each names the function that the child runs (`module:function`, called
with the list of (M, K, N) shapes; it returns {"ratio": fp32 time / kernel time} or raises), so a
test can register a kernel whose probe really crashes.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

from mbq.kernels.machine import machine_record

MIN_SPEEDUP = 1.0  # a kernel must be at least as fast as the float32 path it replaces
ROUNDS = 5  # interleaved timing rounds in the child (best of each)
PROBE_TIMEOUT_S = 300
PROBE_M = 512  # rows of the probe's products (the planner's blocks have 2048 tokens; 512 keeps it quick)


@dataclass(frozen=True)
class Kernel:
    """One kernel path. probe: 'module:function' run in the child with the (M, K, N) shapes."""

    name: str
    what: str  # for people: the kernel
    fallback: str  # for people: the float32 path used instead
    probe: str


@dataclass(frozen=True)
class Verdict:
    """A probe's outcome: status in ok / crashed / wrong / slow / unavailable / error; ratio: fp32 time
    over kernel time where timed; detail: why, in words."""

    kernel: str
    status: str
    ratio: float | None = None
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        return {"kernel": self.kernel, "status": self.status, "ratio": self.ratio, "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict) -> "Verdict":
        return cls(str(d["kernel"]), str(d["status"]), d.get("ratio"), str(d.get("detail", "")))


KERNELS: dict[str, Kernel] = {
    k.name: k
    for k in (
        Kernel("int_mm", "torch._int_mm (int8 x int8 -> int32)", "the exact float32 product of the int8 codes",
               "mbq.kernels.checks:int_mm"),
        Kernel("weight_int8pack_mm", "torch._weight_int8pack_mm (int8 weights, float32 activations)",
               "float32 F.linear on the dequantized weights", "mbq.kernels.checks:weight_int8pack_mm"),
        Kernel("weight_int8pack_mm_bf16", "torch._weight_int8pack_mm (int8 weights, bf16 activations)",
               "float32 F.linear on the dequantized weights", "mbq.kernels.checks:weight_int8pack_mm_bf16"),
        Kernel("weight_int4pack_mm", "torch._weight_int4pack_mm_for_cpu (int4 weights in groups of 32, float32 activations)",
               "float32 F.linear on the dequantized weights", "mbq.kernels.checks:weight_int4pack_mm"),
        Kernel("bf16_linear", "F.linear in bfloat16", "float32 F.linear", "mbq.kernels.checks:bf16_linear"),
    )
}

_lock = threading.Lock()
_memo: dict[tuple[str, tuple], Verdict] = {}
_warned: set[str] = set()


def cache_path() -> Path:
    """The verdict cache file (see the module docstring)."""
    base = os.environ.get("MBQ_KERNEL_CACHE")
    if base:
        return Path(base) / "kernels.json"
    xdg = os.environ.get("XDG_CACHE_HOME")
    root = Path(xdg) if xdg else Path.home() / ".cache"
    return root / "mbq" / "kernels.json"


def machine_key() -> str:
    """What a verdict holds for: CPU model, vector extensions, torch (and its dispatch level), oneDNN."""
    m = machine_record()
    ident = {k: m[k] for k in ("cpu", "vector", "torch_capability", "torch", "onednn", "os")}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def _entry_key(kernel: str, shapes: tuple) -> str:
    return f"{machine_key()}/{kernel}/" + ",".join("x".join(map(str, s)) for s in shapes)


def _read_cache() -> dict:
    try:
        d = json.loads(cache_path().read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_cache(key: str, v: Verdict) -> None:
    path = cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        d = _read_cache()
        d[key] = {**v.to_dict(), "machine": machine_record(), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".kernels-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(d, f, indent=1, sort_keys=True)
        os.replace(tmp, path)  # atomic: two processes probing at once leave one whole file
    except OSError:
        pass  # an unwritable cache only means the probe runs again next time


def _run_child(kernel: Kernel, shapes: tuple) -> Verdict:
    req = json.dumps({"kernel": kernel.name, "probe": kernel.probe, "shapes": [list(s) for s in shapes]})
    env = dict(os.environ)
    # the child imports what this process imports (the same mbq, and a test's probe module)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    env.setdefault("OMP_NUM_THREADS", "1")
    try:
        proc = subprocess.run([sys.executable, "-m", "mbq.kernels.probe", req], capture_output=True, text=True,
                              timeout=PROBE_TIMEOUT_S, env=env, check=False)
    except subprocess.TimeoutExpired:
        return Verdict(kernel.name, "crashed", None, f"the probe did not finish in {PROBE_TIMEOUT_S} s")
    except OSError as e:
        return Verdict(kernel.name, "error", None, f"could not start the probe ({e})")
    if proc.returncode != 0:
        if proc.returncode < 0:
            try:
                sig = signal.Signals(-proc.returncode).name
            except ValueError:
                sig = f"signal {-proc.returncode}"
            why = f"the probe process was killed by {sig}"
        else:
            tail = (proc.stderr or "").strip().splitlines()
            why = f"the probe process exited with {proc.returncode}" + (f" ({tail[-1][:200]})" if tail else "")
        return Verdict(kernel.name, "crashed", None, why)
    try:
        return Verdict.from_dict(json.loads(proc.stdout.strip().splitlines()[-1]))
    except (ValueError, IndexError, KeyError):
        return Verdict(kernel.name, "error", None, "the probe printed no verdict")


def probe(name: str, shapes: Sequence[Sequence[int]], *, warn: bool = True) -> Verdict:
    """The verdict on kernel `name` at the (M, K, N) `shapes`: from this process's memo, else the cache
    file, else a child process (then cached). warn: print one line on stderr (once per kernel per
    process) when the verdict is not ok."""
    kernel = KERNELS[name]
    key = tuple(sorted({tuple(int(x) for x in s) for s in shapes}))
    if os.environ.get("MBQ_KERNEL_PROBE", "").lower() in ("off", "0", "no"):
        return Verdict(name, "ok", None, "not probed (MBQ_KERNEL_PROBE=off)")
    with _lock:
        v = _memo.get((name, key))
        if v is None:
            ekey = _entry_key(name, key)
            got = _read_cache().get(ekey)
            if got is not None and got.get("kernel") == name:
                v = Verdict.from_dict(got)
            else:
                v = _run_child(kernel, key)
                if v.status != "error":
                    _write_cache(ekey, v)
            _memo[(name, key)] = v
        if warn and not v.ok and name not in _warned:
            _warned.add(name)
            sys.stderr.write(f"warning: {kernel.what} {_said(v)} on this machine; mbq uses {kernel.fallback} instead\n")
            sys.stderr.flush()
    return v


def _said(v: Verdict) -> str:
    return {
        "crashed": f"crashed in its probe ({v.detail})",
        "wrong": f"gave wrong results in its probe ({v.detail})",
        "slow": f"was slower than float32 in its probe ({v.ratio:.2f}x)" if v.ratio else "was slower than float32",
        "unavailable": "is not available in this torch",
    }.get(v.status, f"could not be probed ({v.detail})")


def forget() -> None:
    """Drop this process's memo and warnings (the cache file stays); for tests."""
    with _lock:
        _memo.clear()
        _warned.clear()


def best_times(kernel: Callable[[], object], reference: Callable[[], object], rounds: int = ROUNDS) -> tuple[float, float]:
    """(kernel's best seconds, reference's best seconds) over interleaved rounds, after one untimed call each."""
    kernel(), reference()
    best_k = best_r = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        kernel()
        best_k = min(best_k, time.perf_counter() - t)
        t = time.perf_counter()
        reference()
        best_r = min(best_r, time.perf_counter() - t)
    return best_k, best_r


def _child(req: dict) -> dict:
    import importlib

    from mbq.kernels.checks import WrongResult

    torch.set_num_threads(1)
    mod, _, fn = req["probe"].partition(":")
    check = getattr(importlib.import_module(mod), fn)
    shapes = [tuple(int(x) for x in s) for s in req["shapes"]]
    try:
        out = check(shapes)
    except NotImplementedError as e:
        return Verdict(req["kernel"], "unavailable", None, str(e)).to_dict()
    except WrongResult as e:
        return Verdict(req["kernel"], "wrong", None, str(e)).to_dict()
    except (RuntimeError, TypeError, ValueError, AttributeError) as e:
        return Verdict(req["kernel"], "unavailable", None, f"{type(e).__name__}: {e}"[:300]).to_dict()
    ratio = float(out["ratio"])
    status = "ok" if ratio >= MIN_SPEEDUP else "slow"
    return Verdict(req["kernel"], status, ratio, f"{ratio:.2f}x the float32 path's speed").to_dict()


if __name__ == "__main__":
    print(json.dumps(_child(json.loads(sys.argv[1]))))
