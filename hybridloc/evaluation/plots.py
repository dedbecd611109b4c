"""Figures in the style of the paper's Figures 2 to 5, and error distributions (PNG).

Every function takes arrays / trajectories and writes one PNG atomically; none computes a
metric itself (see :mod:`hybridloc.evaluation.metrics`).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hybridloc.evaluation.consistency import anees_summary  # noqa: E402
from hybridloc.io.files import atomic_write  # noqa: E402
from hybridloc.io.trajectory import Trajectory  # noqa: E402

COLORS = {"groundtruth": "k", "measurements": "tab:gray", "unfused": "tab:olive",
          "fused": "tab:gray", "pf": "tab:blue", "isam2_causal": "tab:orange",
          "isam2_lagged": "tab:red", "isam2_smoothed": "tab:purple", "batch": "tab:green",
          "cnn_unfused": "tab:olive", "cnn_fused": "tab:cyan"}


def _color(name: str, i: int) -> str:
    return COLORS.get(name, f"C{i % 10}")


def save(fig, path: str | Path) -> Path:
    """Save a figure as PNG atomically and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write(path, lambda f: f.write(buf.getvalue()), binary=True)


def errors_per_frame(errors: Mapping[str, Mapping[str, np.ndarray]], path: str | Path,
                     frames: Mapping[str, np.ndarray] | None = None, title: str = "",
                     log: bool = True) -> Path:
    """Figures 2 and 3: translation error (m) and chordal rotation error per frame, per stream.

    ``errors[name] = {"translation": (n,), "rotation": (n,)}``; ``frames[name]`` the frame
    indices of those values (default 0..n-1).
    """
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for i, (name, e) in enumerate(errors.items()):
        x = frames[name] if frames and name in frames else np.arange(len(e["translation"]))
        for ax, key in zip(axes, ("translation", "rotation")):
            ax.plot(x, e[key], ".-", ms=3, lw=1, color=_color(name, i), label=name)
    axes[0].set_ylabel("translation error (m)")
    axes[1].set_ylabel("chordal rotation error")
    axes[1].set_xlabel("frame")
    for ax in axes:
        if log:
            ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(ncol=4, fontsize=8)
    if title:
        axes[0].set_title(title)
    return save(fig, path)


def _bounds(gt: Trajectory, sel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    p = gt.t if sel is None else gt.t[sel]
    lo, hi = p.min(0), p.max(0)
    c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.05) * 1.3
    return c - r, c + r


def _clip(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Points outside the box become NaN (matplotlib's 3D axes do not clip)."""
    p = p.copy()
    p[((p < lo) | (p > hi)).any(1)] = np.nan
    return p


def trajectories_3d(gt: Trajectory | None, streams: Mapping[str, Trajectory], path: str | Path,
                    every: int = 5, zoom: slice | None = None, title: str = "",
                    axis_length: float | None = None, oriented: Sequence[str] = (),
                    points_only: Sequence[str] = ()) -> Path:
    """Figure 4 (and 5 with ``zoom``): 3D positions against ground truth, with the camera's
    orientation (x red, y green, z blue axes) drawn every ``every``-th pose for the ground truth
    and the streams named in ``oriented``. Streams in ``points_only`` (raw measurements) are
    drawn as dots. Axis limits follow the ground truth (``zoom``: only those frames); points
    outside them are not drawn, so that outliers do not squash the plot. Without ground truth
    (``gt`` None) the limits follow the first stream."""
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(111, projection="3d")
    ref = gt if gt is not None else next(iter(streams.values()))
    sel = np.arange(len(ref))[zoom] if zoom is not None else None
    lo, hi = _bounds(ref, sel)
    L = axis_length or float((hi - lo).max()) * 0.05
    items = ([("groundtruth", gt)] if gt is not None else []) + list(streams.items())
    for i, (name, tr) in enumerate(items):
        idx = np.arange(len(tr)) if sel is None else sel
        p = _clip(tr.t[idx], lo, hi)
        style = "." if name in points_only else ".-"
        ax.plot(p[:, 0], p[:, 1], p[:, 2], style, ms=2 if style == ".-" else 3, lw=1,
                color=_color(name, i), label=name)
        if name != "groundtruth" and name not in oriented:
            continue
        for k in idx[::every]:
            if np.isnan(_clip(tr.t[k:k + 1], lo, hi)).any():
                continue
            for a, col in enumerate(("r", "g", "b")):
                e = tr.t[k] + L * tr.R[k][:, a]
                ax.plot([tr.t[k, 0], e[0]], [tr.t[k, 1], e[1]], [tr.t[k, 2], e[2]], col, lw=0.8,
                        alpha=0.9 if name == "groundtruth" else 0.5)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=8, loc="upper left")
    if title:
        ax.set_title(title)
    return save(fig, path)


def top_view(gt: Trajectory | None, streams: Mapping[str, Trajectory], path: str | Path,
             title: str = "", points_only: Sequence[str] = ()) -> Path:
    """x-y positions seen from above, axis limits from the ground truth (without it, ``gt``
    None: from the first stream)."""
    fig, ax = plt.subplots(figsize=(7, 7))
    lo, hi = _bounds(gt if gt is not None else next(iter(streams.values())))
    items = ([("groundtruth", gt)] if gt is not None else []) + list(streams.items())
    for i, (name, tr) in enumerate(items):
        p = _clip(tr.t, lo, hi)
        style = "." if name in points_only else ".-"
        ax.plot(p[:, 0], p[:, 1], style, ms=2 if style == ".-" else 3, lw=1,
                color=_color(name, i), label=name)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save(fig, path)


def uncertainty(streams: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
                title: str = "", xlabel: str = "frame") -> Path:
    """Per-frame uncertainty: ``streams[name] = (x (N,), covs (N, 6, 6))`` in gtsam's chart,
    ``x`` the frame indices (or times, with ``xlabel``); plots the root mean square of the three
    rotation standard deviations (deg) and of the three translation ones (m), log scale (NaN
    covariances are gaps)."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i, (name, (ts, covs)) in enumerate(streams.items()):
        d = np.diagonal(np.asarray(covs, dtype=np.float64), axis1=1, axis2=2)
        with np.errstate(invalid="ignore"):
            rot = np.degrees(np.sqrt(np.abs(d[:, :3]).mean(1)))
            trans = np.sqrt(np.abs(d[:, 3:]).mean(1))
        axes[0].plot(ts, rot, lw=1, color=_color(name, i), label=name)
        axes[1].plot(ts, trans, lw=1, color=_color(name, i), label=name)
    axes[0].set_ylabel("rotation std (deg, rms of 3)")
    axes[1].set_ylabel("translation std (m, rms of 3)")
    axes[1].set_xlabel(xlabel)
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        axes[0].set_title(title)
    return save(fig, path)


def error_distributions(errors: Mapping[str, Mapping[str, np.ndarray]], path: str | Path,
                        title: str = "") -> Path:
    """Box plots of translation and chordal rotation errors per stream (log scale)."""
    names = list(errors)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, label in zip(axes, ("translation", "rotation"),
                              ("translation error (m)", "chordal rotation error")):
        data = [np.maximum(np.asarray(errors[n][key]), 1e-6) for n in names]
        bp = ax.boxplot(data, showfliers=True, whis=(5, 95), patch_artist=True)
        for i, patch in enumerate(bp["boxes"]):
            patch.set_facecolor(_color(names[i], i))
            patch.set_alpha(0.5)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    if title:
        fig.suptitle(title)
    return save(fig, path)


def bars(values: Mapping[str, Sequence[float]], labels: Sequence[str], path: str | Path,
         ylabel: str, title: str = "") -> Path:
    """Grouped bars: ``values[series][i]`` for ``labels[i]`` (for comparison tables)."""
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(labels)), 4))
    w = 0.8 / max(1, len(values))
    for i, (name, v) in enumerate(values.items()):
        ax.bar(np.arange(len(labels)) + i * w, v, w, label=name, color=_color(name, i))
    ax.set_xticks(np.arange(len(labels)) + 0.4 - w / 2, labels, rotation=30, ha="right")
    ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    if title:
        ax.set_title(title)
    return save(fig, path)


def sweep_axis(panels: Mapping[str, Mapping[str, Sequence[Sequence[float]]]],
               labels: Sequence[str], path: str | Path, xlabel: str, ylabel: str,
               title: str = "") -> Path:
    """A metric against the values of one sweep axis, one panel per input stream:
    ``panels[panel][estimate][i]`` holds the values of every cell with ``labels[i]``; the line
    is their mean, the band their min-max range (over the grid's other axes)."""
    n = len(panels)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    w = max(5.0, 0.8 * len(labels))
    fig, axes = plt.subplots(rows, cols, figsize=(w * cols, 3.6 * rows), squeeze=False)
    x = np.arange(len(labels))
    for ax, (panel, series) in zip(axes.ravel(), panels.items()):
        finite = []
        for i, (name, per_label) in enumerate(series.items()):
            stats = np.array([(np.mean(v), np.min(v), np.max(v)) if len(v) else (np.nan,) * 3
                              for v in per_label])
            finite += [v for v in stats.ravel() if np.isfinite(v)]
            c = _color(name, i)
            ax.plot(x, stats[:, 0], "o-", color=c, label=name)
            ax.fill_between(x, stats[:, 1], stats[:, 2], color=c, alpha=0.15)
        tilt = len(labels) > 4
        ax.set_xticks(x, labels, rotation=30 if tilt else 0, ha="right" if tilt else "center")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if finite and min(finite) > 0:
            ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        if panel:
            ax.set_title(panel, fontsize=9)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save(fig, path)


def recall_curves(errors: Mapping[str, Mapping[str, np.ndarray]], path: str | Path,
                  thresholds: Sequence[tuple[float, float]] = (), title: str = "") -> Path:
    """Relocalization recall over thresholds: per stream, the fraction of frames with a
    translation error at most x (left, m, log axis) and a rotation error at most x (right,
    degrees); ``thresholds`` (m, deg) pairs are marked on the left at their combined recall.
    ``errors[stream]`` has ``translation`` (m) and ``rotation_deg`` per frame."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (name, e) in enumerate(errors.items()):
        c = _color(name, i)
        for ax, key in ((a, "translation"), (b, "rotation_deg")):
            x = np.sort(np.asarray(e[key]))
            ax.step(x, np.arange(1, len(x) + 1) / max(1, len(x)), where="post", color=c,
                    label=name)
        for m, deg in thresholds:
            r = float(np.mean((e["translation"] <= m) & (e["rotation_deg"] <= deg)))
            a.plot([m], [r], "o", color=c, ms=4)
    a.set_xscale("log")
    b.set_xscale("log")
    a.set_xlabel("translation threshold (m); dots: recall at (m, deg) pairs")
    b.set_xlabel("rotation threshold (deg)")
    a.set_ylabel("fraction of frames")
    for ax in (a, b):
        ax.set_ylim(0, 1.02)
        ax.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return save(fig, path)


def nees_over_time(nees: Mapping[str, tuple[np.ndarray, np.ndarray]], path: str | Path,
                   bounds: tuple[float, float], dof: int = 6, title: str = "") -> Path:
    """NEES per frame of each stream (``nees[stream] = (frame indices, values)``, log axis),
    with the consistent value ``dof`` and the per-frame chi-square ``bounds``; each stream's
    label gives its ANEES and the 95% range of a consistent stream's with the same correlation
    (``anees_bounds_correlated`` of :func:`~hybridloc.evaluation.consistency.anees_summary`)."""
    fig, ax = plt.subplots(figsize=(11, 4))
    for i, (name, (k, e)) in enumerate(nees.items()):
        s = anees_summary(e)
        rng = (f"; consistent: {s['anees_bounds_correlated'][0]:.1f}-"
               f"{s['anees_bounds_correlated'][1]:.1f}") if s else ""
        ax.plot(k, e, lw=0.8, color=_color(name, i),
                label=f"{name} (ANEES {np.mean(e):.2f}{rng})")
    ax.axhline(dof, color="k", lw=1, label=f"{dof} (consistent)")
    for bnd in bounds:
        ax.axhline(bnd, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("NEES")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(title or "NEES per frame; dashed: the chi-square 95% bounds of one frame")
    return save(fig, path)
