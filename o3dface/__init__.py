"""o3dface: a textured 3D head from a few uncalibrated photographs.

    import o3dface
    result = o3dface.reconstruct("photos/", "photos/features.json", generic="dense")
"""
__version__ = "0.1.0"


def __getattr__(name: str):
    """`o3dface.reconstruct` and `o3dface.write_outputs`, imported on first use."""
    if name in ("reconstruct", "write_outputs"):
        from . import pipeline
        return getattr(pipeline, name)
    raise AttributeError(f"module 'o3dface' has no attribute {name!r}")
