"""A procedural malunited femoral shaft with a lateral defect: the built-in example case.

The phantom reproduces the clinical situation of the paper (section 1.1, Fig. 1; section 2.4):
a femur healed in a misaligned position, a defect cavity opening in the lateral direction, a
protruding bony ridge on the anterior-lateral rim that overhangs part of the opening (so a naive
scaffold, cavity envelope − bone, collides when slid in laterally), and a loose bone island in the
cavity. It is an F-rep: exact signed distances of capsules, spheres and tubes composed with
min/max and quadratic smooth min/max, all of which keep the field 1-Lipschitz, so it is a valid
level set (|f| never exceeds the distance to the surface) and can be sampled sparsely.

Conventions: world millimetres, negative inside. The shaft runs along +z from z = 0; the lateral
direction (the cavity opening) is +x, anterior is +y.

Layout (fixed; the seed only changes the callus bumps, the cavity's secondary lobes, the ridge's
edge and the island's shape):

* proximal cortical tube: axis = z axis, z ∈ [0, 80], outer radius 14, inner radius 8.5
  (cortex 5.5 mm, canal 17 mm);
* distal tube: same section, 90 mm long, angulated 7° (its far end tilted anteriorly and a little
  medially) and translated (2.5, -3, 0) mm at the fracture level z = 80 (the shaft is ~169 mm
  long overall);
* callus: a capsule of radius 17 mm whose segment joins the two axes at z = 66 and z ≈ 94
  (solid over z ≈ 49–111), smooth-unioned (fillet 8 mm) with the tubes and carrying 10 seeded
  bumps (smooth-unioned spheres; outer radius up to ~22 mm); it fills the canal near the
  fracture (endosteal callus), so each canal is a blind hole from its end of the shaft;
* defect cavity: union of capsules running along +x (3 fixed, 5 seeded) plus a round pocket,
  centred on z = 80: about 25–27 mm along z (z ≈ 67–93), 19–24 mm wide (y ≈ -11…+12) and
  reaching from the lateral surface (x ≈ 20) to a floor at x ≈ -3, so 6.4–7.9 cm³ of callus are
  missing (seeds 0–7); open towards +x by construction (every lobe extends to x = 40);
* overhanging ridge: the outer 3 mm of the original callus kept over the anterior part of the
  opening (y ≳ 3 ± 1, |z − 80| ≤ 8; "above" the opening in a transverse section drawn anterior
  up, like the paper's anterior-lateral ridge, Fig. A3E): a shelf at x ≈ 7–20 with open cavity
  behind it, so the part of a naive scaffold under it cannot be slid in along −x (Fig. 1D);
* loose island: a 4–5 mm bone fragment near (6, -3.5, 76), 3.6 mm or more from any other bone.

The default mesh (voxel 0.42 mm, :data:`DEFAULT_MESH_VOXEL`; a 116×120×417 lattice) has
374,656 triangles for seed 0 (372.5 k–374.7 k for seeds 0–3; the paper's input mesh had
375,012); most of :meth:`PhantomCase.mesh`'s time is sampling the field. It is closed, with 2
shells (bone and island).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..kernel.levelset import DEFAULT_BAND_VOXELS, LevelSet, index_box, validate_voxel
from ..mesh.core import Mesh

#: voxel (mm) of the default mesh: measured to give ~375,000 triangles (the paper's input mesh
#: had 375,012)
DEFAULT_MESH_VOXEL = 0.42
#: fine samples per block edge in the sparse sampler (blocks far from the surface are skipped)
_BLOCK = 4
#: fine points evaluated per call of the field (keeps temporaries small)
_CHUNK = 1 << 20


# ------------------------------------------------------------------------------------------
# signed distance primitives and smooth Booleans (broadcasting numpy arrays, mm)
# ------------------------------------------------------------------------------------------
def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Quadratic smooth minimum (fillet width ``k`` mm).

    Its gradient is a convex combination of the arguments' gradients, so it stays 1-Lipschitz.
    """
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - 0.25 * k * h * h


def smooth_max(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Quadratic smooth maximum (rounds the edge of an intersection by ``k`` mm)."""
    return -smooth_min(-a, -b, k)


def sd_sphere(x, y, z, c: np.ndarray, r: float) -> np.ndarray:
    return np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r


def sd_capsule(x, y, z, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """Exact distance to the segment [a, b] minus ``r``."""
    d = b - a
    px, py, pz = x - a[0], y - a[1], z - a[2]
    t = np.clip((px * d[0] + py * d[1] + pz * d[2]) / float(d @ d), 0.0, 1.0)
    return np.sqrt((px - t * d[0]) ** 2 + (py - t * d[1]) ** 2 + (pz - t * d[2]) ** 2) - r


def _sd_tube(x, y, z, r_in: float, r_out: float, length: float) -> np.ndarray:
    """Exact distance to the hollow cylinder r ∈ [r_in, r_out], z ∈ [0, length] (local frame).

    A solid of revolution: the 2-D distance to its rectangle in the (r, z) meridian plane.
    """
    r = np.sqrt(x * x + y * y)
    qr = np.abs(r - 0.5 * (r_in + r_out)) - 0.5 * (r_out - r_in)
    qz = np.abs(z - 0.5 * length) - 0.5 * length
    outside = np.sqrt(np.maximum(qr, 0.0) ** 2 + np.maximum(qz, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qr, qz), 0.0)


def _rotation_z_to(d: np.ndarray) -> np.ndarray:
    """Rotation matrix taking +z onto the unit vector ``d`` (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    s, c = float(np.linalg.norm(v)), float(z @ d)
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


# ------------------------------------------------------------------------------------------
# the seeded geometry
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FemurLayout:
    """The fixed (seed-independent) dimensions of the phantom, mm and degrees."""

    length: float = 170.0  # proximal end z = 0 to the distal end, along the shaft
    z_fracture: float = 80.0  # level of the healed fracture (and of the cavity centre)
    r_outer: float = 14.0  # periosteal radius of the diaphysis
    r_inner: float = 8.5  # endosteal radius (medullary canal)
    angulation_deg: float = 7.0  # distal segment tilt
    angulation_dir_deg: float = 120.0  # azimuth (from +x about +z) the distal end tilts towards
    translation: tuple[float, float, float] = (2.5, -3.0, 0.0)  # distal shift at the fracture
    callus_half_length: float = 14.0  # capsule segment half-length along each axis
    callus_radius: float = 17.0
    callus_fillet: float = 8.0
    n_bumps: int = 10
    cavity_depth_x: float = 6.0  # x where the main lobe's cylinder starts (floor 1 radius deeper)
    cavity_radius: float = 9.0
    ridge_thickness: float = 3.0  # kept outer layer of the callus
    ridge_edge_y: float = 3.0  # free edge of the ridge (mean), anterior side of the opening
    ridge_half_z: float = 8.0
    island_center: tuple[float, float, float] = (6.0, -3.5, 76.0)


@dataclass(frozen=True, eq=False)
class FemurGeometry:
    """Every number of one phantom (world mm); :meth:`field` evaluates it.

    Parameters
    ----------
    layout : the fixed dimensions.
    distal_rotation : (3, 3) rotation of the distal segment's local frame (+z = its axis).
    distal_origin : (3,) world point of the distal segment's local origin (its fracture end).
    callus_a, callus_b : (3,) end points of the callus capsule's segment.
    bump_centers, bump_radii : (n, 3) and (n,) seeded callus bumps.
    cavity_a, cavity_b, cavity_radii : (m, 3), (m, 3), (m,) capsules running along +x.
    pocket_center, pocket_radius : a round pocket around the island.
    ridge_amp, ridge_freq, ridge_phase : sinusoidal wobble of the ridge's free edge (mm, 1/mm).
    island_centers, island_radii : (j, 3), (j,) spheres of the loose fragment.
    """

    layout: FemurLayout
    distal_rotation: np.ndarray
    distal_origin: np.ndarray
    callus_a: np.ndarray
    callus_b: np.ndarray
    bump_centers: np.ndarray
    bump_radii: np.ndarray
    cavity_a: np.ndarray
    cavity_b: np.ndarray
    cavity_radii: np.ndarray
    pocket_center: np.ndarray
    pocket_radius: float
    ridge_amp: float
    ridge_freq: float
    ridge_phase: float
    island_centers: np.ndarray
    island_radii: np.ndarray

    @property
    def distal_length(self) -> float:
        return self.layout.length - self.layout.z_fracture

    def distal_axis_point(self, t: float) -> np.ndarray:
        """World point at local height ``t`` (mm) on the distal segment's axis."""
        return self.distal_origin + t * self.distal_rotation[:, 2]

    # field components -----------------------------------------------------------------
    def shaft(self, x, y, z) -> np.ndarray:
        """The two cortical tube segments (no callus)."""
        lay = self.layout
        prox = _sd_tube(x, y, z, lay.r_inner, lay.r_outer, lay.z_fracture)
        # distal: world → local frame (rigid, so distances are preserved)
        r, o = self.distal_rotation, self.distal_origin
        dx, dy, dz = x - o[0], y - o[1], z - o[2]
        lx = r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz
        ly = r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz
        lz = r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz
        dist = _sd_tube(lx, ly, lz, lay.r_inner, lay.r_outer, self.distal_length)
        return np.minimum(prox, dist)

    def bone_uncut(self, x, y, z) -> np.ndarray:
        """Shaft + callus before the defect is carved."""
        lay = self.layout
        f = smooth_min(
            self.shaft(x, y, z),
            sd_capsule(x, y, z, self.callus_a, self.callus_b, lay.callus_radius),
            lay.callus_fillet,
        )
        for c, r in zip(self.bump_centers, self.bump_radii, strict=True):
            f = smooth_min(f, sd_sphere(x, y, z, c, float(r)), 4.0)
        return f

    def cavity(self, x, y, z) -> np.ndarray:
        """The carved defect region (a solid; the bone is ``max(bone, -cavity)``)."""
        f = sd_sphere(x, y, z, self.pocket_center, self.pocket_radius)
        for a, b, r in zip(self.cavity_a, self.cavity_b, self.cavity_radii, strict=True):
            f = smooth_min(f, sd_capsule(x, y, z, a, b, float(r)), 2.5)
        return f

    def ridge(self, x, y, z, uncut: np.ndarray | None = None) -> np.ndarray:
        """The outer ``ridge_thickness`` mm of the original bone over the anterior opening."""
        lay = self.layout
        b = self.bone_uncut(x, y, z) if uncut is None else uncut
        shell = np.abs(b + 0.5 * lay.ridge_thickness) - 0.5 * lay.ridge_thickness
        # free edge y_e(z) = edge + amp·sin(freq·z + phase); divide by the Lipschitz constant
        zc = lay.z_fracture
        edge = lay.ridge_edge_y + self.ridge_amp * np.sin(self.ridge_freq * z + self.ridge_phase)
        lip = np.sqrt(1.0 + (self.ridge_amp * self.ridge_freq) ** 2)
        sel = smooth_max((edge - y) / lip, np.abs(z - zc) - lay.ridge_half_z, 1.5)
        return smooth_max(shell, sel, 1.0)

    def island(self, x, y, z) -> np.ndarray:
        f = sd_sphere(x, y, z, self.island_centers[0], float(self.island_radii[0]))
        for c, r in zip(self.island_centers[1:], self.island_radii[1:], strict=True):
            f = smooth_min(f, sd_sphere(x, y, z, c, float(r)), 1.0)
        return f

    def field(self, x, y, z) -> np.ndarray:
        """Signed distance approximation (mm, negative inside, 1-Lipschitz) of the defect bone."""
        uncut = self.bone_uncut(x, y, z)
        cut = np.maximum(uncut, -self.cavity(x, y, z))
        # plain min: a smooth union would swell the ridge where it coincides with the surface,
        # and would bridge the island to the cavity wall
        return np.minimum(np.minimum(cut, self.ridge(x, y, z, uncut)), self.island(x, y, z))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """A world box (mm) that contains the whole solid (smooth unions add at most k/4)."""
        lay = self.layout
        boxes = [
            (
                np.array([-lay.r_outer, -lay.r_outer, 0.0]),
                np.array([lay.r_outer, lay.r_outer, 0.0]),
            ),
        ]
        # a disc of radius R normal to the unit vector d spans R·sqrt(1 − d_i²) along axis i
        disc = lay.r_outer * np.sqrt(np.maximum(1.0 - self.distal_rotation[:, 2] ** 2, 0.0))
        for p in (self.distal_axis_point(0.0), self.distal_axis_point(self.distal_length)):
            boxes.append((p - disc, p + disc))
        for p in (self.callus_a, self.callus_b):
            boxes.append((p - lay.callus_radius, p + lay.callus_radius))
        for c, r in zip(self.bump_centers, self.bump_radii, strict=True):
            boxes.append((c - r, c + r))
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        grow = 0.25 * max(lay.callus_fillet, 4.0) + 0.5
        lo[:2] -= grow
        hi[:2] += grow
        lo[2] = 0.0
        return lo, hi


def _geometry(seed: int, layout: FemurLayout) -> FemurGeometry:
    """Draw the seeded details on top of the fixed layout."""
    rng = np.random.default_rng(seed)
    lay = layout
    zf = lay.z_fracture
    a, b = np.radians(lay.angulation_deg), np.radians(lay.angulation_dir_deg)
    axis = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)])
    rot = _rotation_z_to(axis)
    origin = np.array([0.0, 0.0, zf]) + np.asarray(lay.translation, dtype=np.float64)
    callus_a = np.array([0.0, 0.0, zf - lay.callus_half_length])
    callus_b = origin + lay.callus_half_length * axis

    # bumps sit on the callus surface, protruding 1.5–4 mm, anywhere around it
    n = lay.n_bumps
    radii = rng.uniform(3.5, 6.5, n)
    theta = rng.uniform(0.0, 2.0 * np.pi, n)
    s = rng.uniform(0.1, 0.9, n)
    protrude = rng.uniform(1.5, 4.0, n)
    on_axis = callus_a[None, :] + s[:, None] * (callus_b - callus_a)[None, :]
    dist = lay.callus_radius - radii + protrude
    bumps = on_axis + dist[:, None] * np.stack([np.cos(theta), np.sin(theta), 0 * theta], axis=1)

    # cavity: capsules along +x so the carved region is open along +x by construction
    x_out = 40.0  # well outside the bone
    starts = [
        (lay.cavity_depth_x, 0.0, zf, lay.cavity_radius),
        (lay.cavity_depth_x + 2.0, 0.0, zf + 6.0, 6.5),
        (lay.cavity_depth_x + 2.0, 0.0, zf - 6.0, 6.5),
    ]
    for _ in range(5):
        starts.append(
            (
                rng.uniform(2.0, 12.0),
                rng.uniform(-8.0, 8.0),
                zf + rng.uniform(-9.0, 9.0),
                rng.uniform(3.0, 6.0),
            )
        )
    st = np.array(starts)
    cav_a = st[:, :3]
    cav_b = cav_a.copy()
    cav_b[:, 0] = x_out

    # island: a main sphere and two satellites (4–5.5 mm overall), in a pocket of the floor
    ic = np.asarray(lay.island_center, dtype=np.float64) + rng.uniform(-0.4, 0.4, 3)
    dirs = rng.normal(size=(2, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    isl_c = np.vstack([ic, ic + rng.uniform(0.9, 1.3, (2, 1)) * dirs])
    isl_r = np.concatenate([[2.0], rng.uniform(1.0, 1.4, 2)])

    return FemurGeometry(
        layout=lay,
        distal_rotation=rot,
        distal_origin=origin,
        callus_a=callus_a,
        callus_b=callus_b,
        bump_centers=bumps,
        bump_radii=radii,
        cavity_a=cav_a,
        cavity_b=cav_b,
        cavity_radii=st[:, 3].copy(),
        pocket_center=np.asarray(lay.island_center, dtype=np.float64),
        pocket_radius=6.5,
        ridge_amp=float(rng.uniform(0.4, 1.0)),
        ridge_freq=float(rng.uniform(0.2, 0.35)),
        ridge_phase=float(rng.uniform(0.0, 2.0 * np.pi)),
        island_centers=isl_c,
        island_radii=isl_r,
    )


# ------------------------------------------------------------------------------------------
# sampling
# ------------------------------------------------------------------------------------------
def sample_sparse(
    fn, offset: np.ndarray, shape: tuple[int, int, int], voxel: float, band: float
) -> LevelSet:
    """Sample a 1-Lipschitz field onto a lattice box, evaluating it only near its surface.

    The field is first evaluated at the centre of every block of ``_BLOCK``³ samples; a block
    whose centre value exceeds ``band`` plus the block's half-diagonal in magnitude is entirely
    beyond the band (Lipschitz ≤ 1), so it is filled with ±band without evaluating it. The result
    equals :func:`bonescaffold.kernel.fields.sample_function` on such fields.

    Parameters
    ----------
    fn : ``fn(x, y, z)`` on equal-shape 1-D arrays (mm) → signed distance (mm, negative inside).
    offset, shape, voxel, band : the lattice box, as in :class:`LevelSet`.
    """
    offset = np.asarray(offset, dtype=np.int64)
    nb = [-(-s // _BLOCK) for s in shape]
    # block centres in world mm
    cen = [(offset[a] + _BLOCK * np.arange(nb[a]) + 0.5 * (_BLOCK - 1)) * voxel for a in range(3)]
    cx, cy, cz = np.meshgrid(*cen, indexing="ij")
    fc = _eval_chunked(fn, cx.ravel(), cy.ravel(), cz.ravel()).reshape(nb)
    reach = band + 0.5 * np.sqrt(3.0) * (_BLOCK - 1) * voxel
    active = np.abs(fc) < reach

    padded = np.empty([n * _BLOCK for n in nb], dtype=np.float32)
    fill = np.where(fc < 0, -band, band).astype(np.float32)
    tiles = padded.reshape(nb[0], _BLOCK, nb[1], _BLOCK, nb[2], _BLOCK)
    tiles[...] = fill[:, None, :, None, :, None]

    blocks = np.argwhere(active)
    if len(blocks):
        d = np.arange(_BLOCK)
        local = np.stack(np.meshgrid(d, d, d, indexing="ij"), axis=-1).reshape(-1, 3)
        per_chunk = max(1, _CHUNK // len(local))
        for i0 in range(0, len(blocks), per_chunk):
            ijk = (blocks[i0 : i0 + per_chunk, None, :] * _BLOCK + local[None]).reshape(-1, 3)
            w = (ijk + offset).astype(np.float64) * voxel
            v = _eval_chunked(fn, w[:, 0], w[:, 1], w[:, 2])
            padded[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = np.clip(v, -band, band)
    values = padded[: shape[0], : shape[1], : shape[2]]
    return LevelSet(values, offset, voxel, band)


def _eval_chunked(fn, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    out = np.empty(len(x), dtype=np.float64)
    for i0 in range(0, len(x), _CHUNK):
        s = slice(i0, i0 + _CHUNK)
        out[s] = fn(x[s], y[s], z[s])
    return out


def _levelset_to_mesh(ls: LevelSet) -> Mesh:
    # imported lazily: the mesher is a heavy module the field code does not need
    from ..kernel.volume_to_mesh import levelset_to_mesh

    return levelset_to_mesh(ls)


# ------------------------------------------------------------------------------------------
# the case
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PhantomCase:
    """A malunited femoral shaft with a lateral defect, plus workflow metadata (world mm).

    Parameters
    ----------
    seed : the seed the details were drawn from.
    roi_p0, roi_p1, roi_radius : ROI cylinder (axis end points, radius) enclosing the defect;
        its axis is the proximal shaft axis (+z).
    cavity_center : a point deep in the cavity (outside bone).
    lateral : unit vector out of the cavity opening (+x); the naive insertion is along −lateral.
    guide_curve : (k, 3) polyline a surgeon might draw ~2–4 mm outside the opening, for the
        guided fill.
    flange_lines : (2, 2, 3) two segments ~1 mm above the bone, proximal and distal of the cavity.
    island_center : centre of the loose bone fragment.
    ridge_box : (lo, hi) world box of the part of the ridge that overhangs the cavity.
    geometry : every number of the F-rep (see :class:`FemurGeometry`).
    """

    seed: int
    roi_p0: np.ndarray
    roi_p1: np.ndarray
    roi_radius: float
    cavity_center: np.ndarray
    lateral: np.ndarray
    guide_curve: np.ndarray
    flange_lines: np.ndarray
    island_center: np.ndarray
    ridge_box: tuple[np.ndarray, np.ndarray]
    geometry: FemurGeometry = field(repr=False)

    def field(self, x, y, z) -> np.ndarray:
        """Signed distance approximation at world points (broadcast arrays, mm; negative inside).

        1-Lipschitz everywhere (a lower bound on the true distance), exact away from the smooth
        unions and the cavity's edges.
        """
        x, y, z = (np.asarray(v, dtype=np.float64) for v in (x, y, z))
        return self.geometry.field(x, y, z)

    def levelset(self, voxel: float, band: float | None = None, roi_only: bool = False) -> LevelSet:
        """Sample the phantom onto the world lattice of spacing ``voxel`` mm.

        Parameters
        ----------
        voxel : lattice spacing, mm.
        band : narrow-band half-width, mm (default 3 voxels).
        roi_only : sample only the ROI cylinder's box and intersect with the cylinder
            (paper Eq. A1: ROI = bone ∩ cylinder), a closed solid.
        """
        voxel = validate_voxel(voxel)
        band = DEFAULT_BAND_VOXELS * voxel if band is None else float(band)
        lo, hi = self.geometry.bounds()
        fn = self.geometry.field
        if roi_only:
            r = self.roi_radius
            clo = np.minimum(self.roi_p0, self.roi_p1) - r
            chi = np.maximum(self.roi_p0, self.roi_p1) + r
            lo, hi = np.maximum(lo, clo), np.minimum(hi, chi)
            p0, p1 = self.roi_p0, self.roi_p1

            def fn(x, y, z):
                return np.maximum(self.geometry.field(x, y, z), _sd_cylinder(x, y, z, p0, p1, r))

        offset, shape = index_box(lo, hi, voxel, pad_mm=band + voxel)
        return sample_sparse(fn, offset, shape, voxel, band)

    def mesh(self, voxel: float | None = None) -> Mesh:
        """Closed triangle mesh of the whole phantom (mm).

        The default voxel (:data:`DEFAULT_MESH_VOXEL`) gives about 375 k triangles, the size of
        the paper's clinical input mesh.
        """
        h = DEFAULT_MESH_VOXEL if voxel is None else voxel
        m = _levelset_to_mesh(self.levelset(h))
        return Mesh(m.vertices, m.faces, name=f"malunited_femur_seed{self.seed}")


def _sd_cylinder(x, y, z, p0: np.ndarray, p1: np.ndarray, r: float) -> np.ndarray:
    """Exact distance to the capped cylinder of axis [p0, p1] and radius ``r``."""
    u = p1 - p0
    length = float(np.linalg.norm(u))
    u = u / length
    m = 0.5 * (p0 + p1)
    dx, dy, dz = x - m[0], y - m[1], z - m[2]
    t = dx * u[0] + dy * u[1] + dz * u[2]
    radial = np.sqrt(np.maximum(dx * dx + dy * dy + dz * dz - t * t, 0.0))
    qa, qr = np.abs(t) - 0.5 * length, radial - r
    outside = np.sqrt(np.maximum(qa, 0.0) ** 2 + np.maximum(qr, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qa, qr), 0.0)


# ------------------------------------------------------------------------------------------
# metadata helpers
# ------------------------------------------------------------------------------------------
def _push_out(
    fn, p: np.ndarray, d: np.ndarray, clearance: float, reach: float = 60.0
) -> np.ndarray:
    """Move each point of ``p`` (n, 3) along ``d`` just past the last place where ``fn`` is
    below ``clearance`` mm, so the point lies outside everything the ray would meet."""
    p = np.asarray(p, dtype=np.float64)
    t = np.arange(0.0, reach, 0.05)
    q = p[:, None, :] + t[None, :, None] * d[None, None, :]
    f = fn(q[..., 0], q[..., 1], q[..., 2])
    near = f < clearance
    last = np.where(near.any(axis=1), near.shape[1] - 1 - np.argmax(near[:, ::-1], axis=1), -1)
    return p + t[np.minimum(last + 1, len(t) - 1)][:, None] * d[None, :]


def _ridge_box(geom: FemurGeometry, voxel: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """World box of the ridge samples that lie in the carved cavity (the overhanging shelf)."""
    lay = geom.layout
    zc = lay.z_fracture
    ax = [
        np.arange(0.0, 25.0, voxel),
        np.arange(-2.0, 20.0, voxel),
        np.arange(zc - lay.ridge_half_z - 3, zc + lay.ridge_half_z + 3, voxel),
    ]
    x, y, z = np.meshgrid(*ax, indexing="ij")
    x, y, z = x.ravel(), y.ravel(), z.ravel()
    uncut = geom.bone_uncut(x, y, z)
    shelf = (geom.ridge(x, y, z, uncut) < 0) & (geom.cavity(x, y, z) < 0)
    pts = np.stack([x[shelf], y[shelf], z[shelf]], axis=1)
    return pts.min(axis=0), pts.max(axis=0)


def malunited_femur(seed: int = 0, layout: FemurLayout | None = None) -> PhantomCase:
    """The procedural malunited femoral shaft phantom (see the module docstring).

    Parameters
    ----------
    seed : seeds ``numpy.random.default_rng``; changes callus bumps, cavity lobes, ridge edge and
        island shape, not the layout.
    layout : fixed dimensions (default :class:`FemurLayout`).
    """
    lay = FemurLayout() if layout is None else layout
    geom = _geometry(int(seed), lay)
    zc = lay.z_fracture
    lateral = np.array([1.0, 0.0, 0.0])

    # guide curve: an arc over the posterior half of the opening, 2 mm + a 2 mm bulge out
    s = np.linspace(0.0, 1.0, 9)
    base = np.stack([np.full_like(s, 5.0), np.full_like(s, -5.0), zc - 11.0 + 22.0 * s], axis=1)
    # measured from the original (uncut) surface, so the curve spans the opening from outside
    guide = _push_out(geom.bone_uncut, base, lateral, 2.0)
    guide[:, 0] += 2.0 * np.sin(np.pi * s)

    # flange lines: along the lateral surface proximal and distal of the cavity, 1 mm above it
    ends = np.array(
        [
            [[10.0, 0.0, zc + 17.0], [10.0, 0.0, zc + 38.0]],
            [[10.0, -1.0, zc - 17.0], [10.0, -2.0, zc - 38.0]],
        ]
    )
    flanges = _push_out(geom.field, ends.reshape(-1, 3), lateral, 1.0).reshape(2, 2, 3)

    return PhantomCase(
        seed=int(seed),
        roi_p0=np.array([0.0, 0.0, zc - 32.0]),
        roi_p1=np.array([0.0, 0.0, zc + 32.0]),
        roi_radius=27.0,
        cavity_center=np.array([5.0, 0.0, zc]),
        lateral=lateral,
        guide_curve=guide,
        flange_lines=flanges,
        island_center=geom.island_centers[0].copy(),
        ridge_box=_ridge_box(geom),
        geometry=geom,
    )


__all__ = [
    "DEFAULT_MESH_VOXEL",
    "FemurGeometry",
    "FemurLayout",
    "PhantomCase",
    "malunited_femur",
    "sample_sparse",
]
