"""Small helpers shared by the registry modules: timestamps, canonical JSON, finite floats, pids."""

from __future__ import annotations

import json
import math
import os
from datetime import datetime, timezone
from typing import Any, Sequence

from sqlalchemy import exc as sa_exc
from sqlmodel import Session

from mbq.errors import RegistryError

RUN_STATES = ("pending", "running", "done", "failed")
BUSY_TIMEOUT_MS = 30_000


class DuplicateError(RegistryError):
    """A row with the same natural key is already stored (e.g. the same episode of the same run)."""


def utcnow() -> str:
    """Current UTC time as ISO-8601 text (what every timestamp column stores)."""
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def parse_time(value: str | None) -> datetime | None:
    return datetime.fromisoformat(value) if value else None


def _json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _source_name(source: str) -> str:
    return source[len("import:") :] if source.startswith("import:") else source


def _rollback(s: Session) -> None:
    """Roll `s` back, unless its transaction has already ended.

    A Ctrl-C can land inside `Session.commit` after the database committed (the session is then in
    the `committed` state, where rollback is refused): the KeyboardInterrupt, not sqlalchemy's
    complaint about the state, is what the caller must see.
    """
    try:
        s.rollback()
    except sa_exc.InvalidRequestError:
        pass


def _as_set(x: str | Sequence[str] | None) -> set[str]:
    if x is None or x == "all":
        return set()
    return {x} if isinstance(x, str) else set(x)


def _finite_or_none(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _finite_signals(signals: dict[str, float]) -> dict[str, float]:
    return {k: float(v) for k, v in signals.items() if v is not None and math.isfinite(float(v))}



def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

