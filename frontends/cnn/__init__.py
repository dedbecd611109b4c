"""The CNN frontend: Siamese descriptor, training, retrieval, geometric locator, fusion, and the
measurement source.
"""
