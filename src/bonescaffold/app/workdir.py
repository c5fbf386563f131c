"""The working folder: the only part of the file system the page can read or write.

The browser never sends a path. It names a file the app listed, or types a plain name for an
output; :func:`inside` resolves either against the working folder and refuses anything that
would leave it (absolute paths, ``..``, symbolic links that point out, hidden names).
"""

from __future__ import annotations

import re
from pathlib import Path

from ..atomic import write_bytes_atomic
from ..errors import InputError
from ..mesh.io import SUPPORTED_READ

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr")
#: the largest file the page may upload (MiB): a CT label volume or a dense bone mesh fits
UPLOAD_LIMIT_MB = 200
UPLOADS = "uploads"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 ._+-]*$")


def inside(root: Path, name: str) -> Path:
    """``root / name`` for a relative ``name`` that stays in ``root`` once resolved.

    Raises
    ------
    InputError
        One line naming ``name`` and why it is refused.
    """
    root = Path(root).resolve()
    if not isinstance(name, str) or not name or "\0" in name:
        raise InputError(f"{name!r}: give a file or folder name inside the working folder")
    rel = Path(name)
    if rel.is_absolute() or any(part in ("..", "") for part in rel.parts):
        raise InputError(f"{name}: only names inside the working folder {root} are allowed")
    if any(not _NAME.match(part) for part in rel.parts):
        raise InputError(
            f"{name}: use letters, digits, spaces and . _ + - only (no hidden or special names)"
        )
    out = (root / rel).resolve()
    if out != root and root not in out.parents:
        raise InputError(f"{name}: points outside the working folder {root}")
    return out


def kind_of(path: Path) -> str | None:
    """``"mesh"``, ``"volume"``, ``"dicom"``, ``"recipe"`` or None for anything else."""
    name = path.name.lower()
    if path.is_dir():
        return "dicom" if any(_is_dicom(f) for f in sorted(path.iterdir())[:50]) else None
    if name.endswith(".toml"):
        return "recipe"
    if name.endswith(VOLUME_SUFFIXES):
        return "volume"
    if path.suffix.lower() in SUPPORTED_READ:
        return "mesh"
    return None


def _is_dicom(f: Path) -> bool:
    if not f.is_file() or f.name.startswith("."):
        return False
    if f.suffix.lower() == ".dcm":
        return True
    try:
        with open(f, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def list_inputs(root: Path, max_depth: int = 2) -> list[tuple[str, str]]:
    """Every loadable entry under ``root`` as (name relative to root, kind), sorted; output
    folders of runs (they hold ``report.json``) and hidden entries are left out."""
    root = Path(root).resolve()
    found: list[tuple[str, str]] = []

    def walk(folder: Path, depth: int) -> None:
        try:
            entries = sorted(folder.iterdir())
        except OSError:
            return
        for p in entries:
            if p.name.startswith(".") or p.is_symlink():
                continue
            kind = kind_of(p)
            if kind is not None and not (kind == "recipe" and (p.parent / "report.json").exists()):
                found.append((p.relative_to(root).as_posix(), kind))
            if (
                p.is_dir()
                and kind is None
                and depth < max_depth
                and not (p / "report.json").exists()
            ):
                walk(p, depth + 1)

    walk(root, 0)
    return found


def save_upload(root: Path, name: str, content: bytes) -> Path:
    """Write an uploaded file into ``root/uploads`` (atomically, never over an existing
    file: a second upload of the same name gets a numbered name); returns its path."""
    if len(content) > UPLOAD_LIMIT_MB * 2**20:
        raise InputError(
            f"{name}: {len(content) / 2**20:.0f} MiB is more than the {UPLOAD_LIMIT_MB} MiB an "
            "upload may be; copy the file into the working folder instead"
        )
    base = Path(name).name
    folder = inside(root, UPLOADS)
    target = inside(root, f"{UPLOADS}/{base}")
    stem, suffix = _split_suffix(base)
    n = 1
    while target.exists():
        target = folder / f"{stem}-{n}{suffix}"
        n += 1
    if kind_of(target) not in ("mesh", "volume", "recipe"):
        raise InputError(
            f"{base}: upload a bone mesh ({', '.join(SUPPORTED_READ)}), a label volume "
            f"({', '.join(VOLUME_SUFFIXES)}) or a recipe (.toml)"
        )
    folder.mkdir(exist_ok=True)
    write_bytes_atomic(target, content)
    return target


def _split_suffix(name: str) -> tuple[str, str]:
    if name.lower().endswith(".nii.gz"):
        return name[:-7], name[-7:]
    p = Path(name)
    return p.stem, p.suffix
