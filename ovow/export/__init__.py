"""Exporters ``Scene -> files``: MJCF, URDF, USD, and the collision hulls they share."""
