"""The SE(3) particle filter frontend: filter, configuration and presets, weights, motion models
and sources, likelihoods, resampling, and the array engines.
"""
