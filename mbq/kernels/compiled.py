"""The compiled rollout path: the predictor through `torch.compile` (Inductor), opt-in.

`MBQ_COMPILE` chooses it (read at each rollout, so a study's workers inherit it):

    off                (default) eager PyTorch, with the oneDNN Linear+GELU fusion of mbq.model.fused
    inductor           torch.compile(predictor), Inductor's default mode: it fuses the element-wise
                       passes (LayerNorm, residual adds, GELU, bias) into generated C++ loops
    inductor-freezing  the same with Inductor's freezing: weights become constants, so it can also
                       pre-pack them for oneDNN and fold the Linear + pointwise pairs
    inductor-autotune  freezing and mode="max-autotune-no-cudagraphs" (benchmarks GEMM choices)

Why opt-in (README, measured figures): on the AMD EPYC development machine (2 cores, AVX2 only)
no mode beats eager on one CEM step's rollouts of the default model. Measured in one process with one
thread, the other core busy: `inductor-freezing` 1.00x eager's wall time, `inductor-autotune` 1.00x
(22-25 s to compile); `mbq bench` measured `inductor` at 0.83x to 1.07x in three runs. Compiling costs that time again in
every process that compiles (each study worker), which a study of minutes does not win back.
Outputs are not bit-identical to eager (Inductor sums in
another order; max difference 1.2e-6 on the default model's latents): the documented tolerance is
COMPILED_ATOL on latents, and tests/test_compiled.py checks that a planning problem gives the same
outcome and actions within it.

Compiled artefacts are cached twice: in this process per predictor module (the last 4, so a
variant's copy compiles once however many cells it plans; a weight changed in place recompiles), and
on disk by Inductor's own FX-graph cache (TORCHINDUCTOR_CACHE_DIR, default under /tmp), which a
later process with the same graph reuses. Compilation that fails (no C compiler, an unsupported op,
a torch without Inductor) prints one warning line and leaves that predictor on the eager path.
"""

from __future__ import annotations

import os
import sys
import threading
import weakref
from collections import OrderedDict
from contextlib import contextmanager
from typing import Callable, Iterator

import torch
from torch import nn

from mbq.errors import ConfigError

MODES = ("off", "inductor", "inductor-freezing", "inductor-autotune")
COMPILED_ATOL = 1e-4  # latents of compiled vs eager rollouts (documented tolerance)

_lock = threading.Lock()
# id(module) -> (module, key, compiled callable): a compiled module holds its module, so a weak map
# would never let go; a small LRU bounds what a long-lived worker keeps (it caches 4 variants too)
_CACHE_SIZE = 4
_cache: "OrderedDict[int, tuple[nn.Module, tuple, Callable]]" = OrderedDict()
_warned: set[str] = set()


def compile_mode() -> str:
    """MBQ_COMPILE's value (default 'off'); ConfigError for an unknown one, listing the valid ones."""
    mode = os.environ.get("MBQ_COMPILE", "off").strip().lower() or "off"
    if mode not in MODES:
        raise ConfigError(f"MBQ_COMPILE={mode!r} is not a compile mode; valid: {', '.join(MODES)}")
    return mode


def _stamp(module: nn.Module) -> tuple:
    # in-place changes to a weight bump its version counter: a frozen graph must not keep stale weights
    return tuple((id(t), t._version) for t in list(module.parameters()) + list(module.buffers()))


def _compile(module: nn.Module, mode: str) -> Callable:
    """torch.compile(module) under `mode`, or, where torch.compile itself refuses, a callable that
    raises that error at its first call (so `_Guarded` falls back to eager with one warning line)."""
    options = {"freezing": mode != "inductor"}
    if mode == "inductor-autotune":  # torch.compile takes a mode or options, not both: spell the mode out
        from torch._inductor import list_mode_options

        options.update(list_mode_options("max-autotune-no-cudagraphs"))
    try:
        return torch.compile(module, options=options)
    except Exception as e:  # noqa: BLE001 - a torch without Inductor, an unknown option

        def refused(x: torch.Tensor, _e: Exception = e) -> torch.Tensor:
            raise _e

        return refused


def _warn(what: str, e: BaseException) -> None:
    if what in _warned:
        return
    _warned.add(what)
    msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
    sys.stderr.write(f"warning: torch.compile of the {what} failed ({type(e).__name__}: {msg}); mbq uses the eager path\n")
    sys.stderr.flush()


def compiled_predictor(module: nn.Module, mode: str | None = None) -> Callable | None:
    """The compiled callable for `module` under `mode` (default: MBQ_COMPILE), or None for eager
    (mode off, or compilation failed before). Compiles lazily: the first call of the result compiles."""
    mode = compile_mode() if mode is None else mode
    if mode == "off":
        return None
    key = (mode, _stamp(module))
    with _lock:
        got = _cache.get(id(module))
        if got is not None and got[0] is module and got[1] == key:
            _cache.move_to_end(id(module))
            return got[2]
        fn = _Guarded(module, _compile(module, mode), mode)
        _cache[id(module)] = (module, key, fn)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
        return fn


class _Guarded:
    """Calls the compiled module; the first call (compilation) under a lock, and any failure falls
    back to the eager module for good, with one warning line."""

    def __init__(self, module: nn.Module, compiled: Callable, mode: str):
        self._module = weakref.ref(module)
        self._compiled = compiled
        self.mode = mode
        self._ready = False
        self._broken = False

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        module = self._module()
        if self._broken or module is None:
            return module(x)
        if not self._ready:
            with _lock:
                if not self._ready and not self._broken:
                    try:
                        out = self._compiled(x)
                        self._ready = True
                        return out
                    except Exception as e:  # noqa: BLE001 - torch raises many kinds (no compiler, lowering, C++ build)
                        self._broken = True
                        _warn("predictor", e)
            if self._broken:
                return module(x)
        try:
            return self._compiled(x)
        except Exception as e:  # noqa: BLE001 - a recompilation for a new shape can fail the same ways
            self._broken = True
            _warn("predictor", e)
            return module(x)


@contextmanager
def compile_env(mode: str) -> Iterator[None]:
    """Set MBQ_COMPILE to `mode` inside the block (restored after): for benchmarks comparing paths."""
    if mode not in MODES:
        raise ConfigError(f"{mode!r} is not a compile mode; valid: {', '.join(MODES)}")
    old = os.environ.get("MBQ_COMPILE")
    os.environ["MBQ_COMPILE"] = mode
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MBQ_COMPILE", None)
        else:
            os.environ["MBQ_COMPILE"] = old


def compiled_status(module: nn.Module) -> str | None:
    """How `module`'s rollouts run under MBQ_COMPILE: None (eager, mode off), 'inductor...' (compiled,
    or to be compiled on first use), or '... failed, eager' once compilation has failed."""
    mode = compile_mode()
    if mode == "off":
        return None
    got = _cache.get(id(module))
    fn = None if got is None or got[0] is not module else got[2]
    if isinstance(fn, _Guarded) and fn._broken:
        return f"eager (torch.compile {mode} failed)"
    return f"compiled ({mode})"


def forget() -> None:
    """Drop compiled predictors and warnings of this process (for tests)."""
    with _lock:
        _cache.clear()
        _warned.clear()


def inductor_available() -> bool:
    """Whether Inductor can build CPU kernels here (it needs a C++ compiler)."""
    try:
        from torch._inductor import cpp_builder

        cpp_builder.get_cpp_compiler()
        return True
    except Exception:  # noqa: BLE001 - a missing compiler raises RuntimeError or a torch-specific error
        return False
