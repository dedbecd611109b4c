"""Array engines of the particle filter: numpy (reference), numba (fused kernels) and torch (any
device).
"""
