"""Named constants used across hybridloc: one home for each gate, threshold and default.

Each is a standard value, not one tuned on the shared data (see tests/test_defaults.py, which
checks the statistical ones against scipy).
"""
from __future__ import annotations

#: The 0.999 quantile of chi-square with 6 degrees of freedom: the Mahalanobis^2 gate of a 6-D
#: pose residual (recovery, the fusion's outlier test, the optimal proposal's fallback, the
#: update prior's gate).
CHI2_6DOF_999 = 22.46
#: The quantile whose chi-square (6 dof) value gates measurement priors (``prior_gate``).
PRIOR_GATE_QUANTILE = 0.999
#: The 0.95 quantile of chi-square with 6 degrees of freedom (agreement of two pose estimates).
CHI2_6DOF_95 = 12.59
#: Huber's threshold in standard deviations: 95% efficiency under Gaussian noise.
HUBER_THRESHOLD = 1.345
#: Default velocity change of the zero-acceleration factors: rad/s and m/s per sqrt(s) (a hand
#: held or head mounted camera; ``--cv-acc measured`` estimates them from the stream instead).
CV_ACC_ROT = 0.3
CV_ACC_TRANS = 0.15
#: Below this log value ``exp`` gives at most float64's smallest subnormal (about e^-744.4):
#: no usable weight; the filter treats a likelihood whose largest value lies below as underflow.
FLOAT64_LOG_UNDERFLOW = -745.0
#: The RGB-D odometry's cheaper dense search, iterations per pyramid level (finest first), run
#: before OpenCV's (7, 7, 7, 10), which then run only where its pose does not confirm the KLT
#: pose: the cheapest counts keeping the odometry's targets on rendered rooms 0-2 (chosen there,
#: reported on the other rooms, the demo's fast loops and TUM: docs/PERFORMANCE.md).
VO_DENSE_FIRST = (2, 3, 5, 10)
#: The CNN locator's refinements (``LocatorConfig.refine``, ``[input] cnn_refine``), the
#: default first: its graph of the pose and the triangulated points on the pose's Schur
#: complement, the same graph in gtsam's optimizer, OpenCV's LM for the pose alone.
CNN_REFINE = ("schur", "gtsam", "opencv")
