"""Frontends and backends of other packages through entry points; a plugin that cannot be
imported is hidden and the log says so; a plugin never replaces a built-in."""
from __future__ import annotations

import logging

from hybridloc.app import registry


def install_plugin(tmp_path, monkeypatch) -> None:
    """A distribution on sys.path, as pip would leave it: a .dist-info with entry_points.txt."""
    dist = tmp_path / "hlplug-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hlplug\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[hybridloc.backends]\nfancy = hlplug_ok:Fancy\nbroken = hlplug_broken:Thing\n"
        "isam2 = hlplug_ok:Fancy\n\n[hybridloc.frontends]\nmyfilter = hlplug_ok:MyFilter\n")
    (tmp_path / "hlplug_ok.py").write_text(
        "from dataclasses import dataclass\n\n@dataclass\nclass FancyConfig:\n"
        "    lag_frames: int = 3\n\nclass Fancy:\n    config_class = FancyConfig\n"
        "    backend_name = 'fancy'\n    def __init__(self, cfg):\n        self.cfg = cfg\n\n"
        "class MyFilter:\n    pass\n")
    (tmp_path / "hlplug_broken.py").write_text("raise ImportError('needs libfoo')\n")
    monkeypatch.syspath_prepend(str(tmp_path))


def test_entry_point_plugins_are_found_and_broken_ones_are_reported(tmp_path, monkeypatch,
                                                                     caplog):
    install_plugin(tmp_path, monkeypatch)
    with caplog.at_level(logging.WARNING, logger="hybridloc"):
        backends = registry.available_backends()
        frontends = registry.available_frontends()
    assert backends["isam2"] is registry.BACKENDS["isam2"]          # built-in kept
    assert backends["fancy"].__name__ == "Fancy" and "broken" not in backends
    assert "myfilter" in frontends and "pf" in frontends
    text = caplog.text
    assert "'broken' is hidden" in text and "needs libfoo" in text and "hlplug" in text
    assert "'isam2'" in text and "built in" in text
    b = registry.make_backend("fancy", {"lag_frames": 7, "robust": "huber"})
    assert b.cfg.lag_frames == 7                       # configured from the [backend] table


def test_without_plugins_only_the_built_ins(caplog):
    with caplog.at_level(logging.WARNING, logger="hybridloc"):
        assert set(registry.available_backends()) >= {"isam2", "batch"}
    assert "hidden" not in caplog.text
