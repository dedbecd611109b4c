"""Graph backends of hybridloc (installed as ``hybridloc.backends``)."""
