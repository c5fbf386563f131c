"""A small deterministic software renderer for the report: orthographic z-buffer, Lambert
shading. Millions of triangles in a second or two, no display, identical pixels every run."""

from __future__ import annotations

import io

import numpy as np
from numba import njit

from ..mesh.core import Mesh


@njit(cache=True, nogil=True)
def _raster(px, py, pz, faces, shade, colour_id, width, height, depth, image, palette):
    """Rasterise projected triangles (pixel coords px, py; depth pz, larger = nearer)."""
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, x1, y1, x2, y2 = px[a], py[a], px[b], py[b], px[c], py[c]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        xmin = max(int(np.floor(min(x0, x1, x2))), 0)
        xmax = min(int(np.ceil(max(x0, x1, x2))), width - 1)
        ymin = max(int(np.floor(min(y0, y1, y2))), 0)
        ymax = min(int(np.ceil(max(y0, y1, y2))), height - 1)
        inv = 1.0 / area
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                cx, cy = x + 0.5, y + 0.5
                w0 = ((x1 - cx) * (y2 - cy) - (x2 - cx) * (y1 - cy)) * inv
                w1 = ((x2 - cx) * (y0 - cy) - (x0 - cx) * (y2 - cy)) * inv
                w2 = 1.0 - w0 - w1
                if w0 < 0 or w1 < 0 or w2 < 0:
                    continue
                z = w0 * pz[a] + w1 * pz[b] + w2 * pz[c]
                if z > depth[y, x]:
                    depth[y, x] = z
                    s = shade[f]
                    k = colour_id[f]
                    for ch in range(3):
                        image[y, x, ch] = palette[k, ch] * s


def _view_basis(view: np.ndarray, up: np.ndarray):
    v = np.asarray(view, dtype=np.float64)
    v /= np.linalg.norm(v)
    u = np.asarray(up, dtype=np.float64)
    u = u - (u @ v) * v
    if np.linalg.norm(u) < 1e-9:
        u = np.array([1.0, 0.0, 0.0]) - v[0] * v
    u /= np.linalg.norm(u)
    return np.cross(u, v), u, v  # right, up, toward the viewer is -v


def render(
    meshes: list[tuple[Mesh, tuple[float, float, float]]],
    view=(1.0, -1.0, -0.6),
    up=(0.0, 0.0, 1.0),
    size: int = 640,
    background=(1.0, 1.0, 1.0),
) -> np.ndarray:
    """RGB float image (size × size × 3) of the meshes, each in its colour (0..1 RGB).

    ``view`` is the direction the camera looks along (world); orthographic projection.
    """
    right, upv, v = _view_basis(np.asarray(view), np.asarray(up))
    allv = np.vstack([m.vertices for m, _ in meshes if m.n_faces])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    centre = 0.5 * (lo + hi)
    proj = (allv - centre) @ np.stack([right, upv]).T
    half = 1.05 * np.abs(proj).max()
    scale = 0.5 * size / half
    image = np.empty((size, size, 3))
    image[:] = background
    depth = np.full((size, size), -np.inf)
    palette = np.array([c for _, c in meshes], dtype=np.float64)
    light = -v + 0.6 * upv + 0.3 * right
    light /= np.linalg.norm(light)
    for k, (m, _) in enumerate(meshes):
        if m.n_faces == 0:
            continue
        q = m.vertices - centre
        px = q @ right * scale + 0.5 * size
        py = 0.5 * size - q @ upv * scale
        pz = -(q @ v)
        shade = 0.25 + 0.75 * np.abs(m.face_normals @ light)
        cid = np.full(m.n_faces, k, dtype=np.int64)
        _raster(px, py, pz, m.faces, shade, cid, size, size, depth, image, palette)
    return image


def png_bytes(image: np.ndarray) -> bytes:
    """Deterministic PNG encoding (no timestamps)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()
