"""Evaluation: the paper's metrics and evo's ATE/RPE, the figures, and the Markdown report.
"""
