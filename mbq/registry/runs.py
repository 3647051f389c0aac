"""Runs and their life cycle: cells, claims, heartbeats, episodes, closing, recovery of crashed runs."""

from __future__ import annotations

import math
import os
import socket
from datetime import datetime, timezone
from typing import Any, Iterable, Sequence

import sqlalchemy as sa
from sqlmodel import Session, select

from mbq.errors import RegistryError, UnknownNameError
from mbq.registry.connection import Store
from mbq.registry.records import RunInfo, pack_actions
from mbq.registry.tables import EpisodeRow, EpisodeSignalRow, RunRow, RunSignalRow
from mbq.registry.util import RUN_STATES, _finite_or_none, _json, _pid_alive, parse_time, utcnow
from mbq.stats.signals import BATCH_SIGNALS, RUN_SIGNALS, batch_signals


class Runs(Store):
    """Runs (model x variant x budget x goal set x seed x noise rep) and the episodes stored in them."""

    def get_or_create_run(
        self, model_id: int, variant_id: int, budget_id: int, goal_set_id: int, seed: int, n_episodes: int,
        noise_rep: int = 0,
    ) -> int:
        """The id of the run of this cell (created pending if new); raises its episode target if asked for more.

        noise_rep > 0 is the same goals planned again under another planner noise seed (part of the key).
        """
        with self.session() as s:
            row = s.exec(
                select(RunRow).where(
                    RunRow.model_id == model_id,
                    RunRow.variant_id == variant_id,
                    RunRow.budget_id == budget_id,
                    RunRow.goal_set_id == goal_set_id,
                    RunRow.seed == seed,
                    RunRow.noise_rep == noise_rep,
                )
            ).first()
            if row is None:
                row = RunRow(
                    model_id=model_id,
                    variant_id=variant_id,
                    budget_id=budget_id,
                    goal_set_id=goal_set_id,
                    seed=seed,
                    noise_rep=noise_rep,
                    n_episodes=n_episodes,
                )
                s.add(row)
                s.flush()
            elif n_episodes > row.n_episodes:
                row.n_episodes = n_episodes
                if row.state == "done":
                    row.state = "pending"
                s.add(row)
            return row.id

    def run_of_cell(
        self, model_id: int, variant_id: int, budget_id: int, goal_set_id: int, seed: int, noise_rep: int = 0
    ) -> RunInfo | None:
        """The run of this cell, or None (read only)."""
        with self.read() as s:
            row = s.exec(
                select(RunRow).where(
                    RunRow.model_id == model_id,
                    RunRow.variant_id == variant_id,
                    RunRow.budget_id == budget_id,
                    RunRow.goal_set_id == goal_set_id,
                    RunRow.seed == seed,
                    RunRow.noise_rep == noise_rep,
                )
            ).first()
            return None if row is None else RunInfo.of(row)

    def run(self, run_id: int) -> RunInfo:
        """The run with this id (UnknownNameError listing the stored ids otherwise)."""
        with self.read() as s:
            return RunInfo.of(_run_row(s, run_id))

    def stored_episodes(self, run_id: int) -> set[int]:
        with self.read() as s:
            return set(s.exec(select(EpisodeRow.episode).where(EpisodeRow.run_id == run_id)))

    def close_run_if_complete(self, run_id: int, release: bool = False) -> bool:
        """Mark a run `done` when all its target episodes are stored; returns whether it is complete.

        release=True (the caller held the run): an incomplete run goes back to `pending`.
        The target and the stored episodes are read and the state written in one write transaction,
        so a target another process raises meanwhile (`get_or_create_run`) lands either before (the
        run is incomplete) or after (it finds the run done and reopens it), never in between.
        """
        with self.session() as s:
            row = _run_row(s, run_id)
            stored = set(s.exec(select(EpisodeRow.episode).where(EpisodeRow.run_id == run_id)))
            complete = all(e in stored for e in range(row.n_episodes))
            if complete and (row.state != "done" or release):
                self._finish(s, row, "done")
            elif not complete and release:
                self._finish(s, row, "pending")
        return complete

    def claim_run(self, run_id: int, grace_s: float, code_version: str | None = None) -> tuple[bool, str]:
        """Atomically mark a run `running` by this process.

        Returns (claimed, note). A run `running` under a live owner (fresh heartbeat) is not claimed;
        one whose owner is gone (heartbeat older than grace_s, or a dead pid on this host) is recovered.
        """
        now = datetime.now(timezone.utc)
        host, pid = socket.gethostname(), os.getpid()
        note = ""
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise RegistryError(f"run {run_id} vanished from registry {self.path}")
            if row.state == "running":
                beat = parse_time(row.heartbeat)
                age = (now - beat).total_seconds() if beat else math.inf
                dead_here = row.host == host and row.pid is not None and not _pid_alive(row.pid)
                if row.host == host and row.pid == pid:
                    pass  # already ours
                elif age <= grace_s and not dead_here:
                    return False, f"being planned by pid {row.pid} on {row.host} (heartbeat {age:.0f}s ago)"
                else:
                    why = "its process is gone" if dead_here else f"no heartbeat for {age:.0f}s"
                    note = f"recovered from attempt {row.attempt} ({why})"
            row.state = "running"
            row.attempt += 1
            row.pid, row.host = pid, host
            row.heartbeat = now.isoformat(timespec="milliseconds")
            row.started_at = row.started_at or row.heartbeat
            row.finished_at = None
            row.error = None
            row.code_version = code_version or row.code_version
            s.add(row)
        return True, note

    def heartbeat(self, run_ids: Iterable[int]) -> None:
        ids = list(run_ids)
        if not ids:
            return
        with self.session() as s:
            s.exec(
                sa.update(RunRow)
                .where(RunRow.id.in_(ids), RunRow.state == "running", RunRow.pid == os.getpid())
                .values(heartbeat=utcnow())
            )

    def record_run_machine(self, run_id: int, machine: dict[str, Any]) -> None:
        """Add `machine` (mbq.kernels.machine_record) to the run's machines unless it is listed already."""
        from mbq.registry.records import run_machines

        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise RegistryError(f"run {run_id} vanished from registry {self.path}")
            have = run_machines(row.machine_json)
            if machine not in have:
                row.machine_json = _json(have + [dict(machine)])
                s.add(row)

    def record_episode(
        self,
        run_id: int,
        goal_id: int,
        episode: int,
        *,
        success: bool,
        init_dist: float,
        final_dist: float | None = None,
        mpc_iters: int | None = None,
        env_steps: int | None = None,
        wall_time_s: float | None = None,
        forward_passes: int | None = None,
        final_xy: Sequence[float] | None = None,
        signals: dict[str, float] | None = None,
        actions: Any = None,
        noise_seed: int | None = None,
        task: str | None = None,
        final_state: Sequence[float] | None = None,
    ) -> int:
        """Insert one finished episode and its signals in one transaction (DuplicateError if stored).

        actions: the executed raw env actions, (env_steps, action_dim), stored exactly (float64); None = not
        recorded. task: the world's name; final_state: the whole final state (its first two numbers also
        go to final_x/final_y when final_xy is not given).
        """
        if final_xy is None and final_state is not None:
            final_xy = tuple(final_state)[:2]
        with self.session() as s:
            run = s.get(RunRow, run_id)
            row = EpisodeRow(
                run_id=run_id,
                goal_id=goal_id,
                episode=episode,
                success=bool(success),
                init_dist=float(init_dist),
                final_dist=_finite_or_none(final_dist),
                mpc_iters=mpc_iters,
                env_steps=env_steps,
                wall_time_s=wall_time_s,
                forward_passes=forward_passes,
                final_x=None if final_xy is None else float(final_xy[0]),
                final_y=None if final_xy is None else float(final_xy[1]),
                attempt=run.attempt if run else 0,
                actions=None if actions is None else pack_actions(actions),
                noise_seed=None if noise_seed is None else int(noise_seed),
                task=task,
                final_state_json=None if final_state is None else _json([float(v) for v in final_state]),
            )
            s.add(row)
            s.flush()
            for name, value in (signals or {}).items():
                v = _finite_or_none(value)
                if v is not None:  # SQLite cannot store NaN; a missing signal is simply absent
                    s.add(EpisodeSignalRow(episode_id=row.id, name=name, value=v))
            if run is not None and run.pid == os.getpid():
                run.heartbeat = utcnow()
                s.add(run)
            return row.id

    def finish_run(self, run_id: int, state: str = "done", error: str | None = None) -> None:
        """Close a run: done (with its run-level signals), failed (with the error), or back to pending."""
        if state not in RUN_STATES or state == "running":
            raise ValueError(f"cannot finish a run as {state!r}")
        with self.session() as s:
            row = s.get(RunRow, run_id)
            if row is not None:
                self._finish(s, row, state, error)

    def _finish(self, s: Session, row: RunRow, state: str, error: str | None = None) -> None:
        row.state = state
        row.error = error
        row.pid = None
        row.heartbeat = None
        row.finished_at = utcnow() if state in ("done", "failed") else None
        s.add(row)
        if state == "done":
            self._store_run_signals(s, row.id)

    @staticmethod
    def _store_run_signals(s: Session, run_id: int) -> None:
        # What a run's batch signals are is mbq.stats' business; the registry only stores them.
        per_episode: dict[str, list[float]] = {}
        for name, value in s.exec(
            select(EpisodeSignalRow.name, EpisodeSignalRow.value)
            .join(EpisodeRow, EpisodeRow.id == EpisodeSignalRow.episode_id)
            .where(EpisodeRow.run_id == run_id, EpisodeSignalRow.name.in_(list(BATCH_SIGNALS.values())))
        ):
            per_episode.setdefault(name, []).append(value)
        values = batch_signals(per_episode)
        for run_signal in RUN_SIGNALS:
            existing = s.get(RunSignalRow, (run_id, run_signal))
            if run_signal not in values:
                if existing is not None:
                    s.delete(existing)
            elif existing is None:
                s.add(RunSignalRow(run_id=run_id, name=run_signal, value=values[run_signal]))
            else:
                existing.value = values[run_signal]
                s.add(existing)

    def recover_stale_runs(self, grace_s: float) -> list[int]:
        """Put runs left `running` by a dead process (stale heartbeat or dead pid here) back to pending."""
        now = datetime.now(timezone.utc)
        host = socket.gethostname()
        recovered = []
        with self.session() as s:
            for row in s.exec(select(RunRow).where(RunRow.state == "running")):
                beat = parse_time(row.heartbeat)
                age = (now - beat).total_seconds() if beat else math.inf
                dead_here = row.host == host and row.pid is not None and row.pid != os.getpid() and not _pid_alive(row.pid)
                if age > grace_s or dead_here:
                    row.state, row.pid, row.heartbeat = "pending", None, None
                    row.error = f"recovered: attempt {row.attempt} stopped without finishing"
                    s.add(row)
                    recovered.append(row.id)
        return recovered


def _run_row(s: Session, run_id: int) -> RunRow:
    """The run's row in session `s` (UnknownNameError listing the stored ids otherwise)."""
    row = s.get(RunRow, run_id)
    if row is None:
        raise UnknownNameError("run", str(run_id), [str(i) for i in s.exec(select(RunRow.id))])
    return row
