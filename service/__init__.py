"""Whole-body grasp synthesis service (CWGrasp) — import name ``service``."""

__version__ = "0.1.0"
