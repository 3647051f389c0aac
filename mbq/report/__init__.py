"""Every table and figure of a study, generated from plain records through mbq.stats.

Pure except for matplotlib (figures on their own Agg canvas; the process's backend is never switched): never imports typer, rich, sqlmodel or mbq.db. Modules:
`palette` (one colour/marker per family), `frontier` (Pareto logic, frontier points), `figures` (the
eight figures), `tables` (the study's tables), `render` (booktabs LaTeX / Markdown), `data` (stats
results for a report, with notes for what is missing), `build` (LaTeX or Markdown report).
"""
