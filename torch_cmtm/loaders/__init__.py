"""Model loaders (URDF, SDF, MJCF)."""
from .mjcf import MujocoStateMap, load_mjcf
from .sdf import load_sdf
from .urdf import load_urdf

__all__ = ["load_urdf", "load_sdf", "load_mjcf", "MujocoStateMap"]
