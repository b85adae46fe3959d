"""File I/O: ground truth (KITTI / TUM), trajectory writers (TUM, KITTI), image folders, atomic
writes (calibration files: :mod:`vo.calib`). Every failure raises :class:`VOInputError` with a one-line message
naming the file and what was expected."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from diffscale.io import git_rev, write_bytes_atomic
from vo.camera import PinholeCamera

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


class VOInputError(ValueError):
    """Bad user input (missing/unreadable files, wrong shapes); the message is meant for users."""


# ---------------------------------------------------------------- atomic writes
def atomic_write_bytes(path, data: bytes):
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and ``os.replace``."""
    write_bytes_atomic(path, data)


def atomic_write_text(path, text: str):
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, obj):
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def atomic_savefig(fig, path, **kw):
    """Save a matplotlib figure atomically (format from the suffix of ``path``)."""
    import io as _io
    buf = _io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kw)
    atomic_write_bytes(path, buf.getvalue())


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")


def git_revision(start: str | Path | None = None) -> str:
    """The code's git revision (``<sha>[-dirty]``), or 'unknown' outside a checkout."""
    return git_rev(start)


# ---------------------------------------------------------------- inputs
def list_images(folder) -> list[Path]:
    """Sorted image files of ``folder``; VOInputError if missing or empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise VOInputError(f"image folder not found: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
    if not files:
        raise VOInputError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder: {folder}")
    return files


def read_text(path) -> str:
    """The text of ``path``; VOInputError naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise VOInputError(f"file not found: {path}")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise VOInputError(f"cannot read {path}: {e}") from None


def read_calibration(path, width_px: int | None = None, height_px: int | None = None) -> PinholeCamera:
    """Camera from a calibration file: see :func:`vo.calib.read_camera` (the one reader of all formats)."""
    from vo.calib import read_camera
    return read_camera(path, width_px, height_px)


def _numeric_rows(path, text, ncols: int, what: str) -> np.ndarray:
    rows = []
    for i, ln in enumerate(text.splitlines(), 1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != ncols:
            raise VOInputError(f"{what} {path}: line {i} has {len(parts)} numbers, expected {ncols}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise VOInputError(f"{what} {path}: line {i} is not numeric") from None
    if not rows:
        raise VOInputError(f"{what} {path}: no poses")
    return np.array(rows)


def read_gt_kitti(path) -> np.ndarray:
    """KITTI poses: N lines of 12 numbers (camera-to-world 3x4). Returns (N, 3, 4)."""
    return _numeric_rows(path, read_text(path), 12, "KITTI ground truth").reshape(-1, 3, 4)


def read_gt_tum(path):
    """TUM trajectory: ``t x y z qx qy qz qw`` lines. Returns (t_s (N,), position (N,3), quat_wxyz (N,4))."""
    a = _numeric_rows(path, read_text(path), 8, "TUM ground truth")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise VOInputError(f"TUM ground truth {path}: timestamps are not strictly increasing")
    return a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]]


def format_tum(t_s, position, quat_wxyz) -> str:
    """TUM trajectory text (``t tx ty tz qx qy qz qw``; quaternions given as w, x, y, z).

    Stamps are written with 6 decimals (µs, as the TUM tools do), so a ground-truth file and an
    estimate written here for the same frames carry byte-identical stamps and evo associates them
    exactly."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, p, q in zip(t_s, position, quat_wxyz):
        lines.append(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}")
    return "\n".join(lines) + "\n"


def format_kitti(poses_3x4) -> str:
    """KITTI odometry trajectory text: one row-major 3x4 ``[R | t]`` (camera-to-world) per line."""
    return "\n".join(" ".join(f"{v:.9e}" for v in P.ravel()) for P in poses_3x4) + "\n"
