"""Tables as Markdown, CSV and LaTeX ``tabular``, from one list of rows (so that the report, a
spreadsheet and a paper show the same numbers)."""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np


def _num(v: Any, digits: int = 4) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan" if v != v else ("inf" if v > 0 else "-inf")
        return f"{v:.{digits}f}" if abs(v) < 1000 else f"{v:.1f}"
    return str(v)


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
        "Δ": r"$\Delta$", "°": r"$^\circ$", "±": r"$\pm$"}


def tex_escape(text: str) -> str:
    """LaTeX text of ``text``: special characters escaped, Δ ° ± in math mode (plain ASCII out,
    for any LaTeX setup)."""
    return "".join(_TEX.get(c, c) for c in text)


@dataclass
class Table:
    """``columns`` (header texts) and ``rows`` (one value per column: str, int or float)."""

    columns: Sequence[str]
    rows: Sequence[Sequence[Any]]

    def markdown(self, digits: int = 4) -> list[str]:
        out = ["| " + " | ".join(self.columns) + " |", "|" + "---|" * len(self.columns)]
        out += ["| " + " | ".join(_num(v, digits) for v in r) + " |" for r in self.rows]
        return out

    def csv(self) -> str:
        """Full precision (``repr`` of floats), one header line."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.columns)
        for r in self.rows:
            w.writerow([repr(v) if isinstance(v, float) else v for v in r])
        return buf.getvalue()

    def latex(self, digits: int = 4) -> str:
        """A ``tabular`` (booktabs rules), text columns left, numbers right aligned."""
        num = [all(isinstance(r[j], (int, float)) for r in self.rows) if self.rows else False
               for j in range(len(self.columns))]
        spec = "".join("r" if n else "l" for n in num)
        lines = [f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
                 " & ".join(tex_escape(c) for c in self.columns) + " \\\\", "\\midrule"]
        lines += [" & ".join(tex_escape(_num(v, digits)) for v in r) + " \\\\"
                  for r in self.rows]
        lines += ["\\bottomrule", "\\end{tabular}"]
        return "\n".join(lines) + "\n"


#: A column of a metric table: the path of keys into a metrics.json stream block, and a scale.
Column = tuple[tuple[str, ...], float]


def metric_value(block: Mapping[str, Any], path: Sequence[str]) -> float:
    """The number at ``path`` in a metrics block (nan where it is missing or empty)."""
    d: Any = block
    for k in path:
        if not isinstance(d, Mapping) or k not in d:
            return float("nan")
        d = d[k]
    return float(d) if isinstance(d, (int, float)) else float("nan")


def metric_table(label: str, blocks: Mapping[str, Sequence[Mapping[str, Any]]],
                 columns: Mapping[str, Column]) -> Table:
    """One row per name of ``blocks`` (its metrics blocks, one per run), each column the mean
    over the runs of its value times its scale; a column whose values are whole numbers stays
    an integer."""
    rows = []
    for name, runs in blocks.items():
        row: list[Any] = [name]
        for path, scale in columns.values():
            v = scale * float(np.mean([metric_value(b, path) for b in runs]))
            row.append(int(v) if path == ("n_frames",) and v.is_integer() else v)
        rows.append(row)
    return Table([label, *columns], rows)
