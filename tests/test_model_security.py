"""A model folder is data: loading it never runs code, and a bad file is refused by name."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from hybridloc.errors import InputError
from hybridloc.frontends.cnn.descriptor import NetConfig
from hybridloc.frontends.cnn.training import MODEL_FORMAT, load_model


class _Payload:
    """Unpickling this object runs ``os.system`` (what a planted checkpoint would do)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _model_folder(tmp_path, checkpoint_bytes_writer) -> None:
    cfg = NetConfig(width=0.125)
    (tmp_path / "model.json").write_text(json.dumps(
        {"format": MODEL_FORMAT, "net": cfg.to_dict(), "data": str(tmp_path)}))
    np.savez(tmp_path / "database.npz", descriptors=np.zeros((2, cfg.dim)),
             timestamps=np.arange(2.0), R=np.tile(np.eye(3), (2, 1, 1)), t=np.zeros((2, 3)),
             names=np.array(["a", "b"]))
    checkpoint_bytes_writer(tmp_path / "checkpoint.pt")


def test_planted_pickle_payload_does_not_run(tmp_path):
    marker = tmp_path / "pwned"
    _model_folder(tmp_path, lambda p: torch.save({"state_dict": _Payload(str(marker))}, p))
    # the payload is live: plain unpickling would run it (the reference this test guards)
    with pytest.raises(InputError, match=r"checkpoint.pt: not a weights-only checkpoint"):
        load_model(tmp_path)
    assert not marker.exists()
    torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert marker.exists(), "the planted payload should run under an unrestricted load"


@pytest.mark.parametrize("content, where", [
    (b"", "checkpoint.pt"), (b"PK\x03\x04truncated", "checkpoint.pt"),
])
def test_corrupt_checkpoint_is_refused(tmp_path, content, where):
    _model_folder(tmp_path, lambda p: p.write_bytes(content))
    with pytest.raises(InputError, match=where):
        load_model(tmp_path)


def test_truncated_checkpoint_and_bad_metadata_are_refused(tmp_path):
    from hybridloc.frontends.cnn.descriptor import Siamese
    net = Siamese(NetConfig(width=0.125))
    buf = tmp_path / "full.pt"
    torch.save({"state_dict": net.state_dict()}, buf)
    data = buf.read_bytes()
    _model_folder(tmp_path, lambda p: p.write_bytes(data[: len(data) // 2]))
    with pytest.raises(InputError, match="checkpoint.pt"):
        load_model(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(data)
    load_model(tmp_path)                                   # the intact folder loads
    (tmp_path / "model.json").write_text('{"format": ')
    with pytest.raises(InputError, match="model.json: not a readable JSON file"):
        load_model(tmp_path)
    (tmp_path / "model.json").write_text(json.dumps({"format": MODEL_FORMAT, "net": {"x": 1}}))
    with pytest.raises(InputError, match="model.json: no valid network configuration"):
        load_model(tmp_path)
    (tmp_path / "model.json").write_text(json.dumps(
        {"format": MODEL_FORMAT, "net": NetConfig(width=0.125).to_dict(), "data": "."}))
    (tmp_path / "database.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(InputError, match="database.npz: not a database"):
        load_model(tmp_path)
