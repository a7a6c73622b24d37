"""Model loaders (URDF, MJCF)."""
from .urdf import load_urdf

__all__ = ["load_urdf"]
