"""Segmentation volume → level set, without exporting a mesh (the paper's stated future work).

Reads a label map or a CT image (NIfTI, NRRD, or a DICOM series folder) with its voxel-to-world
affine, selects the inside voxels (by label or by an HU threshold) and samples

    g(x) = s · (0.5 − trilinear(mask)(A⁻¹ x))      (mm-ish, negative inside)

at the world-lattice points ``x = n · h`` of the level-set box, where ``A`` is the 4x4 affine
(voxel index (i, j, k, 1) → world mm) and ``s`` the smallest image spacing. The zero level of
``g`` is the 0.5 iso-surface of the trilinearly interpolated mask, i.e. the surface marching
cubes would extract from the image at level 0.5, in the image's world frame. Any orientation,
obliquity (even gantry-tilt shear) and anisotropic spacing is honoured because the mapping goes
through the full inverse affine. :func:`bonescaffold.kernel.filter.rebuild` then turns ``g`` into
an exact signed distance.

Frames
------
World coordinates are millimetres in one of two patient frames:

* RAS: +x = patient Right, +y = Anterior, +z = Superior (NIfTI, nibabel, FreeSurfer);
* LPS: +x = patient Left, +y = Posterior, +z = Superior (DICOM, ITK, Slicer's files).

The two differ by flipping x and y. ``frame="native"`` keeps the file's own frame (NIfTI → RAS,
DICOM → LPS, NRRD → its ``space`` field); ``"RAS"``/``"LPS"`` converts. A mesh exported from the
same image in the same frame lands on the same world points as the level set returned here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numba import njit, prange

from ..errors import InputError, ParameterError, ResourceError
from ..kernel.levelset import (
    DEFAULT_BAND_VOXELS,
    DTYPE,
    LevelSet,
    check_grid_memory,
    index_box,
    validate_voxel,
)

#: RAS ↔ LPS: flip x and y (its own inverse)
_FLIP_XY = np.diag([-1.0, -1.0, 1.0, 1.0])
#: image voxels kept around the mask's bounding box (trilinear support + a safety voxel)
_CROP_MARGIN = 2
#: Gaussian kernels are truncated at this many sigmas
_GAUSS_TRUNCATE = 4.0
#: at most this many distinct values are listed in a "no voxel has label" message
_MAX_LISTED_VALUES = 20

_SUPPORTED = ".nii, .nii.gz, .nrrd, .nhdr, or a folder holding one DICOM series"
_FRAMES = ("RAS", "LPS")

# NRRD 'space' names → (frame, diagonal flip into that frame)
_NRRD_SPACES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "right-anterior-superior": ("RAS", (1.0, 1.0, 1.0)),
    "ras": ("RAS", (1.0, 1.0, 1.0)),
    "left-posterior-superior": ("LPS", (1.0, 1.0, 1.0)),
    "lps": ("LPS", (1.0, 1.0, 1.0)),
    # LAS is RAS with x mirrored: express it in RAS
    "left-anterior-superior": ("RAS", (-1.0, 1.0, 1.0)),
    "las": ("RAS", (-1.0, 1.0, 1.0)),
}


# ------------------------------------------------------------------------------------------------
# the image
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LabelImage:
    """A 3-D image with its voxel-to-world mapping.

    Parameters
    ----------
    data : (ni, nj, nk) array, labels (integers) or intensities (CT in HU).
    affine : (4, 4) float64, voxel index ``(i, j, k, 1)`` → world mm; the centre of voxel
        ``(i, j, k)`` sits at ``affine @ (i, j, k, 1)``.
    frame : ``"RAS"`` or ``"LPS"``, the patient frame the affine maps into; ``"unknown"`` for
        an NRRD whose ``space`` has no anatomical meaning (``scanner-xyz``, ``3D-right-handed``).
    path : the file or DICOM folder it was read from.
    intensities : True when ``data`` holds intensities (a DICOM series: HU), which need an
        explicit ``labels=`` or ``threshold=``; NIfTI/NRRD images are judged by their values.
    """

    data: np.ndarray
    affine: np.ndarray
    frame: str
    path: Path
    intensities: bool = False

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size along i, j, k in mm (lengths of the affine's columns)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def in_frame(self, frame: str) -> LabelImage:
        """The same image with its affine expressed in ``frame`` (``native``, ``RAS``, ``LPS``).

        Converting RAS ↔ LPS flips world x and y; the data array is untouched.
        """
        want = _check_frame(frame)
        if want == "native" or want == self.frame:
            return self
        if self.frame not in _FRAMES:
            raise InputError(
                f"the image's space has no anatomical frame ({self.frame}); cannot convert to "
                f"{want}: use frame='native'",
                self.path,
            )
        return replace(self, affine=_FLIP_XY @ self.affine, frame=want)


def _check_frame(frame: str) -> str:
    f = str(frame)
    if f.lower() == "native":
        return "native"
    if f.upper() in _FRAMES:
        return f.upper()
    raise ParameterError(f"frame must be 'native', 'RAS' or 'LPS', got {frame!r}")


def read_label_image(path: str | Path, *, frame: str = "native") -> LabelImage:
    """Read a label map or CT image with its affine.

    Parameters
    ----------
    path : ``.nii``/``.nii.gz`` (nibabel: sform, else qform; world frame RAS),
        ``.nrrd``/``.nhdr`` (pynrrd: ``space directions``, ``space origin``, ``space``), or a
        folder holding one DICOM series (pydicom: slices sorted along the slice normal by
        ImagePositionPatient; ImageOrientationPatient, PixelSpacing; values rescaled to HU by
        RescaleSlope/RescaleIntercept; world frame LPS).
    frame : ``"native"`` keeps the file's frame; ``"RAS"`` or ``"LPS"`` converts.

    Raises
    ------
    InputError
        Missing file, unknown format, unreadable file, DICOM folder without readable slices or
        with mixed series, a 2-D image, a non-invertible affine. One line, naming the file.
    """
    want = _check_frame(frame)
    p = Path(path)
    if not p.exists():
        raise InputError("file not found", p)
    if p.is_dir():
        img = _read_dicom_series(p)
    else:
        name = p.name.lower()
        if name.endswith((".nii", ".nii.gz")):
            img = _read_nifti(p)
        elif name.endswith((".nrrd", ".nhdr")):
            img = _read_nrrd(p)
        elif name.endswith(".dcm"):
            raise InputError("a single DICOM file: pass the folder that holds the series", p)
        else:
            raise InputError(f"unknown image format (expected {_SUPPORTED})", p)
    _check_image(img)
    return img.in_frame(want)


def _spatial_3d(data: np.ndarray, path: Path) -> np.ndarray:
    """Drop trailing singleton axes (a 4-D NIfTI of one volume); refuse anything not 3-D."""
    shape = data.shape
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim > 3:
        raise InputError(
            f"has {data.ndim} dimensions (shape {shape}); expected one 3-D volume: save the "
            "one volume to use (e.g. one time point or channel) in a file of its own",
            path,
        )
    if data.ndim < 3 or min(data.shape) < 2:
        dims = "x".join(str(s) for s in shape)
        raise InputError(f"is a 2-D image (shape {dims}); a level set needs a 3-D volume", path)
    return data


def _check_image(img: LabelImage) -> None:
    _check_finite_data(img.data, img.path)
    a = np.asarray(img.affine, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise InputError("the voxel-to-world affine is missing or not finite", img.path)
    lin = a[:3, :3]
    scale = float(np.prod(np.linalg.norm(lin, axis=0)))
    # relative test: a zero spacing or two parallel axes make |det| tiny against the spacings
    if scale == 0.0 or abs(np.linalg.det(lin)) < 1e-6 * scale:
        raise InputError(
            "the voxel-to-world affine is not invertible (zero spacing or parallel axes): "
            f"{np.array2string(lin, precision=4, separator=',').replace(chr(10), '')}",
            img.path,
        )


def _check_finite_data(data: np.ndarray, path: Path) -> None:
    """Refuse NaN or infinite voxels: a label map holds whole numbers and a CT finite HU, so
    they mean a damaged or mis-converted file (and NaN would silently count as outside)."""
    if not np.issubdtype(data.dtype, np.floating):
        return
    n_nan = n_inf = 0
    for k in range(data.shape[-1]):  # slab by slab: no whole-volume temporaries on a big CT
        sl = data[..., k]
        n_nan += int(np.count_nonzero(np.isnan(sl)))
        n_inf += int(np.count_nonzero(np.isinf(sl)))
    if n_nan or n_inf:
        what = " and ".join(
            f"{n:,} {name}" for n, name in ((n_nan, "NaN"), (n_inf, "infinite")) if n
        )
        raise InputError(
            f"{what} voxel values (of {data.size:,}): the image is damaged or was converted "
            "wrongly; replace them (0 for outside in a label map) and save it again",
            path,
        )


# readers ----------------------------------------------------------------------------------------
def _read_nifti(path: Path) -> LabelImage:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        data = np.asanyarray(img.dataobj)
    except Exception as err:  # nibabel raises many types for a damaged file
        raise InputError(f"cannot read NIfTI: {err}", path) from err
    # nibabel's affine is the sform when sform_code > 0, else the qform: both map to RAS mm
    return LabelImage(_spatial_3d(data, path), np.asarray(img.affine, float), "RAS", path)


def _read_nrrd(path: Path) -> LabelImage:
    import nrrd

    try:
        # index order 'F': data[i, j, k] with i fastest, the order of 'space directions'
        data, hdr = nrrd.read(str(path), index_order="F")
    except Exception as err:  # pynrrd raises NRRDError, OSError, ValueError, ...
        raise InputError(f"cannot read NRRD: {err}", path) from err
    data = np.asarray(data)
    dirs = hdr.get("space directions")
    if dirs is None:
        # no space: axes along x, y, z with 'spacings' (default 1 mm), no anatomical frame
        sp = np.asarray(hdr.get("spacings", np.ones(data.ndim)), dtype=float)
        dirs = np.diag(np.where(np.isfinite(sp), sp, 1.0))
    dirs = np.asarray(dirs, dtype=float)
    spatial = np.all(np.isfinite(dirs), axis=1)
    if not spatial.all():
        # a 'none' axis (components, time) is fine only when it has length 1
        extra = [a for a in np.flatnonzero(~spatial) if data.shape[a] != 1]
        if extra:
            raise InputError(
                f"has non-spatial axes of length {[data.shape[a] for a in extra]}: not a scalar "
                "label volume",
                path,
            )
        data = data.reshape([s for s, keep in zip(data.shape, spatial, strict=True) if keep])
        dirs = dirs[spatial]
    data = _spatial_3d(data, path)
    if dirs.shape != (3, 3):
        raise InputError(f"'space directions' has shape {dirs.shape}; expected 3x3", path)
    origin = np.asarray(hdr.get("space origin", np.zeros(3)), dtype=float).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        origin = np.zeros(3)
    affine = np.eye(4)
    affine[:3, :3] = dirs.T  # row a of 'space directions' is the world step of index axis a
    affine[:3, 3] = origin
    space = str(hdr.get("space", "")).strip().lower().removesuffix("-time")
    space = space[:-1] if space in ("rast", "last", "lpst") else space
    frame, flip = _NRRD_SPACES.get(space, ("unknown", (1.0, 1.0, 1.0)))
    affine = np.diag([*flip, 1.0]) @ affine
    return LabelImage(data, affine, frame, path)


def _read_dicom_series(folder: Path) -> LabelImage:
    """A folder holding one DICOM series → HU volume in LPS (see :func:`read_label_image`)."""
    slices = _read_dicom_slices(folder)
    first = slices[0][1]
    iop = np.asarray(first.ImageOrientationPatient, dtype=float)
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    pos = np.array([np.asarray(ds.ImagePositionPatient, dtype=float) for _, ds in slices])
    order = np.argsort(pos @ normal, kind="stable")
    slices = [slices[i] for i in order]
    pos = pos[order]
    step = _slice_step(pos, folder)
    arrays = [_slice_hu(f, ds) for f, ds in slices]
    # pixel_array is [row, column]; our i runs along the row direction (across columns)
    data = np.stack([a.T for a in arrays], axis=2)
    dr, dc = (float(v) for v in first.PixelSpacing)  # (between rows, between columns), mm
    affine = np.eye(4)
    affine[:3, 0] = row * dc
    affine[:3, 1] = col * dr
    affine[:3, 2] = step  # the real slice-to-slice vector: a gantry tilt becomes a shear
    affine[:3, 3] = pos[0]
    return LabelImage(_spatial_3d(data, folder), affine, "LPS", folder, intensities=True)


def _read_dicom_slices(folder: Path) -> list:
    """(file, dataset) of every image slice in the folder; refuse an empty or mixed folder."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    need = ("PixelData", "ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing")
    slices = []
    for f in sorted(q for q in folder.iterdir() if q.is_file() and not q.name.startswith(".")):
        try:
            ds = pydicom.dcmread(f)
        except InvalidDicomError:
            # old exports lack the 128-byte preamble; a forced read of a readme or thumbnail
            # yields no image tags and is dropped below
            try:
                ds = pydicom.dcmread(f, force=True)
            except Exception:
                continue
        except (OSError, ValueError, EOFError):
            continue
        if all(k in ds for k in need):
            slices.append((f, ds))
    if not slices:
        subs = sorted(q.name for q in folder.iterdir() if q.is_dir() and not q.name.startswith("."))
        hint = (
            f"; it has subfolders ({', '.join(subs[:5])}{', ...' if len(subs) > 5 else ''}): "
            "point at the one that holds the series"
            if subs
            else "; point at the folder that holds the series' slice files"
        )
        raise InputError(
            "no readable DICOM image slices (with pixel data, ImagePositionPatient, "
            f"ImageOrientationPatient and PixelSpacing) in this folder{hint}",
            folder,
        )
    series: dict[str, list] = {}
    for _, ds in slices:
        series.setdefault(str(ds.get("SeriesInstanceUID", "")), []).append(ds)
    if len(series) > 1:
        raise InputError(
            f"mixed series: {len(series)} DICOM series in one folder: {_describe_series(series)}; "
            "move each series into a folder of its own and point the volume path (input.volume "
            "in a recipe) at the one to use",
            folder,
        )
    for f, ds in slices:
        _check_geometry_tags(f, ds, folder)
    f0, ds0 = slices[0]
    for f, ds in slices[1:]:
        same = (
            ds.Rows == ds0.Rows
            and ds.Columns == ds0.Columns
            and np.allclose(ds.ImageOrientationPatient, ds0.ImageOrientationPatient, atol=1e-4)
            and np.allclose(ds.PixelSpacing, ds0.PixelSpacing, rtol=1e-4)
        )
        if not same:
            raise InputError(
                f"mixed series: {f.name} differs from {f0.name} in size, orientation or pixel "
                "spacing",
                folder,
            )
        if int(ds.get("NumberOfFrames", 1) or 1) > 1:
            raise InputError(f"{f.name} is a multi-frame DICOM (not supported)", folder)
    return slices


def _describe_series(series: dict[str, list]) -> str:
    """The first few series as UID, number, 'description' and slice count, largest first."""
    items = sorted(series.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    parts = []
    for uid, dss in items[:4]:
        desc = str(dss[0].get("SeriesDescription", "") or "").strip()
        number = dss[0].get("SeriesNumber", None)
        label = f"{uid or '(no SeriesInstanceUID)'}"
        if number not in (None, ""):
            label += f" #{number}"
        if desc:
            label += f" {desc!r}"
        parts.append(f"{label} ({len(dss)} slice{'s' if len(dss) != 1 else ''})")
    more = f", and {len(items) - 4} more" if len(items) > 4 else ""
    return ", ".join(parts) + more


def _check_geometry_tags(f: Path, ds, folder: Path) -> None:
    """The tags the affine is built from must be numbers of the right count."""
    tags = (("ImagePositionPatient", 3), ("ImageOrientationPatient", 6), ("PixelSpacing", 2))
    for tag, n in tags:
        try:
            v = np.asarray(ds.get(tag), dtype=float).ravel()
        except (TypeError, ValueError):
            v = np.zeros(0)
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise InputError(f"{f.name}: {tag} is not {n} finite numbers", folder)
    if np.any(np.asarray(ds.PixelSpacing, dtype=float) <= 0):
        raise InputError(f"{f.name}: PixelSpacing must be positive", folder)


def _slice_step(pos: np.ndarray, folder: Path) -> np.ndarray:
    """The common slice-to-slice vector (mm) of sorted slice positions; refuse gaps/duplicates."""
    if len(pos) < 2:
        raise InputError("the DICOM series has a single slice: a 2-D image", folder)
    steps = np.diff(pos, axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    if lengths.min() < 1e-3:
        raise InputError(
            "two DICOM slices at the same position (multi-phase or multi-echo series?)", folder
        )
    step = (pos[-1] - pos[0]) / (len(pos) - 1)
    dev = np.linalg.norm(steps - step, axis=1).max()
    if dev > 0.01 * np.linalg.norm(step) + 1e-3:
        raise InputError(
            f"uneven DICOM slice spacing ({lengths.min():.3g} to {lengths.max():.3g} mm): "
            "missing slices?",
            folder,
        )
    return step


def _slice_hu(f: Path, ds) -> np.ndarray:
    """One slice in HU (float32): stored value · RescaleSlope + RescaleIntercept."""
    try:
        px = ds.pixel_array
    except Exception as err:  # compressed without a decoder, truncated pixel data, ...
        raise InputError(f"cannot decode the pixels of {f.name}: {err}", f.parent) from err
    if px.ndim != 2:
        raise InputError(f"{f.name} holds a {px.ndim}-D pixel array, not one slice", f.parent)
    slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
    intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
    return px.astype(np.float32) * np.float32(slope) + np.float32(intercept)


# ------------------------------------------------------------------------------------------------
# inside mask
# ------------------------------------------------------------------------------------------------
def inside_mask(
    img: LabelImage,
    labels: int | Sequence[int] | None = None,
    threshold: float | None = None,
) -> np.ndarray:
    """Boolean mask of the inside voxels of ``img``.

    Parameters
    ----------
    labels : inside = voxels whose value is one of these; default all non-zero voxels.
    threshold : inside = voxels with value ≥ threshold (CT in HU, e.g. 250 for bone).

    Give at most one. An intensity image (a DICOM series, or negative or non-integer values)
    needs one of them explicitly; a label map defaults to all non-zero labels.
    """
    data = img.data
    if labels is not None and threshold is not None:
        raise ParameterError("give labels= or threshold=, not both", img.path)
    if threshold is not None:
        return _threshold_mask(img, threshold)
    if labels is None:
        if img.intensities or looks_like_intensities(data):
            lo, hi = np.nanmin(data), np.nanmax(data)
            raise ParameterError(
                f"an intensity image (values {lo:g} to {hi:g}), not a label map: pass "
                "threshold= (HU, e.g. 250 for bone) or labels=",
                img.path,
            )
        mask = (data != 0) & _not_nan(data)
        if not mask.any():
            raise InputError("no voxel is labelled: every voxel is 0", img.path)
        return mask
    wanted = _label_list(labels)
    mask = np.isin(data, wanted)
    if not mask.any():
        present = np.unique(data[_not_nan(data)])
        listed = ", ".join(f"{v:g}" for v in present[:_MAX_LISTED_VALUES])
        more = f", ... ({len(present)} values)" if len(present) > _MAX_LISTED_VALUES else ""
        which = "label" if len(wanted) == 1 else "labels"
        names = ", ".join(f"{v:g}" for v in wanted)
        raise InputError(
            f"no voxel has {which} {names}; labels present: {listed}{more} (choose the labels "
            "from these)",
            img.path,
        )
    return mask


def _not_nan(data: np.ndarray) -> np.ndarray:
    if np.issubdtype(data.dtype, np.floating):
        return ~np.isnan(data)
    return np.ones(data.shape, dtype=bool)


def _label_list(labels: int | Sequence[int]) -> list[float]:
    vals = np.atleast_1d(np.asarray(labels, dtype=float)).ravel()
    if vals.size == 0 or not np.all(np.isfinite(vals)):
        raise ParameterError(f"labels must be one or more finite numbers, got {labels!r}")
    return [float(v) for v in vals]


def looks_like_intensities(data: np.ndarray) -> bool:
    """Label maps are non-negative integers; CT (HU) has negatives and often fractions."""
    if np.issubdtype(data.dtype, np.integer):
        return bool(data.min() < 0)
    # slab by slab along the last axis: no whole-volume float temporaries on a big CT
    for k in range(data.shape[-1]):
        sl = data[..., k]
        sl = sl[np.isfinite(sl)]
        if sl.size and (sl.min() < 0 or np.any(sl != np.round(sl))):
            return True
    return False


def _threshold_mask(img: LabelImage, threshold: float) -> np.ndarray:
    t = float(threshold)
    if not np.isfinite(t):
        raise ParameterError(f"threshold must be a finite number, got {threshold!r}", img.path)
    finite = np.isfinite(img.data)
    if not finite.any():
        raise InputError("the image has no finite values", img.path)
    top = float(img.data[finite].max())
    if t > top:
        raise InputError(f"threshold {t:g} is above the image maximum {top:g}", img.path)
    return img.data >= t  # NaN compares False: outside


# ------------------------------------------------------------------------------------------------
# mask → level set
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _MaskPatch:
    """The inside mask cropped to its bounding box plus a zero margin, as float32.

    ``affine`` maps the patch's own indices to world mm; ``lo``/``hi`` are the patch indices of
    the first and last inside voxel along each axis.
    """

    values: np.ndarray
    affine: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def _crop_mask(mask: np.ndarray, affine: np.ndarray, margin: np.ndarray) -> _MaskPatch:
    """Crop to the inside voxels ± ``margin`` (per axis); zeros beyond the image border."""
    lo = np.empty(3, dtype=np.int64)
    hi = np.empty(3, dtype=np.int64)
    for a in range(3):
        hit = np.flatnonzero(np.any(mask, axis=tuple(b for b in range(3) if b != a)))
        lo[a], hi[a] = hit[0], hit[-1]
    start = lo - margin
    shape = hi - lo + 1 + 2 * margin
    patch = np.zeros(tuple(int(s) for s in shape), dtype=np.float32)
    # the margin may stick out of the image: pad with outside (0) there, like a padded export
    src_lo = np.maximum(start, 0)
    src_hi = np.minimum(start + shape, mask.shape)
    dst = tuple(
        slice(int(a - s), int(b - s)) for a, b, s in zip(src_lo, src_hi, start, strict=True)
    )
    src = tuple(slice(int(a), int(b)) for a, b in zip(src_lo, src_hi, strict=True))
    patch[dst] = mask[src]
    shift = np.eye(4)
    shift[:3, 3] = start
    return _MaskPatch(patch, affine @ shift, lo - start, hi - start)


def _world_box(patch: _MaskPatch) -> tuple[np.ndarray, np.ndarray]:
    """World AABB (mm) that holds the mask's 0.5 iso-surface.

    Samples outside the inside voxels' index box are < 0.5 (also after a Gaussian: a voxel
    beyond the box sees the whole mask in a half-space, less than half the kernel's weight),
    so the surface lies within one voxel of that box; its 8 corners are mapped to world.
    """
    lo = patch.lo - 1.0
    hi = patch.hi + 1.0
    corners = np.array(
        [[(lo, hi)[b][a] for a, b in enumerate(bits)] for bits in np.ndindex(2, 2, 2)]
    )
    world = corners @ patch.affine[:3, :3].T + patch.affine[:3, 3]
    return world.min(axis=0), world.max(axis=0)


@njit(cache=True, nogil=True, parallel=True)
def _trilinear_g(vol, m, t, scale, out):  # pragma: no cover - jitted
    """out[ijk] = scale · (0.5 − trilinear(vol)(m · ijk + t)), vol taken as 0 beyond its edge.

    The same values as ``scipy.ndimage.map_coordinates(vol, m @ ijk + t, order=1,
    mode="grid-constant", cval=0)`` (bit for bit, checked in the tests), ~10x faster and with
    no coordinate temporaries; threads own x-slabs.
    """
    nx, ny, nz = out.shape
    sx, sy, sz = vol.shape
    tiny = np.float32(1e-6 * scale)
    for i in prange(nx):
        for j in range(ny):
            bx = m[0, 0] * i + m[0, 1] * j + t[0]
            by = m[1, 0] * i + m[1, 1] * j + t[1]
            bz = m[2, 0] * i + m[2, 1] * j + t[2]
            for k in range(nz):
                x = bx + m[0, 2] * k
                y = by + m[1, 2] * k
                z = bz + m[2, 2] * k
                x0 = int(np.floor(x))
                y0 = int(np.floor(y))
                z0 = int(np.floor(z))
                acc = 0.0
                if -1 <= x0 < sx and -1 <= y0 < sy and -1 <= z0 < sz:
                    fx, fy, fz = x - x0, y - y0, z - z0
                    for di in range(2):
                        xi = x0 + di
                        if xi < 0 or xi >= sx:
                            continue
                        wx = fx if di else 1.0 - fx
                        for dj in range(2):
                            yj = y0 + dj
                            if yj < 0 or yj >= sy:
                                continue
                            wxy = wx * (fy if dj else 1.0 - fy)
                            for dk in range(2):
                                zk = z0 + dk
                                if zk < 0 or zk >= sz:
                                    continue
                                acc += wxy * (fz if dk else 1.0 - fz) * vol[xi, yj, zk]
                g = np.float32(scale * (0.5 - acc))
                # a sample exactly on the iso-surface counts as outside: the sign is never 0
                out[i, j, k] = tiny if g == 0.0 else g


def _sample_mask(
    patch: _MaskPatch, offset: np.ndarray, shape: tuple[int, int, int], voxel: float, scale: float
) -> np.ndarray:
    """g = scale · (0.5 − trilinear(mask)) at the lattice points of the box (float32, mm-ish).

    Lattice sample (i, j, k) sits at world ``(offset + ijk) · h``, i.e. at patch index
    ``A⁻¹ · (offset + ijk) · h``: an affine map of ijk, walked directly by the kernel.
    """
    inv = np.linalg.inv(patch.affine)
    m = inv[:3, :3] * voxel
    t = inv[:3, :3] @ (np.asarray(offset, dtype=np.float64) * voxel) + inv[:3, 3]
    out = np.empty(shape, dtype=DTYPE)
    _trilinear_g(np.ascontiguousarray(patch.values, dtype=DTYPE), m, t, float(scale), out)
    return out


def label_volume_to_levelset(
    path_or_image: str | Path | LabelImage,
    *,
    labels: int | Sequence[int] | None = None,
    threshold: float | None = None,
    voxel: float = 0.5,
    band: float | None = None,
    smooth_mm: float = 0.0,
    frame: str = "native",
) -> LevelSet:
    """Level set of a segmented region, straight from the image (no mesh in between).

    Parameters
    ----------
    path_or_image : a file/folder for :func:`read_label_image`, or a :class:`LabelImage`.
    labels : inside = voxels whose value is in ``labels`` (default: all non-zero voxels of a
        label map).
    threshold : inside = voxels with value ≥ ``threshold`` (CT in HU, e.g. 250). An intensity
        image needs exactly one of ``labels``/``threshold``.
    voxel : lattice spacing h of the result, mm.
    band : narrow-band half-width, mm (default 3 voxels).
    smooth_mm : sigma (mm) of a Gaussian applied to the mask before taking its 0.5 iso-surface
        (per image axis in image voxels, so anisotropic images are smoothed isotropically in mm);
        0 = none. Removes the staircase of coarse segmentations; slightly rounds sharp edges.
    frame : world frame of the result: ``"native"`` (the file's: NIfTI → RAS, DICOM → LPS,
        NRRD → its space), ``"RAS"`` or ``"LPS"``.

    Returns
    -------
    LevelSet
        Exact signed distance (mm, negative inside) to the 0.5 iso-surface of the trilinearly
        interpolated inside mask, on the world lattice ``x = n · h`` in the chosen frame. This
        is the surface marching cubes would extract from the image at level 0.5, so a mesh
        exported from the image in the same frame lands on the same points.

    Raises
    ------
    InputError
        See :func:`read_label_image`; also no voxel with the requested label(s) (naming the
        labels present) or a threshold above the image maximum.
    ParameterError
        voxel ≤ 0, band ≤ 0, smooth_mm < 0, both labels and threshold, neither for CT, or a
        smoothing that erases the region.
    ResourceError
        The level-set grid would not fit in memory (names the GiB).
    """
    voxel = validate_voxel(voxel)
    band = DEFAULT_BAND_VOXELS * voxel if band is None else float(band)
    if not np.isfinite(band) or band <= 0:
        raise ParameterError(f"band must be a positive number of mm, got {band!r}")
    smooth_mm = float(smooth_mm)
    if not np.isfinite(smooth_mm) or smooth_mm < 0:
        raise ParameterError(f"smooth_mm must be ≥ 0 mm, got {smooth_mm!r}")
    img = _as_image(path_or_image, frame)
    mask = inside_mask(img, labels=labels, threshold=threshold)
    field = _mask_field(img, mask, voxel, band, smooth_mm)

    from ..kernel.filter import rebuild  # written alongside; imported lazily

    return rebuild(field, band=band)


def _as_image(path_or_image: str | Path | LabelImage, frame: str) -> LabelImage:
    """Read the file, or validate an in-memory image, in the requested frame."""
    if not isinstance(path_or_image, LabelImage):
        return read_label_image(path_or_image, frame=frame)
    img = path_or_image.in_frame(frame)
    img = replace(img, data=_spatial_3d(np.asarray(img.data), img.path))
    _check_image(img)
    return img


def _mask_field(
    img: LabelImage, mask: np.ndarray, voxel: float, band: float, smooth_mm: float
) -> LevelSet:
    """g (negative inside, zero on the mask's 0.5 iso-surface) on the lattice box, ±band."""
    sigma = smooth_mm / img.spacing  # per image axis, in image voxels
    margin = _CROP_MARGIN + np.ceil(_GAUSS_TRUNCATE * sigma).astype(np.int64)
    patch = _crop_mask(mask, img.affine, margin)
    if smooth_mm > 0:
        patch = _smoothed(patch, sigma, img.path, smooth_mm)
    lo, hi = _world_box(patch)
    offset, shape = index_box(lo, hi, voxel, pad_mm=band + voxel)
    try:
        check_grid_memory(shape)
    except ResourceError as err:  # name the image too
        raise ResourceError(str(err), img.path) from None
    # scaled by the finest image spacing, g is roughly a distance in mm near the surface
    g = _sample_mask(patch, offset, shape, voxel, float(img.spacing.min()))
    np.clip(g, -band, band, out=g)
    return LevelSet(g, offset, voxel, band)


def _smoothed(patch: _MaskPatch, sigma: np.ndarray, path: Path, smooth_mm: float) -> _MaskPatch:
    from scipy.ndimage import gaussian_filter

    vals = gaussian_filter(
        patch.values, sigma=sigma, mode="constant", cval=0.0, truncate=_GAUSS_TRUNCATE
    )
    if not (vals >= 0.5).any():
        raise ParameterError(
            f"smooth_mm={smooth_mm:g} erases the segmented region (it is thinner than the "
            "smoothing); use a smaller smooth_mm",
            path,
        )
    return _MaskPatch(vals.astype(np.float32, copy=False), patch.affine, patch.lo, patch.hi)
