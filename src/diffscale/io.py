"""Output-directory helpers: atomic writes, git revision, resolved-config provenance."""
from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import io
import json
import os
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np


def git_rev(path: str | Path | None = None) -> str:
    """The git revision of the code (``<sha>`` or ``<sha>-dirty``), ``"unknown"`` outside a checkout.
    ``DIFFSCALE_GIT_REV``, when set, names it instead: a copied working tree (e.g. on a remote GPU
    machine) may carry a ``.git`` that is not the source's."""
    if os.environ.get("DIFFSCALE_GIT_REV"):
        return os.environ["DIFFSCALE_GIT_REV"]
    where = Path(path) if path else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True,
                             timeout=10).stdout.strip()
        if len(sha) != 40 or any(c not in "0123456789abcdef" for c in sha):
            return "unknown"                                            # e.g. a copied tree without .git
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        v = float(o)
        return None if not np.isfinite(v) else v
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _clean(o):
    """Replace non-finite floats by None (strict JSON)."""
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, Mapping):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``; the file gets
    the mode an ordinary ``open(path, "w")`` would (``0o666`` less the umask), not ``mkstemp``'s ``0o600``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj: Any) -> None:
    obj = json.loads(json.dumps(obj, default=_default))
    write_text_atomic(path, json.dumps(_clean(obj), indent=2, sort_keys=True) + "\n")


def write_csv_atomic(path: str | Path, columns: Mapping[str, np.ndarray]) -> None:
    """Columns of equal length as CSV (floats with full repr precision; bools as 0/1)."""
    names = list(columns)
    arrs = [np.asarray(columns[k]) for k in names]
    n = len(arrs[0]) if arrs else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for i in range(n):
        row = []
        for a in arrs:
            v = a[i]
            if a.dtype == bool:
                row.append(int(v))
            elif np.issubdtype(a.dtype, np.integer):
                row.append(int(v))
            else:
                row.append(repr(float(v)))
        w.writerow(row)
    write_text_atomic(path, buf.getvalue())


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    names, body = rows[0], rows[1:]
    return {k: np.array([float(r[i]) for r in body]) for i, k in enumerate(names)}


def config_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(_clean(json.loads(json.dumps(obj, default=_default))),
                                     sort_keys=True).encode()).hexdigest()[:16]


def provenance(config: Mapping[str, Any], argv: list[str] | None = None, run=None) -> dict:
    """``git_rev``, ``config_hash``, ``created``, ``argv``; with a claimed run folder
    (:class:`diffscale.outputs.RunFolder`) also its ``run_key`` and the ``code`` of every process that
    contributed to its results (``code_history``: more than one after an ``--allow-code-change`` resume)."""
    prov = {"git_rev": git_rev(), "config_hash": config_hash(config),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "argv": list(argv) if argv is not None else None}
    if run is not None:
        prov.update(run_key=run.run_key, code=run.code, code_history=run.manifest.get("code_history", [run.code]))
    return prov


def write_resolved_config(out: str | Path, config: Mapping[str, Any], argv: list[str] | None = None,
                          run=None) -> dict:
    """Write ``config.json`` (the resolved config) and ``provenance.json`` (git revision...) to ``out``."""
    out = Path(out)
    prov = provenance(config, argv, run)
    write_json_atomic(out / "config.json", config)
    write_json_atomic(out / "provenance.json", prov)
    return prov
