"""The report's tables as CSV (read back equal at full precision) and LaTeX (plain ASCII, every
row and column there, special characters escaped)."""
from __future__ import annotations

import csv
import io

from hybridloc.evaluation.tables import Table


def test_csv_round_trips_and_latex_is_ascii():
    t = Table(["stream", "mean Δt (m)", "recall 5cm/5°", "n"],
              [["isam2_causal", 0.1234567890123, 0.5, 3], ["a&b_%", float("nan"), 1.0, 4]])
    rows = list(csv.reader(io.StringIO(t.csv())))
    assert rows[0] == list(t.columns)
    assert float(rows[1][1]) == 0.1234567890123 and rows[2][0] == "a&b_%"
    tex = t.latex()
    assert tex.isascii()
    assert r"\begin{tabular}{lrrr}" in tex and r"\end{tabular}" in tex
    assert r"isam2\_causal & 0.1235 & 0.5000 & 3 \\" in tex
    assert r"a\&b\_\% & nan" in tex and r"mean $\Delta$t (m)" in tex and r"5cm/5$^\circ$" in tex
    md = t.markdown()
    assert md[0].startswith("| stream |") and len(md) == 4
