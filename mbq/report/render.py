"""A small table model rendered as booktabs LaTeX or as Markdown.

Cells are raw values; formatting happens here, once, so both outputs show the same digits.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Sequence

_LATEX_SPECIALS = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
}
# Characters outside Latin-1 that the report's own texts use; pdflatex with T1 fonts has no glyph for them.
_LATEX_UNICODE = {
    "±": r"$\pm$",
    "√": r"$\surd$",
    "−": r"$-$",
    "–": "--",
    "—": "---",
    "ρ": r"$\rho$",
    "Δ": r"$\Delta$",
    "·": r"$\cdot$",
    "≤": r"$\leq$",
    "≥": r"$\geq$",
    "×": r"$\times$",
    "…": r"\ldots{}",
}
_LATEX_RE = re.compile("|".join(re.escape(k) for k in (*_LATEX_SPECIALS, *_LATEX_UNICODE)))


def latex_escape(text: str) -> str:
    """Escape every character that is special to LaTeX (variant names carry underscores).

    Characters pdflatex cannot typeset (outside Latin-1 and not mapped) become '?', so a stray name
    never breaks the compile.
    """
    out = _LATEX_RE.sub(lambda m: _LATEX_SPECIALS.get(m.group(0)) or _LATEX_UNICODE[m.group(0)], str(text))
    return "".join(c if ord(c) < 256 else "?" for c in out)


_CODE_RE = re.compile(r"`([^`]+)`")


def latex_code(text: str) -> str:
    """A command as LaTeX typewriter text that copies back exactly: `--` stays two hyphens, quotes straight."""
    out = latex_escape(text).replace("-", "-{}").replace("'", r"\textquotesingle{}")
    return r"\texttt{" + out.replace('"', r"\textquotedbl{}") + "}"


def latex_text(text: str) -> str:
    """Prose for LaTeX: `backticked` spans become typewriter commands (no curly quotes, no en dashes);
    elsewhere the text is escaped and a double hyphen is kept as two hyphens."""
    parts = _CODE_RE.split(str(text))
    out = []
    for i, part in enumerate(parts):
        out.append(latex_code(part) if i % 2 else latex_escape(part).replace("--", "-{}-"))
    return "".join(out)


def markdown_escape(text: str) -> str:
    """Escape the characters that would break a Markdown table cell or turn into emphasis.

    `Code spans` are left as they are (a backslash there would show), except for "|" in a table.
    """
    parts = _CODE_RE.split(str(text))
    return "".join(f"`{p.replace('|', '&#124;')}`" if i % 2 else
                   p.replace("|", r"\|").replace("_", r"\_").replace("*", r"\*") for i, p in enumerate(parts))


@dataclass(frozen=True)
class Num:
    """A number with its display precision.

    kind: 'f' fixed (`digits` decimals), 'p' p value, 'i' integer, 'pct' percent, 'size' MiB (decimals by magnitude).
    """

    value: float | int | None
    digits: int = 2
    kind: str = "f"

    def text(self) -> str:
        v = self.value
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return ""
        if self.kind == "i":
            return str(int(v))
        if self.kind == "p":
            if v < 0.001:
                return "<0.001"
            return f"{v:.3f}"
        if self.kind == "size":
            # MiB: one decimal for real models, more digits for the tiny test models (0.043 MiB)
            a = abs(v)
            nd = 1 if a >= 10 else (2 if a >= 1 else (3 if a >= 0.01 else 5))
            return f"{v:.{nd}f}"
        if self.kind == "pct":
            return f"{100 * v:.{self.digits}f}%"
        s = f"{v:.{self.digits}f}"
        # -0.00 reads as a sign where there is none
        return s[1:] if s.startswith("-") and float(s) == 0 else s


@dataclass(frozen=True)
class Interval:
    """A confidence interval shown as [lo, hi]."""

    low: float | None
    high: float | None
    digits: int = 2
    mark: str = ""  # a footnote mark after the interval (e.g. "*": another method stood in)

    def text(self) -> str:
        if self.low is None or self.high is None or _nan(self.low) or _nan(self.high):
            return ""
        return f"[{Num(self.low, self.digits).text()}, {Num(self.high, self.digits).text()}]{self.mark}"


def _nan(x) -> bool:
    return isinstance(x, float) and math.isnan(x)


@dataclass(frozen=True)
class Table:
    """One report table.

    key: the --only name (e.g. "paired-effects"); columns: header labels (plain text);
    align: one of l/r/c per column; rows: raw cells (str, int, float, Num, Interval, None);
    rules_after: row indices followed by a \\midrule (groups such as budgets); notes: lines printed under
    the table (sources, rules applied).
    """

    key: str
    title: str
    caption: str
    columns: Sequence[str]
    rows: Sequence[Sequence[Any]]
    align: str = ""
    rules_after: frozenset[int] = field(default_factory=frozenset)
    notes: Sequence[str] = ()

    def __post_init__(self):
        n = len(self.columns)
        for i, r in enumerate(self.rows):
            if len(r) != n:
                raise ValueError(f"table {self.key}: row {i} has {len(r)} cells, expected {n}")
        if self.align and len(self.align) != n:
            raise ValueError(f"table {self.key}: align {self.align!r} does not match {n} columns")

    @property
    def alignment(self) -> str:
        return self.align or ("l" + "r" * (len(self.columns) - 1))

    def to_latex(self, label: str | None = None, here: bool = False) -> str:
        """A complete table environment (booktabs, no vertical rules), ready to paste into a paper.

        here=True places it exactly where it stands ([H], needs the float package), as the report does so
        that a section heading never ends a page without its table.
        """
        lines = [
            r"\begin{table}[H]" if here else r"\begin{table}[htbp]",
            r"\centering",
            r"\small",
            rf"\caption{{{latex_text(self.caption)}}}",
            rf"\label{{{label or 'tab:' + self.key}}}",
            r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%",
            rf"\begin{{tabular}}{{{self.alignment}}}",
            r"\toprule",
            " & ".join(rf"\textbf{{{latex_escape(c)}}}" for c in self.columns) + r" \\",
            r"\midrule",
        ]
        for i, row in enumerate(self.rows):
            lines.append(" & ".join(_latex_cell(c) for c in row) + r" \\")
            if i in self.rules_after and i != len(self.rows) - 1:
                lines.append(r"\midrule")
        lines += [r"\bottomrule", r"\end{tabular}%", "}"]
        if self.notes:
            lines.append(r"\par\smallskip\footnotesize")
            lines.append(r"\\ ".join(latex_text(n) for n in self.notes))
        lines.append(r"\end{table}")
        return "\n".join(lines) + "\n"

    def to_markdown(self) -> str:
        """A GitHub-flavoured Markdown table with its caption and notes."""
        al = {"l": ":---", "r": "---:", "c": ":---:"}
        out = [f"**{self.title}.** {self.caption}", ""]
        out.append("| " + " | ".join(markdown_escape(c) for c in self.columns) + " |")
        out.append("| " + " | ".join(al.get(a, "---") for a in self.alignment) + " |")
        for row in self.rows:
            out.append("| " + " | ".join(markdown_escape(cell_text(c)) for c in row) + " |")
        if self.notes:
            out.append("")
            out += [f"*{markdown_escape(n)}*  " for n in self.notes]
        return "\n".join(out) + "\n"


def cell_text(c: Any) -> str:
    """A cell as plain text (what Markdown and terminal tables show)."""
    if c is None:
        return "–"
    if isinstance(c, (Num, Interval)):
        return c.text() or "–"
    if isinstance(c, bool):
        return "yes" if c else ""
    if isinstance(c, int):
        return str(c)
    if isinstance(c, float):
        return Num(c).text() or "–"
    return str(c)


def _latex_cell(c: Any) -> str:
    if c is None or (isinstance(c, (Num, Interval)) and not c.text()):
        return "--"
    if isinstance(c, bool):
        return r"$\star$" if c else ""
    if isinstance(c, (Num, Interval, int, float)):
        text = cell_text(c)
        # typeset numbers in math mode so a minus is a minus, not a hyphen
        return "$" + text.replace("%", r"\%").replace("<", "<") + "$"
    return latex_escape(c)
