"""Readers of results and checkpoints produced by other pipelines (pure: no typer, rich, sqlmodel or mbq.db).

- `mbq.ingest.original`: the original DINO-MBQuant study's CSV outputs (per-episode outcomes, run summaries,
  mechanistic metrics) -> mbq.records.
"""
