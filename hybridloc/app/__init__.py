"""The application layer: run configuration, the streaming Localizer, the offline pipeline and the
experiment that writes an output folder.
"""
