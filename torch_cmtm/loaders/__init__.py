"""Model loaders (URDF, MJCF)."""
from .mjcf import MujocoStateMap, load_mjcf
from .urdf import load_urdf

__all__ = ["load_urdf", "load_mjcf", "MujocoStateMap"]
