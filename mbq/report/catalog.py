"""The names of the report's pieces, importable without matplotlib (for the CLI's help text).

`mbq.report.build.PIECES` defines what each piece is; a test keeps the two in step.
"""

TABLES = ("baseline-effects", "core-outcomes", "frontier-table", "paired-effects", "episodes-needed", "noise-split", "size-fairness",
          "matchups", "difficulty-bins", "planners", "planner-interaction-table")
FIGURES = ("baseline-forest", "frontier", "bit-ladder", "budget-sensitivity", "allocation-map", "retention", "forest", "difficulty",
           "mechanistic", "planner-interaction")
