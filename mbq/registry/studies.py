"""Study files as first met (their content hash before any episode) and the looks of sequential comparisons."""

from __future__ import annotations

from dataclasses import dataclass

from sqlmodel import select

from mbq.errors import IntegrityError
from mbq.registry.connection import Store
from mbq.registry.tables import SequentialLookRow, StudyFileRow


@dataclass(frozen=True)
class StudyFileInfo:
    id: int
    name: str
    content_hash: str
    source: str | None
    episodes_before: int  # the study's episodes stored when this text was first met
    created_at: str

    @property
    def preregistered(self) -> bool:
        """Recorded before any of the study's episodes existed."""
        return self.episodes_before == 0


@dataclass(frozen=True)
class LookInfo:
    comparison: str
    look: int
    pairs: int
    a_only: int
    b_only: int
    decision: str
    created_at: str


def _info(r: StudyFileRow) -> StudyFileInfo:
    return StudyFileInfo(r.id, r.name, r.content_hash, r.source, r.episodes_before, r.created_at)


class Studies(Store):
    def register_study_file(self, name: str, content_hash: str, text: str, source: str | None,
                            episodes_before: int) -> StudyFileInfo:
        """Record the study file's text under (name, hash) once; a later call returns the first record."""
        with self.session() as s:
            row = s.exec(select(StudyFileRow).where(StudyFileRow.name == name,
                                                    StudyFileRow.content_hash == content_hash)).first()
            if row is None:
                row = StudyFileRow(name=name, content_hash=content_hash, text=text, source=source,
                                   episodes_before=int(episodes_before))
                s.add(row)
                s.flush()
            return _info(row)

    def study_file(self, name: str, content_hash: str) -> StudyFileInfo | None:
        with self.read() as s:
            row = s.exec(select(StudyFileRow).where(StudyFileRow.name == name,
                                                    StudyFileRow.content_hash == content_hash)).first()
            return None if row is None else _info(row)

    def study_files(self, name: str) -> list[StudyFileInfo]:
        """Every text recorded under the study name, oldest first."""
        with self.read() as s:
            rows = s.exec(select(StudyFileRow).where(StudyFileRow.name == name).order_by(StudyFileRow.id)).all()
            return [_info(r) for r in rows]

    def record_look(self, study_file_id: int, comparison: str, look: int, pairs: int, a_only: int, b_only: int,
                    decision: str) -> LookInfo:
        """Record a look once. The same look again must carry the same counts and decision (IntegrityError)."""
        with self.session() as s:
            row = s.exec(select(SequentialLookRow).where(SequentialLookRow.study_file_id == study_file_id,
                                                         SequentialLookRow.comparison == comparison,
                                                         SequentialLookRow.look == look)).first()
            if row is None:
                row = SequentialLookRow(study_file_id=study_file_id, comparison=comparison, look=look, pairs=pairs,
                                        a_only=a_only, b_only=b_only, decision=decision)
                s.add(row)
                s.flush()
            elif (row.pairs, row.a_only, row.b_only, row.decision) != (pairs, a_only, b_only, decision):
                raise IntegrityError(
                    f"look {look} of {comparison} was recorded as {row.a_only}/{row.b_only} of {row.pairs} pairs "
                    f"({row.decision}) and is now {a_only}/{b_only} of {pairs} ({decision}): the stored episodes "
                    "changed under the design")
            return LookInfo(row.comparison, row.look, row.pairs, row.a_only, row.b_only, row.decision, row.created_at)

    def looks(self, study_file_id: int) -> list[LookInfo]:
        with self.read() as s:
            rows = s.exec(select(SequentialLookRow).where(SequentialLookRow.study_file_id == study_file_id)
                          .order_by(SequentialLookRow.comparison, SequentialLookRow.look)).all()
            return [LookInfo(r.comparison, r.look, r.pairs, r.a_only, r.b_only, r.decision, r.created_at) for r in rows]


__all__ = ["LookInfo", "Studies", "StudyFileInfo"]
