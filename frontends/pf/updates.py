"""A filter update as an equivalent pose measurement: what the measurement added to the
prediction, for a smoother whose motion factors already carry the prediction (``priors =
"update"``)."""
from __future__ import annotations

import numpy as np

from hybridloc.defaults import CHI2_6DOF_999

#: Information gain, relative to the prediction's information in the same direction, below
#: which a direction of an update counts as not measured (particle covariances carry a
#: sampling error of about sqrt(2 / n_eff), a few percent): the equivalent measurement then
#: holds 1e-6 of the prediction's information there and no offset.
MIN_UPDATE_GAIN = 0.05
#: An equivalent measurement further than this (squared Mahalanobis distance, 6 dof: the 0.999
#: quantile) from the posterior is the sampling noise of a weak update, not a measurement.
UPDATE_GATE = CHI2_6DOF_999


def update_information(P: np.ndarray, C: np.ndarray, m: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """The equivalent measurement of a filter update, in the chart at the posterior mean.

    ``P``: posterior covariance, ``C``: covariance of the prediction and ``m`` its mean, all in
    the chart at the posterior mean (which is 0 there). In the prediction's whitened
    coordinates (``C = L L^T``) the update's information is ``G = L^T P^-1 L - I``; directions
    with a gain below :data:`MIN_UPDATE_GAIN` are dropped. Back in the chart: information
    ``Lambda = P^-1 - C^-1`` and offset ``d = -Lambda^-1 C^-1 m``, so that fusing the
    prediction ``N(m, C)`` with ``N(d, Lambda^-1)`` gives back ``N(0, P)``. Returns ``(d,
    Lambda^-1)``, or None when the covariances are not positive definite or the offset lies
    outside :data:`UPDATE_GATE` (the caller then takes the posterior itself)."""
    try:
        L = np.linalg.cholesky(0.5 * (C + C.T))
        Li = np.linalg.inv(L)
        G = np.linalg.inv(Li @ P @ Li.T) - np.eye(6)
    except np.linalg.LinAlgError:
        return None
    ev, V = np.linalg.eigh(0.5 * (G + G.T))
    if not np.isfinite(ev).all():
        return None
    seen = ev > MIN_UPDATE_GAIN
    ev = np.where(seen, ev, 1e-6)
    dw = -V @ np.where(seen, (V.T @ (Li @ m)) / ev, 0.0)
    if float(dw @ (V @ ((V.T @ dw) * ev))) > UPDATE_GATE:
        return None
    S = L @ ((V / ev) @ V.T) @ L.T
    return L @ dw, 0.5 * (S + S.T)
