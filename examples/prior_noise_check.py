"""How well the measurement priors' error model is measured without ground truth: per 7-Scenes
stream, the correlation length tau and the error covariance's size that
``estimate_measurement_noise`` measures against the oracle chain, next to the same statistics
of the ground-truth errors (what the model should have found). Their product is how far the
graph's stated covariance falls short (docs/RESULTS.md section 8). The last two columns take
each sequence's mean out of the ground-truth errors (what a fit to the measurements cannot
see): the correlation length of what is left, and the share of the errors' variance that the
sequences' means carry (what ``prior_shared`` states), in the chart at each frame (body axes)
and, for the translation alone, in the world frame (an offset of the map shows there even
where the camera turns, which averages it out in body axes; TUM, docs/RESULTS.md section 8).

    python examples/prior_noise_check.py --scenes chess fire heads office
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hybridloc.app.config import MotionConfig
from hybridloc.app.sources import make_motion, seven_scenes_stream
from hybridloc.backends.measurement_noise import (
    estimate_measurement_noise,
    integrated_autocorrelation,
    robust_covariance,
    segment_mean_share,
)
from hybridloc.lie.geometry import local_coordinates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path,
                    default=Path("../shared/data/7scenes_relocalizer_estimates"))
    ap.add_argument("--scenes", nargs="+", default=["chess", "fire", "heads", "office"])
    ap.add_argument("--methods", nargs="+", default=["as", "dsac_rgb", "hloc", "r2d2_rgb"])
    ap.add_argument("--sigma", type=float, default=0.03,
                    help="the filter's measurement std (m and rad), the model's unit")
    a = ap.parse_args()
    print(f"{'stream':<18}{'tau measured':>13}{'tau truth':>10}{'truth/meas':>11}"
          f"{'var truth/meas':>15}{'shortfall':>10}{'tau demeaned':>13}{'mean share':>11}"
          f"{'world t share':>14}")
    for scene in a.scenes:
        for m in a.methods:
            s = seven_scenes_stream(a.data, scene, m)
            oracle = make_motion(MotionConfig("oracle"), s)
            base = np.tile(np.eye(6) * a.sigma ** 2, (len(s), 1, 1))
            est = estimate_measurement_noise(s.frames, s.valid, base,
                                             [oracle.motion(k) for k in range(len(s))])
            measured = a.sigma ** 2 * est.priors.calibration
            v = s.valid
            x = local_coordinates(s.groundtruth.R[v], s.groundtruth.t[v], s.frames.R[v],
                                  s.frames.t[v])
            C, ok = robust_covariance(x)
            u = np.linalg.solve(np.linalg.cholesky(C), x.T).T
            tau, _ = integrated_autocorrelation(u, s.frames.segments[v], ok)
            var = np.trace(C) / np.trace(measured)
            t_ratio = tau / est.priors.inflation
            tau_d, share = segment_mean_share(x, s.frames.segments[v])
            _, world = segment_mean_share(s.frames.t[v] - s.groundtruth.t[v],
                                          s.frames.segments[v])
            print(f"{scene}_{m:<{17 - len(scene)}}{est.priors.inflation:>13.0f}{tau:>10.0f}"
                  f"{t_ratio:>11.2f}{var:>15.2f}{t_ratio * var:>10.2f}{tau_d:>13.0f}"
                  f"{share:>11.2f}{world:>14.2f}")


if __name__ == "__main__":
    main()
