"""The project's exception types.

Every error that bad input can cause is an `InputError`: its message names the file
(or argument) and says what is wrong, so the command line can print it on one line.
"""
from __future__ import annotations

from pathlib import Path


class O3dfaceError(Exception):
    """Base of every error the toolkit raises on purpose."""


class InputError(O3dfaceError, ValueError):
    """Input that cannot be used: `source` names the file or argument, `problem` says why."""

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}" if self.source else problem)


class ImageError(InputError):
    """A missing, unreadable or mis-sized image."""


class SchemaError(InputError):
    """A JSON file that breaks its data contract (DESIGN.md)."""


class MeshError(InputError):
    """A mesh that is empty, corrupt, or not a manifold where one is required."""


class DegenerateInputError(InputError):
    """Input that is well-formed but cannot determine the answer (too few views,
    too little rotation, collinear points): refusing beats a wrong result."""


class UnplacedViewError(DegenerateInputError):
    """A view the projective reconstruction cannot place among the others (too few of its
    sightings reconstructed from them): `view` its index among the observations' views."""

    def __init__(self, view: int, problem: str):
        self.view = view
        super().__init__(f"view {view}", problem)


class OutputError(O3dfaceError):
    """An output path that would overwrite an input or cannot be written."""
