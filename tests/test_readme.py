"""The README's Python examples run as written (on the shared data)."""
from __future__ import annotations

import re

import pytest
from conftest import ROOT, shared


def blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_readme_has_the_examples():
    assert len(blocks()) >= 2


@pytest.mark.parametrize("i", range(len(blocks())))
def test_readme_example_runs(i, tmp_path, monkeypatch):
    data = shared()
    code = blocks()[i].replace("../shared/data", str(data))
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, f"README.md block {i}", "exec"), scope)
    if "loc" in scope:                                   # the streaming example
        s = scope["streams"]
        assert {"pf", "isam2_causal", "isam2_lagged"} <= set(s)
        assert len(s["isam2_lagged"].trajectory) == len(scope["z"])
    else:
        assert (tmp_path / "top.png").exists()
