"""Kept for the modules that still import ``grid_topology`` from here; it lives in helpers.py."""

from helpers import grid_topology

__all__ = ["grid_topology"]
