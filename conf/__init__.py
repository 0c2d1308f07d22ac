"""Hydra configs shipped inside the package (pkg://colonmapper.conf)."""
