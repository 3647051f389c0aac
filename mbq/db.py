"""The SQLite registry's public face: `open_registry`, `Registry` and the records it hands out.

One file (default `./mbq.db`, `--db` / `MBQ_DB`) holds everything a study produced; packed variants and
figures go in the artifacts folder beside it (`<stem>-artifacts/`, so `mbq.db` -> `mbq-artifacts/`).

The implementation lives in the package `mbq.registry`, one module per concern:

- `registry.tables`     the table models (storage shape only; nothing of it leaves the registry)
- `registry.migrations` the named, ordered, frozen migrations that build the schema
- `registry.connection` opening a file (checks, WAL, migrating on open) and sessions (`Store`)
- `registry.catalog`    models, variants and their sizes, budgets, sensitivities, goal sets and goals
- `registry.runs`       runs: cells, claims, heartbeats, episodes, closing, crash recovery
- `registry.queries`    run summaries and the records that the statistics and the report read
- `registry.external`   results imported from other pipelines
- `registry.studies`    study files as first met (content hash before any episode), sequential looks
- `registry.util`       timestamps, canonical JSON, small helpers

Natural unique keys (run = model x variant x budget x goal set x seed x noise rep; episode = run x index;
imported episodes keyed by source x variant x budget x seed x episode) make double counting impossible.
What leaves the registry are plain records (`mbq.records` and the frozen records below), which the
statistics and the report consume without ever touching SQL.

Variant sizes depend on the model a variant is applied to (the same bit map on the default model and on
the DINO-WM shape give different MiB), so they live in `variant_sizes` keyed by (variant, model), and for
imported results in `external_variants`, rather than on the variant row itself.
"""

from __future__ import annotations

import os
from pathlib import Path

from mbq.records import SIGNALS
from mbq.registry.catalog import Catalog
from mbq.registry.connection import Store, upgrade_registry
from mbq.registry.external import External, ImportSummary
from mbq.registry.migrations import MIGRATIONS, SCHEMA_VERSION
from mbq.registry.queries import Queries, RunSummary
from mbq.registry.records import (EpisodeDetail, EpisodeInfo, GoalInfo, GoalSetInfo, RunInfo, StoredVariant,
                                  pack_actions, run_machines, unpack_actions)
from mbq.registry.results import Results
from mbq.registry.runs import Runs
from mbq.registry.studies import LookInfo, Studies, StudyFileInfo
from mbq.registry.util import BUSY_TIMEOUT_MS, RUN_STATES, DuplicateError, parse_time, utcnow
from mbq.stats.signals import RUN_SIGNALS


class Registry(Catalog, Runs, Queries, Results, External, Studies, Store):
    """A handle on one registry file. Cheap to create; holds a SQLAlchemy engine."""


def open_registry(path: str | os.PathLike | None = None, readonly: bool = False) -> Registry:
    """Open (creating and migrating if needed) the registry at `path` (default `$MBQ_DB` or ./mbq.db).

    readonly=True opens the file without writing to it (it must exist and be at the current schema);
    any write through such a registry raises RegistryError.
    """
    if path is None:
        path = os.environ.get("MBQ_DB", "mbq.db")
    return Registry(Path(path), readonly=readonly)


__all__ = [
    "upgrade_registry",
    "run_machines",
    "SCHEMA_VERSION",
    "MIGRATIONS",
    "BUSY_TIMEOUT_MS",
    "pack_actions",
    "unpack_actions",
    "RUN_STATES",
    "RUN_SIGNALS",
    "SIGNALS",
    "DuplicateError",
    "EpisodeDetail",
    "GoalInfo",
    "GoalSetInfo",
    "ImportSummary",
    "LookInfo",
    "StudyFileInfo",
    "Registry",
    "RunInfo",
    "RunSummary",
    "EpisodeInfo",
    "StoredVariant",
    "open_registry",
    "parse_time",
    "utcnow",
]
