"""A paper-scale clinical case on a real femur: a healed malunion with two pronounced defects.

The paper's clinical case (section 2.4, Appendix 2) is a femur that healed in a misaligned
position after a multi-fragmentary fracture, leaving two pronounced defects; it was designed
with two surgical approaches and two flanges into two scaffold bodies. This module builds such
a case, reproducibly from a seed, out of the real left proximal femur packaged with
bonescaffold (ShapeWorks test data, see ``cases/data/README.md``):

1. **The real bone.** The packaged mesh (30,000 triangles; head, neck, trochanters and ~35 mm
   of shaft below the lesser trochanter) is rasterised to a signed distance field with a band
   of :data:`SOURCE_BAND_MM` (:func:`source_band`; :func:`source_levelset`). Its shaft axis is
   the least-squares line through the area centroids of the mesh's sections over the 30 mm
   above its cut end (:func:`shaft_frame`).
2. **The shaft continued.** Below ``extension_from`` mm above the cut end the shaft is
   continued for ``extension`` mm as the prism of that section (the field is resampled at the
   point's projection onto the section, capped at the far end), so that the distal fragment is
   long enough to be angulated and plated.
3. **Fracture and malunion.** The bone is cut by the plane normal to the shaft axis
   ``fracture_above_end`` mm above the mesh's cut end; the distal fragment is turned by
   ``angulation_deg`` (its far end towards azimuth ``angulation_dir_deg``) about the axis
   point at the fracture and shifted by ``translation`` (shaft frame: ``e1``, ``e2``, axial),
   i.e. its field is resampled at the rotated points.
4. **Callus.** A fusiform swelling (two round cones, radius ``callus_end_radius`` at its ends
   and ``callus_radius`` at the fracture) joining the two fragments' axes, smooth-unioned
   (fillet ``callus_fillet``), with ``n_bumps`` seeded bumps (fillet :data:`BUMP_FILLET_MM`).
5. **Two defects**, each a trough of seeded radial capsules along the shaft, every lobe
   reaching from its floor to well outside the bone, so that each opens outwards by
   construction: defect A on the lateral side, from the fracture proximally; defect B on the
   anterior side, distal to the fracture. They face ~105° apart, so each needs its own
   approach.

World coordinates are those of the source mesh: +x lateral, −y anterior (the femoral neck's
anteversion points there), +z proximal; the bone lies ~700 mm below the origin. The shaft
frame's ``e2 = axis × e1`` is posterior, so azimuth 0° is lateral and 270° anterior, as the
ROI frame of a recipe whose ROI axis is the shaft axis measures approach angles. Level sets
are negative inside, mm. Every field here is a 1-Lipschitz bound of the distance (exact
within the narrow band up to the resampling), so it is sampled near its surface only.

Measured (seed 0, the default layout): the mesh (voxel 0.5 mm) has 416,942 triangles; the
defects remove 18.0 and 24.1 cm³ of the healed bone; its design
(:func:`bonescaffold.workflow.demo.femur_recipe`) at 0.2 mm gives bodies of 15.0 (A) and
19.1 cm³ (B), printable, one shell each, inserted without overlap.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..kernel.levelset import DEFAULT_BAND_VOXELS, LevelSet, index_box, validate_voxel
from ..mesh.core import Mesh
from .phantom import sample_sparse, sd_capsule, sd_sphere, smooth_min

#: the packaged femur (see ``cases/data/README.md``)
FEMUR_FILE = "femur_shapeworks_m03_L_proximal.ply"
#: voxel (mm) of the case's default mesh
DEFAULT_MESH_VOXEL = 0.5
#: cutting planes of the cavity fill: one every ~2 mm over the ROI
N_LAYERS = 40
#: fillet (mm) of the callus bumps
BUMP_FILLET_MM = 5.0
#: band (mm) of the rasterised source bone: wider than the fillets' reach (a fillet of width
#: k reads the bone's distance up to k outside it; where it reads the clamped value instead the
#: surface moves by at most k/4·(1 − band/k)², 0.06 mm for the callus). At voxels above 0.5
#: mm the band is six voxels instead, so that the sparse sampler can tell far samples by their
#: value (its reach is 5.6 voxels); the shape then differs by less than that 0.06 mm.
SOURCE_BAND_MM = 3.0


def source_band(voxel: float) -> float:
    """The source bone's band (mm) at ``voxel``: :data:`SOURCE_BAND_MM`, or six voxels."""
    return max(SOURCE_BAND_MM, 6.0 * voxel)


# ------------------------------------------------------------------------------------------
# the fixed layout
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MalunionLayout:
    """The seed-independent dimensions of the case, mm and degrees (shaft frame: ``e1``
    lateral, ``e2 = axis × e1`` posterior, axial towards proximal; azimuths from ``e1``
    towards ``e2``)."""

    fracture_above_end: float = 4.0
    extension: float = 80.0
    extension_from: float = 9.0
    angulation_deg: float = 8.0
    angulation_dir_deg: float = 200.0
    translation: tuple[float, float, float] = (3.0, -3.0, -2.0)
    callus_distal: float = 30.0  # the callus's end below the fracture, along the distal axis
    callus_proximal: float = 26.0  # and above it, along the proximal axis
    callus_radius: float = 22.0  # at the fracture; 15 mm at its ends (a fusiform swelling)
    callus_end_radius: float = 15.0
    callus_fillet: float = 4.0
    n_bumps: int = 12
    # defects: azimuth (deg from e1 about the axis), axial centre (mm from the fracture),
    # length along the axis, half-width (lobe radius), floor (mm from the axis)
    defect_a: tuple[float, float, float, float, float] = (10.0, 5.0, 32.0, 12.5, 3.0)
    defect_b: tuple[float, float, float, float, float] = (265.0, -30.0, 48.0, 12.0, 3.0)
    roi_radius: float = 30.0
    roi_margin: float = 5.0  # ROI caps beyond the defects' ends


# ------------------------------------------------------------------------------------------
# the source bone
# ------------------------------------------------------------------------------------------
def femur_path() -> Path:
    """Path of the packaged ShapeWorks left proximal femur (ASCII PLY, mm; MIT)."""
    return Path(str(resources.files("bonescaffold.cases") / "data" / FEMUR_FILE))


def load_femur() -> Mesh:
    """The packaged femur mesh (world coordinates as in the source)."""
    from ..mesh.io import read_mesh

    return read_mesh(femur_path())


@functools.lru_cache(maxsize=4)
def source_levelset(voxel: float) -> LevelSet:
    """The packaged femur rasterised: the source bone every case's field is built on.

    Parameters
    ----------
    voxel : float
        Lattice spacing (mm) of the level set.

    Returns
    -------
    LevelSet
        Signed distance (mm, negative inside) to the surface of :func:`load_femur`'s mesh, in
        its world coordinates, with a narrow band of ``source_band(voxel)`` mm: the ``src``
        of the :class:`MalunionGeometry` methods. The results for the four voxels used last
        are cached and shared (do not modify them); ``source_levelset.cache_clear()`` drops
        them.
    """
    from ..kernel.mesh_to_volume import mesh_to_levelset

    return mesh_to_levelset(load_femur(), voxel, source_band(voxel))


@dataclass(frozen=True)
class ShaftFrame:
    """The shaft's frame: ``origin`` on the axis at the mesh's cut end, unit ``axis``
    (towards proximal), ``e1`` (world +x normal to the axis: lateral), ``e2 = axis × e1``."""

    origin: np.ndarray
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray

    def point(self, u: float, v: float, s: float) -> np.ndarray:
        """World point at (lateral, e2, axial) shaft coordinates (mm)."""
        return self.origin + u * self.e1 + v * self.e2 + s * self.axis

    def radial(self, azimuth_deg: float) -> np.ndarray:
        t = np.radians(azimuth_deg)
        return np.cos(t) * self.e1 + np.sin(t) * self.e2


def shaft_frame(mesh: Mesh, length: float = 30.0, step: float = 2.0) -> ShaftFrame:
    """The shaft axis: a least-squares line through the centroids of the bone's sections
    normal to z over the ``length`` mm above its lowest point (the shaft's cut end).

    The sections are the mesh's own cross-section polygons' area centroids (exact for the
    mesh), sampled every ``step`` mm, leaving out 2 mm at the cut end.
    """
    z0 = float(mesh.vertices[:, 2].min())
    levels = np.arange(z0 + 2.0, z0 + length, step)
    cen = np.array([_section_centroid(mesh, z) for z in levels])
    mean = cen.mean(axis=0)
    _, _, vt = np.linalg.svd(cen - mean)
    axis = vt[0] if vt[0][2] > 0 else -vt[0]
    # origin: the axis point level with the cut end
    origin = mean + (z0 - mean[2]) / axis[2] * axis
    ref = np.array([1.0, 0.0, 0.0])
    e1 = ref - (ref @ axis) * axis
    e1 /= np.linalg.norm(e1)
    return ShaftFrame(origin, axis, e1, np.cross(axis, e1))


def _section_centroid(mesh: Mesh, z: float) -> np.ndarray:
    """Area centroid (x, y, z) of the mesh's section by the plane of height ``z``.

    Each face crossing the plane contributes its segment; the segments of a closed mesh form
    closed polygons whose signed areas (Green's theorem) give the centroid.
    """
    tri = mesh.triangles
    h = tri[:, :, 2] - z
    sgn = h > 0
    cross = sgn.any(axis=1) & ~sgn.all(axis=1)
    tri, h, sgn = tri[cross], h[cross], sgn[cross]
    pts = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        m = sgn[:, a] != sgn[:, b]
        t = np.where(m, h[:, a] / np.where(m, h[:, a] - h[:, b], 1.0), 0.0)
        p = tri[:, a] + t[:, None] * (tri[:, b] - tri[:, a])
        pts.append(np.where(m[:, None], p, np.nan))
    pts = np.stack(pts, axis=1)  # (n, 3 edges, 3); a mixed face crosses exactly two edges
    first_two = np.argsort(np.isnan(pts[:, :, 0]), axis=1, kind="stable")[:, :2]
    seg = np.take_along_axis(pts[:, :, :2], first_two[:, :, None], axis=1)
    # orientation: the segment direction must leave the inside (above/below pattern) on the
    # left; use the face normal's horizontal part to orient each segment
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, :2]
    d = seg[:, 1] - seg[:, 0]
    # outward normal of a CCW polygon edge d is (d_y, -d_x)
    flip = (d[:, 1] * n[:, 0] - d[:, 0] * n[:, 1]) < 0
    seg[flip] = seg[flip][:, ::-1]
    x0, y0, x1, y1 = seg[:, 0, 0], seg[:, 0, 1], seg[:, 1, 0], seg[:, 1, 1]
    c = x0 * y1 - x1 * y0
    area = 0.5 * c.sum()
    if not abs(area) > 0:
        raise ParameterError(f"the femur has no section at z = {z:.1f} mm")
    cx = ((x0 + x1) * c).sum() / (6.0 * area)
    cy = ((y0 + y1) * c).sum() / (6.0 * area)
    return np.array([cx, cy, z])


def _sd_round_cone(x, y, z, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    """Exact distance to the round cone (the hull of the balls of radius ``ra`` at ``a`` and
    ``rb`` at ``b``), after Quilez's closed form."""
    ba = b - a
    l2 = float(ba @ ba)
    rr = ra - rb
    a2 = l2 - rr * rr
    px, py, pz = x - a[0], y - a[1], z - a[2]
    yy = px * ba[0] + py * ba[1] + pz * ba[2]
    zz = yy - l2
    qx, qy, qz = px * l2 - ba[0] * yy, py * l2 - ba[1] * yy, pz * l2 - ba[2] * yy
    x2 = qx * qx + qy * qy + qz * qz
    y2 = yy * yy * l2
    z2 = zz * zz * l2
    k = np.sign(rr) * rr * rr * x2
    side = np.sqrt(np.maximum(x2 * a2 / l2, 0.0)) + yy * rr
    out = np.where(np.sign(zz) * a2 * z2 > k, np.sqrt(x2 + z2) / l2 - rb, side / l2 - ra)
    return np.where(
        (np.sign(zz) * a2 * z2 <= k) & (np.sign(yy) * a2 * y2 < k), np.sqrt(x2 + y2) / l2 - ra, out
    )


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation matrix about the unit ``axis`` by ``deg`` degrees (right-handed, Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    t = np.radians(deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * (kx @ kx)


# ------------------------------------------------------------------------------------------
# the seeded geometry
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MalunionGeometry:
    """Every number of one case (world mm); :meth:`field` evaluates it on a source bone.

    Parameters
    ----------
    layout : the fixed dimensions.
    frame : the shaft frame of the source mesh.
    s_end : axial coordinate of the source mesh's lowest point (its cut end).
    pivot : (3,) the axis point at the fracture level (the rotation centre).
    rotation : (3, 3) the distal fragment's rotation (world), about ``pivot``.
    shift : (3,) its translation (world mm), after the rotation.
    callus_a, callus_b : (3,) ends of the callus capsule's segment.
    bump_centers, bump_radii : seeded callus bumps.
    lobes_a, lobes_b : (n, 2, 3) segments of each defect's radial lobes (floor → outside).
    lobe_radii_a, lobe_radii_b : (n,) their radii.
    """

    layout: MalunionLayout
    frame: ShaftFrame
    s_end: float
    pivot: np.ndarray
    rotation: np.ndarray
    shift: np.ndarray
    callus_a: np.ndarray
    callus_b: np.ndarray
    bump_centers: np.ndarray
    bump_radii: np.ndarray
    lobes_a: np.ndarray
    lobe_radii_a: np.ndarray
    lobes_b: np.ndarray
    lobe_radii_b: np.ndarray

    @property
    def distal_axis(self) -> np.ndarray:
        """Unit direction of the distal fragment's axis (towards proximal)."""
        return self.rotation @ self.frame.axis

    # field components -----------------------------------------------------------------
    def _axial(self, x, y, z) -> np.ndarray:
        o, a = self.frame.origin, self.frame.axis
        return (x - o[0]) * a[0] + (y - o[1]) * a[1] + (z - o[2]) * a[2]

    def extended(self, src: LevelSet, x, y, z) -> np.ndarray:
        """The real bone with its shaft continued distally (prism of a section, capped)."""
        lay = self.layout
        a = self.frame.axis
        s = self._axial(x, y, z)
        s_from = self.s_end + lay.extension_from
        below = np.minimum(s - s_from, 0.0)  # <= 0: how far below the prism's start
        px, py, pz = x - below * a[0], y - below * a[1], z - below * a[2]
        pts = np.stack(np.broadcast_arrays(px, py, pz), axis=-1)
        f = src.sample(pts.reshape(-1, 3)).reshape(pts.shape[:-1])
        cap = (self.s_end - lay.extension) - s  # > 0 below the prism's end
        return np.maximum(f, cap)

    def fragments(self, src: LevelSet, x, y, z) -> np.ndarray:
        """The proximal fragment (as it is) ∪ the distal one (turned and shifted), both cut
        by the fracture plane."""
        a = self.frame.axis
        p = self.pivot
        prox = np.maximum(self.extended(src, x, y, z), -self._plane(x, y, z, p, a))
        # distal: world point → the source point it came from, q = Rᵀ(x − p − t) + p
        r, t = self.rotation, self.shift
        dx, dy, dz = x - p[0] - t[0], y - p[1] - t[1], z - p[2] - t[2]
        qx = r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz + p[0]
        qy = r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz + p[1]
        qz = r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz + p[2]
        dist = np.maximum(self.extended(src, qx, qy, qz), self._plane(qx, qy, qz, p, a))
        return np.minimum(prox, dist)

    @staticmethod
    def _plane(x, y, z, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        return (x - p[0]) * n[0] + (y - p[1]) * n[1] + (z - p[2]) * n[2]

    def bone_uncut(self, src: LevelSet, x, y, z) -> np.ndarray:
        """The healed bone (fragments + callus) before the defects are carved."""
        lay = self.layout
        mid = self.pivot + 0.5 * self.shift
        r0, r1 = lay.callus_end_radius, lay.callus_radius
        callus = np.minimum(
            _sd_round_cone(x, y, z, self.callus_a, mid, r0, r1),
            _sd_round_cone(x, y, z, mid, self.callus_b, r1, r0),
        )
        f = smooth_min(self.fragments(src, x, y, z), callus, lay.callus_fillet)
        for c, r in zip(self.bump_centers, self.bump_radii, strict=True):
            f = smooth_min(f, sd_sphere(x, y, z, c, float(r)), BUMP_FILLET_MM)
        return f

    def defect(self, which: str, x, y, z) -> np.ndarray:
        """The region carved out by defect ``which`` ('a' or 'b'), a solid."""
        lobes = self.lobes_a if which == "a" else self.lobes_b
        radii = self.lobe_radii_a if which == "a" else self.lobe_radii_b
        f = None
        for (p0, p1), r in zip(lobes, radii, strict=True):
            g = sd_capsule(x, y, z, p0, p1, float(r))
            f = g if f is None else smooth_min(f, g, 2.5)
        return f

    def field(self, src: LevelSet, x, y, z) -> np.ndarray:
        """Signed distance bound (mm, negative inside, 1-Lipschitz) of the case's bone."""
        f = self.bone_uncut(src, x, y, z)
        return np.maximum(f, -np.minimum(self.defect("a", x, y, z), self.defect("b", x, y, z)))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """A world box (mm) holding the whole bone (source box ∪ the moved distal fragment
        ∪ callus and bumps)."""
        lay = self.layout
        src_lo, src_hi = _mesh_bounds()
        fr = self.frame
        r_shaft = 25.0  # more than the shaft's radius
        ends = [fr.point(0, 0, self.s_end - lay.extension), fr.point(0, 0, self.s_end)]
        moved = [self.rotation @ (e - self.pivot) + self.pivot + self.shift for e in ends]
        pts = [src_lo, src_hi, *(m - r_shaft for m in moved), *(m + r_shaft for m in moved)]
        for c in (self.callus_a, self.callus_b, self.pivot + self.shift):
            pts += [c - lay.callus_radius, c + lay.callus_radius]
        for c, r in zip(self.bump_centers, self.bump_radii, strict=True):
            pts += [c - r, c + r]
        pts = np.array(pts)
        return pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0


@functools.lru_cache(maxsize=1)
def _mesh_bounds() -> tuple[np.ndarray, np.ndarray]:
    m = load_femur()
    return m.vertices.min(axis=0), m.vertices.max(axis=0)


@functools.lru_cache(maxsize=1)
def _frame_and_end() -> tuple[ShaftFrame, float]:
    m = load_femur()
    fr = shaft_frame(m)
    s = (m.vertices - fr.origin) @ fr.axis
    return fr, float(s.min())


def _lobes(
    fr: ShaftFrame,
    pivot_s: float,
    spec: tuple[float, float, float, float, float],
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Radial capsules along the axis: a trough of length ``spec[2]`` on azimuth ``spec[0]``.

    Main lobes every ~5 mm along the trough, each from its floor (``spec[4]`` ± 2 mm from the
    axis) to 45 mm out along its own azimuth (``spec[0]`` ± 12°), radius ``spec[3]`` × 0.8–1.0,
    tapering towards the trough's ends; then 4–6 narrower, shallower satellite lobes (radius
    3.5–6 mm, floor 4–9 mm further out, 15–35° to either side) that scallop its rim. Every lobe
    reaches far outside the bone, so the defect opens outwards.
    """
    az, centre, length, half_w, floor = spec
    n = max(3, int(round(length / 5.0)) + 1)
    s = pivot_s + centre + np.linspace(-0.5, 0.5, n) * (length - 2.0 * half_w * 0.6)
    segs, radii = [], []

    def lobe(s_i: float, az_i: float, floor_i: float, r_i: float) -> None:
        u = fr.radial(az_i)
        base = fr.point(0.0, 0.0, s_i)
        segs.append(np.stack([base + floor_i * u, base + 45.0 * u]))
        radii.append(r_i)

    for i, si in enumerate(s):
        taper = 1.0 - 0.35 * abs(2.0 * i / (n - 1) - 1.0) ** 2
        lobe(
            si + rng.uniform(-1.5, 1.5),
            az + rng.uniform(-12.0, 12.0),
            floor + rng.uniform(-2.0, 2.0),
            half_w * taper * rng.uniform(0.8, 1.0),
        )
    for _ in range(int(rng.integers(4, 7))):
        side = 1.0 if rng.random() < 0.5 else -1.0
        lobe(
            pivot_s + centre + rng.uniform(-0.4, 0.4) * length,
            az + side * rng.uniform(15.0, 35.0),
            floor + rng.uniform(4.0, 9.0),
            rng.uniform(3.5, 6.0),
        )
    return np.array(segs), np.array(radii)


def _geometry(seed: int, lay: MalunionLayout) -> MalunionGeometry:
    rng = np.random.default_rng(seed)
    fr, s_end = _frame_and_end()
    s_f = s_end + lay.fracture_above_end
    pivot = fr.point(0.0, 0.0, s_f)
    b = np.radians(lay.angulation_dir_deg)
    # the distal end swings towards azimuth b: rotate about the axis normal to it and to the
    # shaft axis, so that −axis (the distal direction) turns towards (cos b e1 + sin b e2)
    toward = np.cos(b) * fr.e1 + np.sin(b) * fr.e2
    rot_axis = np.cross(-fr.axis, toward)
    rot = _rotation(rot_axis, lay.angulation_deg)
    tu, tv, ts = lay.translation
    shift = tu * fr.e1 + tv * fr.e2 + ts * fr.axis
    d_axis = rot @ fr.axis
    callus_a = pivot + shift - lay.callus_distal * d_axis
    callus_b = pivot + lay.callus_proximal * fr.axis

    n = lay.n_bumps
    radii = rng.uniform(3.5, 6.5, n)
    theta = rng.uniform(0.0, 360.0, n)
    t = rng.uniform(0.1, 0.9, n)
    protrude = rng.uniform(1.5, 4.0, n)
    on_axis = callus_a[None, :] + t[:, None] * (callus_b - callus_a)[None, :]
    # on the callus's surface (its radius along the axis), protruding 1.5–4 mm
    r_here = lay.callus_end_radius + (lay.callus_radius - lay.callus_end_radius) * (
        1.0 - np.abs(2.0 * t - 1.0)
    )
    dist = r_here - radii + protrude
    bumps = np.array([c + d * fr.radial(th) for c, d, th in zip(on_axis, dist, theta, strict=True)])
    lobes_a, ra = _lobes(fr, s_f, lay.defect_a, rng)
    lobes_b, rb = _lobes(fr, s_f, lay.defect_b, rng)
    return MalunionGeometry(
        layout=lay, frame=fr, s_end=s_end, pivot=pivot, rotation=rot, shift=shift,
        callus_a=callus_a, callus_b=callus_b, bump_centers=bumps, bump_radii=radii,
        lobes_a=lobes_a, lobe_radii_a=ra, lobes_b=lobes_b, lobe_radii_b=rb,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------
# the case
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MalunionCase:
    """The malunited real femur with two defects, plus the workflow metadata (world mm).

    Parameters
    ----------
    seed : the seed the details were drawn from (callus bumps, defect lobes).
    roi_p0, roi_p1, roi_radius : ROI cylinder over both defects; its axis is the proximal
        fragment's shaft axis (from distal to proximal).
    defect_centers : (2, 3) a point deep in defect A and in defect B (outside bone).
    openings : (2, 3) unit radial directions out of each defect (the surgeon's sides).
    approaches : ((angle_deg, elevation_deg), ...) per body, in the ROI frame (the scaffold of
        body A travels along −openings[0], of body B along −openings[1]).
    flange_lines : (2, 2, 3) a line per body, from over its defect's rim onto the bone beyond,
        ~1 mm above the original surface.
    geometry : every number of the construction (see :class:`MalunionGeometry`).
    """

    seed: int
    roi_p0: np.ndarray
    roi_p1: np.ndarray
    roi_radius: float
    defect_centers: np.ndarray
    openings: np.ndarray
    approaches: tuple[tuple[float, float], tuple[float, float]]
    flange_lines: np.ndarray
    geometry: MalunionGeometry = field(repr=False)

    def field(self, x, y, z, voxel: float = DEFAULT_MESH_VOXEL) -> np.ndarray:
        """The case's signed distance bound at world points (mm, negative inside), with the
        real bone rasterised at ``voxel``."""
        x, y, z = (np.asarray(v, dtype=np.float64) for v in (x, y, z))
        return self.geometry.field(source_levelset(validate_voxel(voxel)), x, y, z)

    def levelset(self, voxel: float, band: float | None = None) -> LevelSet:
        """The case's bone sampled on the world lattice of spacing ``voxel`` (mm).

        ``band``: narrow-band half-width (mm), at most the real bone's (:func:`source_band`);
        default three voxels.
        """
        voxel = validate_voxel(voxel)
        band = DEFAULT_BAND_VOXELS * voxel if band is None else float(band)
        limit = source_band(voxel)
        if not 0.0 < band <= limit:
            raise ParameterError(
                f"key band: give 0 < band <= {limit:g} mm at voxel {voxel:g} mm (the real "
                f"bone's band), got {band:g}"
            )
        src = source_levelset(voxel)
        lo, hi = self.geometry.bounds()
        offset, shape = index_box(lo, hi, voxel, pad_mm=band + voxel)
        return sample_sparse(
            lambda x, y, z: self.geometry.field(src, x, y, z), offset, shape, voxel, band
        )

    def mesh(self, voxel: float | None = None) -> Mesh:
        """Closed triangle mesh of the case's bone (mm), default voxel
        :data:`DEFAULT_MESH_VOXEL`."""
        from ..kernel.volume_to_mesh import levelset_to_mesh

        h = DEFAULT_MESH_VOXEL if voxel is None else voxel
        m = levelset_to_mesh(self.levelset(h))
        return Mesh(m.vertices, m.faces, name=f"femur_malunion_seed{self.seed}")

    def removed_volumes(self, voxel: float = 0.5) -> dict[str, float]:
        """Bone volume (mm³) each defect carves out of the healed bone, counted on the lattice
        of spacing ``voxel`` (samples inside the healed bone and inside the defect)."""
        voxel = validate_voxel(voxel)
        src = source_levelset(voxel)
        g = self.geometry
        out = {}
        for name in ("a", "b"):
            lobes = g.lobes_a if name == "a" else g.lobes_b
            radii = g.lobe_radii_a if name == "a" else g.lobe_radii_b
            pts = lobes.reshape(-1, 3)
            r = float(radii.max()) + 3.0
            offset, shape = index_box(pts.min(axis=0) - r, pts.max(axis=0) + r, voxel)
            ax = [(offset[i] + np.arange(shape[i])) * voxel for i in range(3)]
            x, y, z = (a.ravel() for a in np.meshgrid(*ax, indexing="ij"))
            cut = g.defect(name, x, y, z) < 0
            inside = g.bone_uncut(src, x[cut], y[cut], z[cut]) < 0
            out[name] = float(inside.sum()) * voxel**3
        return out


def _push_out(fn, p: np.ndarray, d: np.ndarray, clearance: float, reach: float = 60.0):
    """Move each point of ``p`` (n, 3) along the unit ``d`` (n, 3) just past the last place
    where ``fn`` is below ``clearance`` mm."""
    t = np.arange(0.0, reach, 0.1)
    q = p[:, None, :] + t[None, :, None] * d[:, None, :]
    f = fn(q[..., 0], q[..., 1], q[..., 2])
    near = f < clearance
    last = np.where(near.any(axis=1), near.shape[1] - 1 - np.argmax(near[:, ::-1], axis=1), -1)
    return p + t[np.minimum(last + 1, len(t) - 1)][:, None] * d


def femur_malunion(seed: int = 0, layout: MalunionLayout | None = None) -> MalunionCase:
    """The malunited real femur with two defects (see the module docstring).

    Parameters
    ----------
    seed : seeds ``numpy.random.default_rng``: callus bumps and the defects' lobes.
    layout : fixed dimensions (default :class:`MalunionLayout`).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ParameterError(f"key seed: the case's seed must be an integer >= 0, got {seed!r}")
    lay = MalunionLayout() if layout is None else layout
    g = _geometry(int(seed), lay)
    fr = g.frame
    s_f = g.s_end + lay.fracture_above_end
    ends = []
    for _, c, length, _, _ in (lay.defect_a, lay.defect_b):
        ends += [s_f + c - 0.5 * length, s_f + c + 0.5 * length]
    s0, s1 = min(ends) - lay.roi_margin, max(ends) + lay.roi_margin
    openings = np.array([fr.radial(lay.defect_a[0]), fr.radial(lay.defect_b[0])])
    centers = np.array(
        [
            fr.point(0, 0, s_f + lay.defect_a[1]) + (lay.defect_a[4] + 6.0) * openings[0],
            fr.point(0, 0, s_f + lay.defect_b[1]) + (lay.defect_b[4] + 6.0) * openings[1],
        ]
    )
    # flange lines: along the shaft on each defect's side, from 6 mm inside the defect's end
    # onto the bone beyond it (body A distally, body B proximally), 1 mm over the healed bone
    src = source_levelset(DEFAULT_MESH_VOXEL)

    def uncut(x, y, z):
        return g.bone_uncut(src, x, y, z)

    starts = []
    for _, centre, length, _, _ in (lay.defect_a, lay.defect_b):
        away = 1.0 if centre > 0 else -1.0  # the flange runs away from the fracture
        end = s_f + centre + away * 0.5 * length
        starts += [fr.point(0, 0, end - away * 6.0), fr.point(0, 0, end + away * 16.0)]
    starts = np.array(starts)
    dirs = np.repeat(openings, 2, axis=0)
    lines = _push_out(uncut, starts, dirs, 1.0).reshape(2, 2, 3)
    return MalunionCase(
        seed=int(seed),
        roi_p0=fr.point(0, 0, s0),
        roi_p1=fr.point(0, 0, s1),
        roi_radius=lay.roi_radius,
        defect_centers=centers,
        openings=openings,
        approaches=((lay.defect_a[0], 0.0), (lay.defect_b[0], 0.0)),
        flange_lines=lines,
        geometry=g,
    )
