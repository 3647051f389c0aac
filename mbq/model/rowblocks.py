"""Row-blocked evaluation of row-independent work (the planner's rollouts), thread-parallel on the CPU.

Why: a CEM step rolls out episodes x samples sequences (3000 for 10 episodes at 300 samples) through
a narrow predictor (68 wide for wall-small). Pushed through as one batch, every layer's activations
(48,000 tokens x 68 floats, 13 MB, x 2 for the MLP) fall out of the L2 cache between operations, and
the memory-bound parts (layer norms, GELU, residual adds, bias copies) dominate. Cut into blocks of
about BLOCK_TOKENS tokens, each block runs all of its operations while its activations stay in cache
(about 25 % less CPU time per rollout on the development machine, see the performance report).

Threads: torch's intra-op threads split each small operation of a block across cores and meet at a
barrier after every one of them; on a busy machine one descheduled thread stalls the others at each
barrier (a block-wise rollout with 2 intra-op threads ran 10x slower than with 1 on a shared 2-core
machine). So the blocks themselves are spread over a pool of as many Python threads as torch has
intra-op threads, each block computed single-threaded (torch releases the GIL inside its kernels).
Every block is then computed the same way whatever the thread count, and a row's result does not
depend on which block or thread it ran in (the kernels are row-independent for blocks of at least
MIN_BLOCK_ROWS rows, the same assumption the planner's batch-invariance rests on).

Calls too small to share (one block: the planner's encodings of 32 observations, its open-loop
divergence rollouts) run single-threaded in the caller's thread (`single_threaded`), for the same reason.

The intra-op thread count is process-wide in torch, so it is set to 1 while the pool runs and restored
afterwards; two Python threads of one process rolling out at the same time would see each other's
setting (their results stay the same, only their speed changes).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

import torch

T = TypeVar("T")

BLOCK_TOKENS = 2048  # tokens per block: one block's activations fit a core's L2 cache
MIN_BLOCK_ROWS = 32  # never cut a batch into blocks smaller than this (see the module docstring)
# On a GPU a block is one fixed-shape call (every block is padded to the same row count, so the
# kernels and their rounding do not change with the batch); 2^16 tokens per block fill a GPU's matrix
# units (the full-size model's MLP product is then 65k x 2048 x 404) and take about 0.5 GB per MLP
# activation; fewer where --max-memory or the device's memory asks for it (see device_rows).
GPU_BLOCK_TOKENS = 2**16

_pool: ThreadPoolExecutor | None = None
_pool_key: tuple[int, int] | None = None
_lock = threading.Lock()


def block_bounds(n: int, rows_per_block: int) -> list[tuple[int, int]]:
    """Split n rows into max(1, n // rows_per_block) contiguous blocks of near-equal size.

    Every block has at least rows_per_block rows when n >= rows_per_block. Returns [(lo, hi), ...].
    """
    k = max(1, n // max(1, rows_per_block))
    base, extra = divmod(n, k)
    out, lo = [], 0
    for i in range(k):
        hi = lo + base + (1 if i < extra else 0)
        out.append((lo, hi))
        lo = hi
    return out


_memory_limit: int | None = None  # bytes the planner's batches may use on a device (None: see device_rows)


@contextmanager
def memory_limit(nbytes: int | None) -> Iterator[None]:
    """Bound the memory of the rollouts inside (`--max-memory`; None keeps the default) and restore it."""
    global _memory_limit
    before = _memory_limit
    _memory_limit = nbytes if nbytes is not None else before
    try:
        yield
    finally:
        _memory_limit = before


def current_memory_limit() -> int | None:
    """The memory limit now in force (bytes), None when none was given."""
    return _memory_limit


def device_rows(bytes_per_row: int, device: torch.device) -> int | None:
    """Rows per model call that keep one call's memory within the limit on `device`.

    The limit is `memory_limit`'s, else GPU_MEMORY_SHARE of the device's total memory on a GPU (the
    total, not the free memory, so the row count, and with it every kernel's shape, is the same on
    every run on one kind of device). None on the CPU without an explicit limit: the CPU path blocks
    by cache size only. At least MIN_BLOCK_ROWS rows.
    """
    limit = _memory_limit
    if limit is None:
        if device.type != "cuda":
            return None
        from mbq.device import GPU_MEMORY_SHARE

        limit = int(torch.cuda.get_device_properties(device).total_memory * GPU_MEMORY_SHARE)
        limit -= torch.cuda.memory_allocated(device)  # the model and what the caller already holds
    return max(MIN_BLOCK_ROWS, int(limit) // max(1, int(bytes_per_row)))


def rows_per_block(tokens_per_row: int, cpu: bool = True) -> int:
    """Rows (sequences) per block for rows of `tokens_per_row` tokens: about BLOCK_TOKENS tokens on
    the CPU, at least MIN_BLOCK_ROWS rows; on a GPU about GPU_BLOCK_TOKENS tokens, a multiple of
    MIN_BLOCK_ROWS rows."""
    if cpu:
        return max(MIN_BLOCK_ROWS, BLOCK_TOKENS // max(1, tokens_per_row))
    return max(MIN_BLOCK_ROWS, GPU_BLOCK_TOKENS // max(1, tokens_per_row) // MIN_BLOCK_ROWS * MIN_BLOCK_ROWS)


def is_small(tokens: int) -> bool:
    """Whether a CPU call over `tokens` tokens is too small to share among threads: at most two
    blocks' worth, so each operation takes microseconds and a barrier would cost more than it saves."""
    return tokens <= 2 * BLOCK_TOKENS


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run the enclosed torch calls with one intra-op thread; the count is restored afterwards."""
    n = torch.get_num_threads()
    if n <= 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _get_pool(workers: int) -> ThreadPoolExecutor:
    global _pool, _pool_key
    key = (os.getpid(), workers)  # a forked child must not reuse its parent's (dead) threads
    with _lock:
        if _pool is None or _pool_key != key:
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mbq-rows")
            _pool_key = key
        return _pool


def map_blocks(fn: Callable[[int, int], T], blocks: list[tuple[int, int]]) -> list[T]:
    """[fn(lo, hi) for each block], in order; on a pool of torch.get_num_threads() threads when > 1.

    fn must not need autograd (it runs under inference mode or no_grad, as the caller does).
    """
    workers = torch.get_num_threads()
    if workers <= 1 or len(blocks) <= 1:
        return [fn(lo, hi) for lo, hi in blocks]
    inference = torch.is_inference_mode_enabled()

    def task(bounds: tuple[int, int]) -> T:
        # grad mode and inference mode are thread-local: re-enter the caller's
        with torch.inference_mode() if inference else torch.no_grad():
            return fn(*bounds)

    pool = _get_pool(workers)
    torch.set_num_threads(1)
    try:
        return list(pool.map(task, blocks))
    finally:
        torch.set_num_threads(workers)
