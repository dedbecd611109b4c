"""The core install (without the ``cnn`` extra): pose files are filtered, smoothed and evaluated
with torch and OpenCV unimportable, and what needs them says which extra installs them."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT, shared

# a sitecustomize on PYTHONPATH: every process of the run (sweep workers too) finds neither
BLOCKER = '''
import sys
class _Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "cv2"):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
sys.meta_path.insert(0, _Blocked())
'''

REPORT = ("import atexit, sys\natexit.register(lambda: print('LOADED', sorted({m.split('.')[0] "
          "for m in sys.modules} & {'torch', 'cv2'})))\n")


def core(tmp_path, *argv: str) -> subprocess.CompletedProcess:
    site = tmp_path / "blocked"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(BLOCKER + REPORT)
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run([sys.executable, "-m", "hybridloc.cli.main", *argv], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)


@pytest.mark.integration
def test_pose_files_run_without_torch_and_opencv(tmp_path):
    f = shared("floor_cnn_estimates")
    out = tmp_path / "run"
    p = core(tmp_path, "run", "--fused", str(f / "fused.npy"), "--unfused",
             str(f / "unfused.npy"), "--groundtruth", str(f / "groundtruth.npy"), "--backend",
             "isam2,batch", "--runs", "1", "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    assert "LOADED []" in p.stdout                    # neither was imported, none failed
    doc = json.loads((out / "metrics.json").read_text())
    s = doc["runs"][0]["streams"]
    assert s["isam2_lagged"]["translation"]["mean"] < s["fused"]["translation"]["mean"]
    p = core(tmp_path, "evaluate", "--estimate", str(out / "run_000" / "isam2_lagged.txt"),
             "--groundtruth", str(out / "groundtruth.txt"))
    assert p.returncode == 0 and "LOADED []" in p.stdout, p.stderr
    # the same numbers as a run with everything installed
    full = tmp_path / "full"
    from hybridloc.cli.main import main
    assert main(["run", "--fused", str(f / "fused.npy"), "--unfused", str(f / "unfused.npy"),
                 "--groundtruth", str(f / "groundtruth.npy"), "--backend", "isam2,batch",
                 "--runs", "1", "--out", str(full), "--quiet"]) == 0
    t = json.loads((full / "metrics.json").read_text())["runs"][0]["streams"]
    assert t["isam2_lagged"]["translation"] == s["isam2_lagged"]["translation"]


@pytest.mark.integration
@pytest.mark.parametrize("argv, needs", [
    (["demo", "--out", "d"], "the image demo"),
    (["train", "--data", "{tum}", "--out", "m"], "training the CNN"),
    (["synth", "--out", "s"], "rendering a room"),
    (["run", "--images", "{tum}", "--model", "m", "--out", "r"], "an image run"),
])
def test_image_commands_name_the_missing_extra(tmp_path, argv, needs):
    argv = [a.replace("{tum}", str(shared("tum_fr1_rpy_10hz"))) for a in argv]
    p = core(tmp_path, *argv)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert needs in last and 'pip install "hybridloc[cnn]"' in last
    assert not any((tmp_path / d).exists() for d in ("d", "m", "s", "r"))


def test_the_wheel_keeps_torch_and_opencv_in_the_cnn_extra():
    """The core's requirements name neither; the cnn and test extras both; README command 1
    installs the cnn extra (the demo needs it)."""
    try:
        import tomllib
    except ImportError:                # Python 3.10
        import tomli as tomllib
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core_deps = " ".join(meta["dependencies"])
    assert "torch" not in core_deps and "opencv" not in core_deps
    for extra in ("cnn", "test"):
        deps = " ".join(meta["optional-dependencies"][extra])
        assert "torch" in deps and "opencv-python-headless" in deps
    first = (ROOT / "README.md").read_text().split("```bash\n")[1].splitlines()[1]
    assert '-e ".[cnn]"' in first and "hybridloc demo" in first
