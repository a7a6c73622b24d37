"""Model loaders (URDF, MJCF)."""
from .mjcf import MujocoStateMap, load_mjcf
from .urdf import load_urdf
from .collision import load_collision_geometry

__all__ = ["load_urdf", "load_mjcf", "MujocoStateMap", "load_collision_geometry"]
