"""The wheel installs frontends/ and backends/ as hybridloc.frontends / hybridloc.backends only."""
from __future__ import annotations

import subprocess
import sys
import zipfile

import pytest
from conftest import ROOT


@pytest.mark.slow
def test_wheel_imports_subpackages(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(dist), str(ROOT)], check=True, cwd=tmp_path)
    wheel = next(dist.glob("hybridloc-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "hybridloc/frontends/__init__.py" in names and "hybridloc/backends/__init__.py" in names
    tops = {n.split("/")[0] for n in names}
    assert "frontends" not in tops and "backends" not in tops
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True)
    code = (f"import sys; sys.path.insert(0, {str(target)!r}); import hybridloc.frontends as f, "
            "hybridloc.backends as b, hybridloc; print(f.__file__); print(b.__file__); "
            "import importlib.util as u; print(u.find_spec('backends') is None or "
            "'site-packages' in str(u.find_spec('backends').origin))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, cwd=tmp_path).stdout.split()
    assert out[0].startswith(str(target)) and out[1].startswith(str(target))
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    import hybridloc
    assert f"Version: {hybridloc.__version__}" in text          # one version, from the package
    assert "Classifier: License :: OSI Approved :: MIT License" in text
    assert "Project-URL: " in text
    requires = [ln for ln in text.splitlines() if ln.startswith("Requires-Dist: ")]
    for name in ("torch", "opencv-python-headless"):       # only through the cnn extra
        mine = [ln for ln in requires if ln.split()[1].startswith(name)]
        assert mine and all("extra ==" in ln for ln in mine)
        assert any('extra == "cnn"' in ln for ln in mine)
    assert any(n.endswith("LICENSE") for n in names)


def test_version_flag(capsys):
    import hybridloc
    from hybridloc.cli.main import main
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hybridloc {hybridloc.__version__}"
