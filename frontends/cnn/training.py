"""Training the descriptor network with contrastive pairs drawn from posed training frames, and
model folders (checkpoint with its configuration, the retrieval database)."""
from __future__ import annotations

import json
import logging
import math
import os
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.cnn.descriptor import NetConfig, Siamese, contrastive_loss, preprocess
from hybridloc.frontends.cnn.retrieval import Database, similar_poses
from hybridloc.io.datasets import ImageDataset, read_tum_rgbd
from hybridloc.io.files import atomic_write, check_regular_file, write_json
from hybridloc.io.trajectory import Trajectory

log = logging.getLogger("hybridloc")

MODEL_FORMAT = 1


@dataclass(frozen=True)
class TrainConfig:
    """``epochs`` x ``pairs_per_epoch`` pairs, half similar (< ``max_dist`` m and < ``max_deg``
    degrees apart, drawn within ``positive_window`` frames of the anchor) and half dissimilar;
    every ``val_every``-th frame is held out for recall@1."""

    epochs: int = 6
    pairs_per_epoch: int = 1024
    batch: int = 32
    lr: float = 1e-3
    margin: float = 1.0
    max_dist: float = 0.4
    max_deg: float = 20.0
    positive_window: int = 8
    val_every: int = 10
    seed: int = 0
    device: str = "cpu"

    def validate(self) -> "TrainConfig":
        """Raise :class:`ConfigError` naming the first setting out of range."""
        checks = [("epochs", self.epochs >= 1), ("batch", self.batch >= 1),
                  ("pairs_per_epoch", self.pairs_per_epoch >= self.batch),
                  ("lr", math.isfinite(self.lr) and self.lr > 0),
                  ("margin", math.isfinite(self.margin) and self.margin > 0),
                  ("max_dist", math.isfinite(self.max_dist) and self.max_dist > 0),
                  ("max_deg", math.isfinite(self.max_deg) and self.max_deg > 0),
                  ("positive_window", self.positive_window >= 1),
                  ("val_every", self.val_every >= 2), ("seed", self.seed >= 0)]
        for name, ok in checks:
            if not ok:
                raise ConfigError(f"training setting {name} = {getattr(self, name)!r} is out of "
                                  "range (epochs, batch >= 1; pairs >= batch; lr, margin > 0 "
                                  "and finite; seed >= 0)")
        return self


def load_images(ds: ImageDataset, size: tuple[int, int], progress: bool = False) -> torch.Tensor:
    """All images of ``ds`` at the network's input size, (N, 3, h, w) float in [0, 1]."""
    out = []
    it = range(0, len(ds), 64)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="load images", unit="batch", leave=False, delay=1.0)
    for s in it:
        out.append(preprocess([ds.image(i) for i in range(s, min(len(ds), s + 64))], size))
    return torch.cat(out)


def sample_pairs(poses: Trajectory, idx: np.ndarray, n: int, cfg: TrainConfig,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` pairs of indices into ``idx`` with labels: similar pairs near the anchor in the
    sequence, dissimilar pairs at random among the frames not similar to the anchor."""
    R, t = poses.R[idx], poses.t[idx]
    sim = similar_poses(R[:, None], t[:, None], R[None], t[None], cfg.max_dist, cfg.max_deg)
    m = len(idx)
    a = rng.integers(0, m, n)
    b = np.empty(n, dtype=np.int64)
    y = np.zeros(n, dtype=np.int64)
    for k in range(n):
        i = a[k]
        if k % 2 == 0:
            near = np.arange(max(0, i - cfg.positive_window), min(m, i + cfg.positive_window + 1))
            near = near[(near != i) & sim[i, near]]
            if len(near):
                b[k], y[k] = rng.choice(near), 1
                continue
        far = np.flatnonzero(~sim[i])
        b[k] = rng.choice(far) if len(far) else rng.integers(0, m)
        y[k] = int(sim[i, b[k]])
    return a, b, y


def describe(net: Siamese, images: torch.Tensor, device: str = "cpu", batch: int = 64
             ) -> np.ndarray:
    """Descriptors (N, dim) of preprocessed images, in evaluation mode."""
    if any(m.training for m in net.modules()):
        # eval() walks and sets every module: about 1 ms of the 6 ms a query frame's network
        # takes, so it is paid only when something is still in training mode
        net.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            out.append(net.branch(images[s:s + batch].to(device)).cpu().numpy())
    return np.concatenate(out).astype(np.float64)


def recall_at_1(db_desc: np.ndarray, db_poses: Trajectory, q_desc: np.ndarray,
                q_poses: Trajectory, max_dist: float = 0.4, max_deg: float = 20.0) -> float:
    """Fraction of queries whose nearest database descriptor is a similar pose."""
    nn_ = Database(db_desc, db_poses).nearest(q_desc)
    ok = similar_poses(q_poses.R, q_poses.t, db_poses.R[nn_], db_poses.t[nn_], max_dist, max_deg)
    return float(ok.mean())


def data_reference(data: Path, folder: Path) -> str:
    """Where a model folder records its training images: relative to the model folder, so
    that the two move together (the demo writes both into a staging folder it renames at the
    end; an absolute path would name the staging folder)."""
    return os.path.relpath(data.resolve(), folder.resolve())


def resolve_data(reference: str, folder: Path) -> Path:
    """The training images a model folder names (relative to it; absolute in older ones)."""
    ref = Path(reference)
    return ref if ref.is_absolute() else folder / ref


def _save_checkpoint(path: Path, net, opt, epoch: int, net_cfg: NetConfig, cfg: TrainConfig,
                     data: Path, history: list) -> None:
    """Tensors in ``checkpoint.pt`` (network and optimizer state, nothing else), metadata in
    ``checkpoint.json``: a model folder is data, and loading it never runs code."""
    meta = {"format": MODEL_FORMAT, "net": net_cfg.to_dict(), "train": asdict(cfg),
            "data": data_reference(data, path.parent), "epoch": epoch, "history": history}
    state = {"state_dict": net.state_dict(), "optimizer": opt.state_dict()}
    atomic_write(path, lambda f: torch.save(state, f), binary=True)
    write_json(path.with_suffix(".json"), meta)


def load_weights(path: Path, device: str = "cpu") -> dict:
    """``checkpoint.pt`` as tensors only (``torch.load(weights_only=True)``: its restricted
    unpickler refuses every global that is not a tensor or a plain container, so a planted
    pickle payload is never run). A file that is not such a checkpoint is an
    :class:`InputError` naming it."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - pickle, zip and torch errors alike: refuse the file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"not a weights-only checkpoint (refused to load it: {first})",
                         path) from None
    if not isinstance(state, dict) or not isinstance(state.get("state_dict"), dict):
        raise InputError("checkpoint holds no 'state_dict' of tensors", path)
    return state


def read_json(path: Path) -> dict:
    """A JSON object from ``path``, or an :class:`InputError` naming the file."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not a readable JSON file ({e})", path) from None
    if not isinstance(doc, dict):
        raise InputError("expected a JSON object", path)
    return doc


def frame_range(n: int, fraction: tuple[float, float] | None) -> range:
    """The frames ``[round(a n), round(b n))`` of ``fraction = (a, b)`` (all when None)."""
    if fraction is None:
        return range(n)
    a, b = fraction
    if not 0 <= a < b <= 1:
        raise ConfigError(f"frame fraction must satisfy 0 <= a < b <= 1, got {fraction}")
    return range(int(round(a * n)), int(round(b * n)))


def train(data: str | Path, out: str | Path, net_cfg: NetConfig = NetConfig(),
          cfg: TrainConfig = TrainConfig(), resume: bool = True, progress: bool = True,
          fraction: tuple[float, float] | None = None) -> dict:
    """Train on the posed frames of a TUM RGB-D folder ``data`` (``fraction``: only that part
    of its frames, in time order); write ``out/checkpoint.pt`` after every epoch (resumed when
    present and compatible), then ``out/database.npz`` and ``out/model.json``. Returns the
    training history."""
    cfg.validate()
    data, out = Path(data), Path(out)
    ds = read_tum_rgbd(data)
    ds = ds.subset(frame_range(len(ds), fraction))
    keep = np.flatnonzero(ds.has_pose())
    if len(keep) < 10:
        raise InputError(f"only {len(keep)} training frames have ground truth", data)
    ds = ds.subset(keep)
    poses = ds.poses()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    images = load_images(ds, net_cfg.input_size, progress)
    n = len(ds)
    val = np.arange(0, n, cfg.val_every)
    tr = np.setdiff1d(np.arange(n), val)
    net = Siamese(net_cfg).to(cfg.device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    ckpt = out / "checkpoint.pt"
    start, history = 0, []
    if resume and ckpt.exists():
        meta_ckpt = read_json(ckpt.with_suffix(".json")) if ckpt.with_suffix(".json").exists() \
            else {}
        if "net" not in meta_ckpt:
            raise InputError("checkpoint.json (the checkpoint's metadata) is missing or has no "
                             "'net'; use another --out or --no-resume", ckpt)
        if NetConfig.from_dict(meta_ckpt["net"]) != net_cfg:
            raise ConfigError(f"{ckpt}: checkpoint of another network configuration "
                              f"({meta_ckpt['net']}); use another --out or --no-resume")
        state = load_weights(ckpt, cfg.device)
        net.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        start, history = int(meta_ckpt["epoch"]), list(meta_ckpt["history"])
        log.info("resuming from %s at epoch %d", ckpt, start)
    steps = cfg.pairs_per_epoch // cfg.batch
    for epoch in range(start, cfg.epochs):
        net.train()
        a, b, y = sample_pairs(poses, tr, steps * cfg.batch, cfg, rng)
        it: Any = range(steps)
        if progress:
            from tqdm import tqdm
            it = tqdm(it, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", leave=False)
        t0, losses = time.perf_counter(), []
        for s in it:
            sl = slice(s * cfg.batch, (s + 1) * cfg.batch)
            xa = images[tr[a[sl]]].to(cfg.device)
            xb = images[tr[b[sl]]].to(cfg.device)
            gain = 1 + 0.1 * torch.randn(len(xa), 1, 1, 1, device=cfg.device)
            da, db = net(torch.clamp(xa * gain, 0, 1), torch.clamp(xb * gain, 0, 1))
            loss = contrastive_loss(da, db, torch.from_numpy(y[sl]).to(cfg.device), cfg.margin)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if progress:
                it.set_postfix(loss=f"{np.mean(losses[-10:]):.4f}")
        secs = time.perf_counter() - t0
        desc = describe(net, images, cfg.device)
        rec = recall_at_1(desc[tr], poses.subset(tr), desc[val], poses.subset(val),
                          cfg.max_dist, cfg.max_deg)
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)),
                        "val_recall_at_1": rec, "pairs_per_second": steps * cfg.batch / secs})
        log.info("epoch %d: loss %.4f, validation recall@1 %.3f, %.0f pairs/s", epoch + 1,
                 history[-1]["loss"], rec, history[-1]["pairs_per_second"])
        _save_checkpoint(ckpt, net, opt, epoch + 1, net_cfg, cfg, data, history)
    desc = describe(net, images, cfg.device)
    atomic_write(out / "database.npz", lambda f: np.savez(
        f, descriptors=desc, timestamps=poses.timestamps, R=poses.R, t=poses.t,
        names=np.array(poses.names)), binary=True)
    write_json(out / "model.json", {"format": MODEL_FORMAT, "net": net_cfg.to_dict(),
                                    "train": asdict(cfg), "data": data_reference(data, out),
                                    "history": history})
    return {"history": history, "frames": n}


@dataclass
class Model:
    """A trained model folder: the network (eval mode), its config and the database."""

    net: Siamese
    config: NetConfig
    database: Database
    data: Path
    names: list[str]
    device: str = "cpu"

    def describe_images(self, images: list[np.ndarray], threads: int | None = None
                        ) -> np.ndarray:
        """Descriptors (N, dim) of RGB uint8 images; ``threads``: torch's CPU threads for this
        call (None: torch's setting), restored after."""
        x = preprocess(images, self.config.input_size)
        if threads is None or self.device != "cpu":
            return describe(self.net, x, self.device)
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return describe(self.net, x, self.device)
        finally:
            torch.set_num_threads(before)


def load_model(folder: str | Path, device: str = "cpu", data: str | Path | None = None) -> Model:
    """Load ``checkpoint.pt``, ``model.json`` and ``database.npz`` from a model folder; ``data``
    overrides where the training images are (for matching)."""
    folder = Path(folder)
    meta_p, ckpt_p, db_p = folder / "model.json", folder / "checkpoint.pt", folder / "database.npz"
    for p in (meta_p, ckpt_p, db_p):
        if not p.exists():
            raise InputError("not found: is this a model folder written by 'hybridloc train'?", p)
        check_regular_file(p)
    meta = read_json(meta_p)
    if meta.get("format") != MODEL_FORMAT:
        raise InputError(f"model format {meta.get('format')!r}, expected {MODEL_FORMAT}", meta_p)
    try:
        cfg = NetConfig.from_dict(meta["net"])
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"no valid network configuration 'net' ({e})", meta_p) from None
    state = load_weights(ckpt_p, device)
    net = Siamese(cfg).to(device)
    try:
        net.load_state_dict(state["state_dict"])
    except RuntimeError as e:
        raise InputError(f"weights do not fit the configured network: {e}", ckpt_p) from None
    net.eval()
    try:
        with np.load(db_p, allow_pickle=False) as z:
            names = [str(n) for n in z["names"]]
            desc = np.asarray(z["descriptors"], dtype=np.float64)
            poses = Trajectory(z["timestamps"], z["R"], z["t"], names)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise InputError(f"not a database written by 'hybridloc train' ({e})", db_p) from None
    if desc.ndim != 2 or desc.shape[1] != cfg.dim:
        raise InputError(f"database descriptors of shape {desc.shape}, the network makes "
                         f"{cfg.dim} per image", db_p)
    return Model(net, cfg, Database(desc, poses),
                 Path(data) if data else resolve_data(meta["data"], folder), names, device)
