"""What more than one format module needs: block size, index limit, wording, fan
triangulation and the checks before any writer opens a file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ..core import Mesh

CHUNK = 1 << 19  # faces (or vertices) formatted per block when writing: bounds memory

PathLike = str | Path
MAX_INDEX = 2**62  # larger face indices cannot be stored as int64 safely: reject them early


def counted(n: int, singular: str, plural: str) -> str:
    """Say "1 face uses" or "3 faces use": the messages are read by people."""
    return f"{n} {singular if n == 1 else plural}"


def fan(lengths: np.ndarray, flat: np.ndarray, path: Path) -> np.ndarray:
    """Fan-triangulate polygons given as (lengths, concatenated indices), keeping order.

    Polygon ``(a, b, c, d)`` becomes ``(a, b, c), (a, c, d)``: same orientation as stored.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    flat = np.asarray(flat, dtype=np.int64)
    if len(lengths) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    short = int((lengths < 3).sum())
    if short:
        raise InputError(f"{counted(short, 'face has', 'faces have')} fewer than 3 vertices", path)
    if np.all(lengths == 3):
        return flat.reshape(-1, 3)
    n_tri = lengths - 2
    start = np.cumsum(lengths) - lengths
    poly = np.repeat(np.arange(len(lengths)), n_tri)
    j = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    s = start[poly]
    return np.stack([flat[s], flat[s + j + 1], flat[s + j + 2]], axis=1)


def check_writable(mesh: Mesh) -> None:
    """A mesh with NaN or dangling indices is a bug upstream, not something to print."""
    if not np.isfinite(mesh.vertices).all():
        raise ValueError("cannot write a mesh with NaN or infinite coordinates")
    f = mesh.faces
    if len(f) and (f.min() < 0 or f.max() >= mesh.n_vertices):
        raise ValueError("cannot write a mesh whose faces index missing vertices")
