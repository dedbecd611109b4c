"""Simulation: the rendered photo-textured rooms (TUM RGB-D folders) and generated pose streams
with CNN-like errors.
"""
