"""Declarative studies: a TOML file of stages (variants x budgets x seeds), comparisons and a report."""

from mbq.study.spec import Cell, Comparison, Stage, StudySpec, list_shipped_studies, load_study

__all__ = ["Cell", "Comparison", "Stage", "StudySpec", "list_shipped_studies", "load_study"]
