"""I/O: trajectory formats and association, image datasets and camera models, atomic file writing.
Imports only hybridloc.lie and errors.
"""
