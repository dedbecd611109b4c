"""Visual odometry frontends (relative motion from images): room for RGB-D and monocular odometry.
"""
