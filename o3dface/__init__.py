"""o3dface: a textured 3D head from a few uncalibrated photographs.

    import o3dface
    result = o3dface.reconstruct("photos/", "photos/features.json", generic="dense")
"""
import importlib
import importlib.util
import sys
import types

__version__ = "0.1.0"

_PLOTTING = "open3d.visualization.draw_plotly"


def _defer_open3d_plotting() -> None:
    """Open3D's import loads its Plotly/Dash drawing helpers, 0.4 s of every process that
    reads a mesh, and o3dface never draws with them: until one of them is called, its
    module stands in as functions that load the real one on first use."""
    if "open3d" in sys.modules or importlib.util.find_spec("open3d") is None:
        return
    deferred = types.ModuleType(_PLOTTING)

    def real():
        if sys.modules.get(_PLOTTING) is deferred:
            del sys.modules[_PLOTTING]
        return importlib.import_module(_PLOTTING)

    def on_first_use(name: str):
        if name.startswith("__"):  # what the import system and tools look up on modules
            raise AttributeError(name)
        return lambda *args, **kwargs: getattr(real(), name)(*args, **kwargs)

    deferred.__getattr__ = on_first_use
    sys.modules[_PLOTTING] = deferred


_defer_open3d_plotting()


def __getattr__(name: str):
    """`o3dface.reconstruct` and `o3dface.write_outputs`, imported on first use."""
    if name in ("reconstruct", "write_outputs"):
        from . import pipeline
        return getattr(pipeline, name)
    raise AttributeError(f"module 'o3dface' has no attribute {name!r}")
