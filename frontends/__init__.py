"""Filter frontends of hybridloc (installed as ``hybridloc.frontends``)."""
