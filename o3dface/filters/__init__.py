"""Mesh filters that deform the generic head onto the 3D face points (Section 3 of the paper).

Each filter is a pure function `f(mesh, ..., *, params) -> (new mesh, report)`: it never
mutates its input, and its report includes the mesh quality before and after.
"""
from .quality import QualityReport, measure

__all__ = ["QualityReport", "measure"]
