"""File I/O: calibration (KITTI P-matrix or JSON/YAML), ground truth (KITTI / TUM), TUM output,
image folders, atomic writes. Every failure raises :class:`VOInputError` with a one-line message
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


def _read_text(path) -> str:
    path = Path(path)
    if not path.is_file():
        raise VOInputError(f"file not found: {path}")
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise VOInputError(f"cannot read {path}: {e}") from None


def read_calibration(path, width_px: int, height_px: int) -> PinholeCamera:
    """Camera from a KITTI projection-matrix file or a JSON/YAML with fx, fy, cx, cy.

    KITTI: first non-empty line, 12 numbers (optional ``P0:`` style prefix), ``P = K [R|t]``.
    JSON/YAML: keys fx, fy, cx, cy, optional width/height and distortion as ``dist`` (list) or
    k1, k2, p1, p2, k3. ``width_px``/``height_px`` (from the images) are used when absent.
    """
    path = Path(path)
    text = _read_text(path)
    if path.suffix.lower() in (".json", ".yaml", ".yml"):
        return _calib_from_mapping(path, text, width_px, height_px)
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise VOInputError(f"calibration file is empty: {path}")
    tokens = lines[0].split()
    if tokens and tokens[0].endswith(":"):
        tokens = tokens[1:]
    try:
        vals = np.array([float(x) for x in tokens])
    except ValueError:
        raise VOInputError(f"calibration {path}: first line is not numeric: {lines[0][:80]!r}") from None
    if vals.size != 12:
        raise VOInputError(f"calibration {path}: first line has {vals.size} numbers, expected 12 (3x4 projection matrix)")
    P = vals.reshape(3, 4)
    K = P[:, :3]
    if abs(K[2, 2]) < 1e-12:
        raise VOInputError(f"calibration {path}: P[2,2] is zero, not a projection matrix")
    K = K / K[2, 2]
    try:
        return PinholeCamera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width_px, height_px)
    except ValueError as e:
        raise VOInputError(f"calibration {path}: {e}") from None


def _calib_from_mapping(path, text, width_px, height_px) -> PinholeCamera:
    try:
        if path.suffix.lower() == ".json":
            d = json.loads(text)
        else:
            import yaml
            d = yaml.safe_load(text)
    except Exception as e:  # parse errors of either format
        raise VOInputError(f"calibration {path}: cannot parse: {str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise VOInputError(f"calibration {path}: expected a mapping with fx, fy, cx, cy")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise VOInputError(f"calibration {path}: missing key(s) {missing}; expected fx, fy, cx, cy")
    if "dist" in d:
        dist = tuple(float(x) for x in d["dist"])
    else:
        dist = tuple(float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3"))
        if not any(dist):
            dist = ()
    try:
        return PinholeCamera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                             int(d.get("width", width_px)), int(d.get("height", height_px)), dist)
    except (ValueError, TypeError) as e:
        raise VOInputError(f"calibration {path}: {e}") from None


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
    return _numeric_rows(path, _read_text(path), 12, "KITTI ground truth").reshape(-1, 3, 4)


def read_gt_tum(path):
    """TUM trajectory: ``t x y z qx qy qz qw`` lines. Returns (t_s (N,), position (N,3), quat_wxyz (N,4))."""
    a = _numeric_rows(path, _read_text(path), 8, "TUM ground truth")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise VOInputError(f"TUM ground truth {path}: timestamps are not strictly increasing")
    return a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]]


def format_tum(t_s, position, quat_wxyz) -> str:
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, p, q in zip(t_s, position, quat_wxyz):
        lines.append(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}")
    return "\n".join(lines) + "\n"


def format_kitti(poses_3x4) -> str:
    return "\n".join(" ".join(f"{v:.9e}" for v in P.ravel()) for P in poses_3x4) + "\n"
