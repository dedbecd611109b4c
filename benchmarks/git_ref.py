"""A module of this repository as it was at an earlier commit, loaded beside today's in one
process, so that a benchmark alternates the two on the same data (``pf_kernels_ab.py``,
``vo_ab.py``): its source read with ``git show REF:PATH``, written into a scratch folder and
imported under a name of its own; what it imports is today's."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable


def load_at(ref: str, path: str, name: str, folder: Path,
            edit: Callable[[str], str] = lambda src: src) -> Any:
    """The repository's ``path`` at ``ref`` as module ``name`` (its source passed through
    ``edit`` first), written into ``folder``; typed ``Any``: an earlier module's attributes
    are not today's."""
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "show", f"{ref}:{path}"], cwd=root, check=True,
                             capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise SystemExit(f"git show {ref}:{path} failed: {e}") from None
    file = folder / f"{name}.py"
    file.write_text(edit(src))
    spec = importlib.util.spec_from_file_location(name, file)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module           # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module
