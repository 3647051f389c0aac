"""Table models: the storage shape only (must match the schema the migrations build, which a test checks).

Nothing of this module leaves the registry: the other registry modules turn rows into the plain records
of `mbq.records` and `mbq.registry.records`.
"""

from __future__ import annotations

import json
import sqlalchemy as sa
from sqlmodel import Field, SQLModel

from mbq.registry.util import utcnow


class ModelRow(SQLModel, table=True):
    __tablename__ = "models"
    id: int | None = Field(default=None, primary_key=True)
    name: str
    weight_hash: str = Field(unique=True)
    path: str | None = None
    config_json: str = "{}"
    created_at: str = Field(default_factory=utcnow)


class VariantRow(SQLModel, table=True):
    __tablename__ = "variants"
    id: int | None = Field(default=None, primary_key=True)
    content_hash: str = Field(unique=True)
    name: str  # display name: the first name it was registered under
    aliases_json: str = "[]"  # every other name seen for this configuration
    bitmap_json: str = "{}"  # per-layer bits
    method: str = "rtn"
    options_json: str = "{}"
    family: str = "custom"
    encoder_bits: int | None = None
    predictor_bits: int | None = None
    retention_pct: int | None = None
    retention_order: str | None = None
    config_json: str = "{}"  # the resolved configuration as the quant module serialises it
    created_at: str = Field(default_factory=utcnow)

    @property
    def aliases(self) -> tuple[str, ...]:
        return tuple(json.loads(self.aliases_json))


class VariantSizeRow(SQLModel, table=True):
    __tablename__ = "variant_sizes"
    __table_args__ = (sa.UniqueConstraint("variant_id", "model_id"),)
    id: int | None = Field(default=None, primary_key=True)
    variant_id: int = Field(foreign_key="variants.id")
    model_id: int = Field(foreign_key="models.id")
    size_mib: float | None = None  # paper convention, whole model
    groups_json: str = "{}"  # paper-convention MiB per module group
    disk_bytes: int | None = None
    artifact_path: str | None = None


class GoalSetRow(SQLModel, table=True):
    __tablename__ = "goal_sets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    env: str = "wall"
    layout_json: str = "{}"
    sampler: str = ""  # how the states were drawn (documented generator keying)
    created_at: str = Field(default_factory=utcnow)


class GoalRow(SQLModel, table=True):
    __tablename__ = "goals"
    __table_args__ = (sa.UniqueConstraint("goal_set_id", "seed", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    goal_set_id: int = Field(foreign_key="goal_sets.id")
    seed: int
    episode: int
    start_x: float
    start_y: float
    goal_x: float
    goal_y: float
    layout_json: str = "{}"
    init_dist: float
    # the full start and goal states as JSON lists, for worlds whose state is more than the Wall's (x, y)
    # (migration 6, "goal_states_json"); NULL on Wall goals, whose states are (start_x, start_y) etc.
    start_json: str | None = None
    goal_json: str | None = None


class BudgetRow(SQLModel, table=True):
    __tablename__ = "budgets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    content_hash: str = Field(unique=True)
    fields_json: str = "{}"
    created_at: str = Field(default_factory=utcnow)
    renamed_from: str | None = None  # the name before migration budget_rules (which named its rules)


class RunRow(SQLModel, table=True):
    __tablename__ = "runs"
    __table_args__ = (
        sa.UniqueConstraint("model_id", "variant_id", "budget_id", "goal_set_id", "seed", "noise_rep"),
    )
    id: int | None = Field(default=None, primary_key=True)
    model_id: int = Field(foreign_key="models.id")
    variant_id: int = Field(foreign_key="variants.id")
    budget_id: int = Field(foreign_key="budgets.id")
    goal_set_id: int = Field(foreign_key="goal_sets.id")
    seed: int
    noise_rep: int = 0  # planner-noise repetition of the same goals (0 = the episode's original noise seed)
    state: str = "pending"
    n_episodes: int = 0  # episodes asked for (the largest --episodes so far)
    attempt: int = 0
    heartbeat: str | None = None
    pid: int | None = None
    host: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    code_version: str | None = None
    error: str | None = None
    created_at: str = Field(default_factory=utcnow)
    # JSON list of the distinct machines that planned the run's episodes (mbq.kernels.machine_record:
    # CPU, vector extensions, torch, oneDNN, kernel path); NULL before migration run_machine
    machine_json: str | None = None


class EpisodeRow(SQLModel, table=True):
    __tablename__ = "episodes"
    __table_args__ = (sa.UniqueConstraint("run_id", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="runs.id")
    goal_id: int = Field(foreign_key="goals.id")
    episode: int
    success: bool
    final_dist: float | None = None
    init_dist: float
    mpc_iters: int | None = None
    env_steps: int | None = None
    wall_time_s: float | None = None
    forward_passes: int | None = None
    final_x: float | None = None
    final_y: float | None = None
    attempt: int = 0
    created_at: str = Field(default_factory=utcnow)
    # The executed raw env actions, (env_steps, A) little-endian float64 (`pack_actions`: bare for A = 2,
    # behind a width header otherwise), and the episode's CEM noise seed; NULL for episodes stored before
    # migration 5 ("not recorded").
    actions: bytes | None = None
    noise_seed: int | None = Field(default=None, sa_column=sa.Column(sa.BigInteger, nullable=True))
    # The world's registered name and the whole final state as a JSON list (migration 8,
    # "episode_final_state_json", which fills both for older episodes from their goal set's env and
    # final_x/final_y); final_x/final_y stay its first two numbers (the Wall's dot, PushT's agent).
    task: str | None = None
    final_state_json: str | None = None


class EpisodeSignalRow(SQLModel, table=True):
    __tablename__ = "episode_signals"
    episode_id: int = Field(foreign_key="episodes.id", primary_key=True)
    name: str = Field(primary_key=True)
    value: float


class RunSignalRow(SQLModel, table=True):
    __tablename__ = "run_signals"
    run_id: int = Field(foreign_key="runs.id", primary_key=True)
    name: str = Field(primary_key=True)
    value: float


class ExternalSourceRow(SQLModel, table=True):
    __tablename__ = "external_sources"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True)
    file_hash: str
    path: str | None = None
    imported_at: str = Field(default_factory=utcnow)
    notes_json: str = "{}"


class ExternalVariantRow(SQLModel, table=True):
    __tablename__ = "external_variants"
    source_id: int = Field(foreign_key="external_sources.id", primary_key=True)
    variant_id: int = Field(foreign_key="variants.id", primary_key=True)
    name: str
    size_mib: float | None = None
    disk_bytes: int | None = None


class ExternalRunRow(SQLModel, table=True):
    __tablename__ = "external_runs"
    __table_args__ = (sa.UniqueConstraint("source_id", "variant_id", "budget", "seed"),)
    id: int | None = Field(default=None, primary_key=True)
    source_id: int = Field(foreign_key="external_sources.id")
    variant_id: int = Field(foreign_key="variants.id")
    variant_name: str
    budget: str
    seed: int
    n_episodes: int
    success_rate: float
    mean_final_dist: float | None = None
    size_mib: float | None = None
    signals_json: str = "{}"


class ExternalEpisodeRow(SQLModel, table=True):
    __tablename__ = "external_episodes"
    __table_args__ = (sa.UniqueConstraint("source_id", "variant_id", "budget", "seed", "episode"),)
    id: int | None = Field(default=None, primary_key=True)
    source_id: int = Field(foreign_key="external_sources.id")
    variant_id: int = Field(foreign_key="variants.id")
    variant_name: str
    budget: str
    seed: int
    episode: int
    success: bool
    init_dist: float
    final_dist: float | None = None
    signals_json: str = "{}"


class SensitivityRow(SQLModel, table=True):
    """One `mbq sensitivity` measurement: model x settings (key_hash), every unit x width in result_json."""

    __tablename__ = "sensitivities"
    id: int | None = Field(default=None, primary_key=True)
    model_id: int = Field(foreign_key="models.id")
    key_hash: str = Field(unique=True)
    settings_json: str = "{}"
    result_json: str = "{}"
    seconds: float | None = None
    code_version: str | None = None
    created_at: str = Field(default_factory=utcnow)


class StudyFileRow(SQLModel, table=True):
    """A study file's text as it was when `mbq study run` first met it (before planning anything).

    episodes_before: the study's episodes already stored at that moment (0: its declared comparisons
    were fixed before any of its data existed).
    """

    __tablename__ = "study_files"
    __table_args__ = (sa.UniqueConstraint("name", "content_hash"),)
    id: int | None = Field(default=None, primary_key=True)
    name: str
    content_hash: str
    text: str
    source: str | None = None
    episodes_before: int = 0
    created_at: str = Field(default_factory=utcnow)


class SequentialLookRow(SQLModel, table=True):
    """One look of a sequential comparison, recorded when it was taken (the design's audit trail)."""

    __tablename__ = "sequential_looks"
    __table_args__ = (sa.UniqueConstraint("study_file_id", "comparison", "look"),)
    id: int | None = Field(default=None, primary_key=True)
    study_file_id: int = Field(foreign_key="study_files.id")
    comparison: str
    look: int
    pairs: int
    a_only: int
    b_only: int
    decision: str
    created_at: str = Field(default_factory=utcnow)
