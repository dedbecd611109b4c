"""Lie-group math: SE(3)/SO(3) maps, chart conversions, means on SE(3), and the numpy/torch array
shim. Imports nothing else of hybridloc but errors.
"""
