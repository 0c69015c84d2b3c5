"""o3dface: a textured 3D head from a few uncalibrated photographs."""
__version__ = "0.1.0"
