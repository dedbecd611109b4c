"""Image retrieval: the database of training descriptors with their known poses, the nearest
neighbour of a query descriptor (L2, brute force in numpy: a few thousand 128-D descriptors take
well under a millisecond, no index needed), and up to k diverse candidates."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import rotation_angle


def similar_poses(Ra, ta, Rb, tb, max_dist: float = 0.4, max_deg: float = 20.0) -> np.ndarray:
    """True where two camera-to-world poses are within ``max_dist`` m and ``max_deg`` degrees
    (the similarity of the contrastive pairs and of recall@1)."""
    d = np.linalg.norm(np.asarray(ta) - np.asarray(tb), axis=-1)
    ang = np.degrees(rotation_angle(np.swapaxes(Ra, -1, -2) @ Rb))
    return (d < max_dist) & (ang < max_deg)


@dataclass
class Database:
    """Descriptors ``(N, D)`` of the training frames and their poses (camera-to-world)."""

    descriptors: np.ndarray
    poses: Trajectory

    def __post_init__(self) -> None:
        if len(self.descriptors) == 0:
            raise InputError("the retrieval database is empty (no training frames)")
        if len(self.descriptors) != len(self.poses):
            raise InputError(f"{len(self.descriptors)} descriptors for {len(self.poses)} poses")

    def distances(self, q: np.ndarray) -> np.ndarray:
        """L2 distances (M, N) of query descriptors ``q`` (M, D) to the database."""
        q = np.atleast_2d(q)
        d2 = (q * q).sum(1)[:, None] + (self.descriptors ** 2).sum(1)[None] - \
            2 * q @ self.descriptors.T
        return np.sqrt(np.maximum(d2, 0))

    def nearest(self, q: np.ndarray) -> np.ndarray:
        """Index of the nearest database frame of each query descriptor (M,)."""
        return np.argmin(self.distances(q), axis=1)

    def candidates(self, q: np.ndarray, k: int = 5, min_deg: float = 40.0,
                   min_dist: float = 1.6, exclude: np.ndarray | None = None) -> list[int]:
        """Up to ``k`` database frames in order of descriptor distance, each differing from every
        one kept before by at least ``min_deg`` degrees or ``min_dist`` m (diverse places);
        ``exclude``: a mask of database frames never to return (held-out frames)."""
        order = np.argsort(self.distances(q)[0])
        # frames still allowed: not excluded, and not similar to any kept so far (one
        # vectorized test per kept frame, not one per frame passed over)
        free = np.ones(len(order), dtype=bool) if exclude is None else ~np.asarray(exclude)
        kept: list[int] = []
        P = self.poses
        while len(kept) < k:
            left = order[free[order]]
            if not len(left):
                break
            i = int(left[0])
            kept.append(i)
            free &= ~similar_poses(P.R, P.t, P.R[i], P.t[i], min_dist, min_deg)
            free[i] = False
        return kept
