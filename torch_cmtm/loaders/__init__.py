"""Model loaders (URDF, SDF, MJCF)."""
from .mjcf import MujocoStateMap, load_mjcf
from .sdf import load_sdf
from .urdf import load_urdf
from .collision import load_collision_geometry

__all__ = ["load_urdf", "load_sdf", "load_mjcf", "MujocoStateMap", "load_collision_geometry"]
