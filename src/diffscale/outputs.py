"""Run folders: one folder belongs to one run, and results are keyed by the config *and* the code.

A CLI that writes a run folder (``sweeps/tune_thresholds.py``, ``sweeps/monte_carlo.py``) claims it with
:func:`claim` before it computes or writes anything:

* **Lock.** ``DIR/.lock`` is held with ``flock`` for the life of the run and names its owner (pid, host,
  start time, argv). A second writer is refused with one line naming the owner. The kernel drops the lock
  when the owner dies (also ``kill -9``), so there are no stale locks; the file itself stays.
* **Manifest.** ``DIR/run.json`` records what the folder holds: the run ``kind``, the ``config_hash`` of
  the run's inputs, the code that computed it (:func:`code_fingerprint`: package version, git revision,
  SHA-256 of the installed ``diffscale`` sources, versions of the numerical dependencies) and the
  ``run_key`` that names its caches (Monte-Carlo chunks, tuning checkpoints).
* **Reuse.** Cached results are reused only when kind, config and code all match. A code change is
  refused, naming what changed, unless ``allow_code_change`` (the old results are then kept and the
  manifest's ``code_history`` lists every code that contributed). The git revision is recorded but not
  compared: a commit that changes no installed source (docs, tests) does not invalidate results, and
  one that does changes the source hash.
* **No silent deletion.** A folder holding anything else (another configuration, another kind, files
  of an unknown run) is refused unless ``overwrite``, which moves the old contents aside to
  ``DIR.old-<UTC time>`` (a sibling folder) instead of deleting them.

Every refusal is an :class:`OutputError` (a :class:`~diffscale.config.ConfigError`: the CLIs print it as
one ``error:`` line) raised before anything in the folder is changed.
"""
from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import hashlib
import json
import os
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .config import ConfigError

LOCK = ".lock"
MANIFEST = "run.json"
# the numerical libraries whose versions change results (recorded and compared with the sources)
DEPENDENCIES = ("numpy", "jax", "jaxlib", "mujoco", "mujoco-mjx", "optax", "cma", "scipy")
# what the source hash covers: the installed diffscale package (code and its assets)
SOURCE_ROOT = Path(__file__).resolve().parent
SOURCE_SUFFIXES = (".py", ".xml", ".toml")


class OutputError(ConfigError):
    """The output folder cannot be used by this run (in use, holds another run, not writable)."""


# --------------------------------------------------------------------------- code fingerprint

def sources_sha256(root: str | Path | None = None) -> str:
    """SHA-256 over the relative paths and contents of the package's source files (:data:`SOURCE_SUFFIXES`)."""
    root = Path(root) if root is not None else SOURCE_ROOT
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file() and q.suffix in SOURCE_SUFFIXES
                    and "__pycache__" not in q.parts):
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    return h.hexdigest()


def _dependency_versions() -> dict:
    from importlib import metadata
    out = {}
    for name in DEPENDENCIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def code_fingerprint() -> dict:
    """The code that computes results: ``package_version``, ``git_rev`` (recorded only), ``sources_sha256``
    of the installed package, ``dependencies`` (versions)."""
    from . import __version__
    from .io import git_rev
    return {"package_version": __version__, "git_rev": git_rev(), "sources_sha256": sources_sha256(),
            "dependencies": _dependency_versions()}


def code_key(fp: Mapping[str, Any]) -> str:
    """What of a fingerprint must match for results to be reused (everything but the git revision)."""
    from .io import config_hash
    return config_hash({k: fp.get(k) for k in ("package_version", "sources_sha256", "dependencies")})


def _code_diff(old: Mapping, new: Mapping) -> str:
    parts = []
    for k in ("package_version", "sources_sha256"):
        if old.get(k) != new.get(k):
            a, b = str(old.get(k)), str(new.get(k))
            parts.append(f"{k} {a[:12]} -> {b[:12]}")
    od, nd = old.get("dependencies") or {}, new.get("dependencies") or {}
    for k in sorted(set(od) | set(nd)):
        if od.get(k) != nd.get(k):
            parts.append(f"{k} {od.get(k)} -> {nd.get(k)}")
    return ", ".join(parts) or "unknown difference"


# --------------------------------------------------------------------------- folder checks

def check_writable(out: str | Path, flag: str = "--out") -> Path:
    """Refuse an output folder that cannot be one (a file, under a file, not writable); creates nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{flag} = {str(out)!r}: exists and is not a folder")
    p = out
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        raise OutputError(f"{flag} = {str(out)!r}: {str(p)!r} is a file, not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} = {str(out)!r}: {str(p)!r} is not writable")
    return out


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class RunFolder:
    """A claimed output folder (:func:`claim`); release with :meth:`release` or use as a context manager."""
    path: Path
    kind: str
    config_hash: str
    run_key: str                     # names the folder's caches (chunks, checkpoints)
    code: dict
    resumed: bool                    # the folder already held this run (its caches are reused)
    moved_aside: Path | None = None  # where --overwrite moved the previous contents
    manifest: dict = field(default_factory=dict)
    _fd: int | None = None

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
        return False


def _lock(out: Path, argv) -> tuple[int, bool]:
    """Hold ``out/.lock``; returns (fd, whether this call created the file)."""
    try:
        fd, created = os.open(out / LOCK, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666), True
    except FileExistsError:
        fd, created = os.open(out / LOCK, os.O_RDWR), False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            os.close(fd)
            raise
        try:
            owner = json.loads(os.pread(fd, 65536, 0).decode() or "{}")
        except (ValueError, UnicodeDecodeError):
            owner = {}
        os.close(fd)
        raise OutputError(f"--out = {str(out)!r}: in use by pid {owner.get('pid', '?')} on host "
                          f"{owner.get('host', '?')} since {owner.get('started', '?')} ({out / LOCK}); one run "
                          "per folder: wait for it or use another --out") from None
    info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": _now(),
                       "argv": list(argv) if argv is not None else list(sys.argv)}).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, info, 0)
    return fd, created


def _read_manifest(out: Path) -> dict | None:
    p = out / MANIFEST
    if not p.exists():
        return None
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise OutputError(f"{p}: not a readable run manifest ({e}); use --overwrite to move the folder's "
                          "contents aside") from None
    if not isinstance(m, dict) or not all(k in m for k in ("kind", "config_hash", "code", "run_key")):
        raise OutputError(f"{p}: not a run manifest (keys kind, config_hash, code, run_key); use --overwrite "
                          "to move the folder's contents aside")
    return m


def _move_aside(out: Path, entries: list[Path]) -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    aside = out.with_name(f"{out.name}.old-{stamp}")
    n = 1
    while aside.exists():
        n += 1
        aside = out.with_name(f"{out.name}.old-{stamp}-{n}")
    aside.mkdir()
    for e in entries:
        os.replace(e, aside / e.name)
    return aside


def claim(out: str | Path, kind: str, config: Mapping[str, Any], *, resume: bool | None = None,
          overwrite: bool = False, allow_code_change: bool = False, argv=None,
          hint_resume: str = "--resume") -> RunFolder:
    """Claim ``out`` for a run of ``kind`` with inputs ``config`` (module docstring).

    ``resume``: True = continue the run in ``out`` if there is one (``--resume``); False = start fresh, so a
    used folder needs ``overwrite``; None = reuse a matching run's results automatically (Monte-Carlo
    chunks). Raises :class:`OutputError` before changing anything in the folder."""
    from .io import config_hash, write_json_atomic
    out = check_writable(out)
    chash = config_hash(config)
    code = code_fingerprint()
    ckey = code_key(code)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"--out = {str(out)!r}: cannot create the folder ({e.strerror})") from None
    fd, created = _lock(out, argv)
    try:
        entries = sorted(e for e in out.iterdir() if e.name != LOCK)
        old = _read_manifest(out) if entries and not overwrite else None
        resumed, moved = False, None
        if entries and not overwrite:
            if old is None:
                raise OutputError(f"--out = {str(out)!r}: holds files of no known run ({entries[0].name}, ...); "
                                  "use another --out, or --overwrite to move them aside")
            if old["kind"] != kind:
                raise OutputError(f"--out = {str(out)!r}: holds a {old['kind']} run, not {kind}; use another "
                                  "--out, or --overwrite to move it aside")
            if old["config_hash"] != chash:
                raise OutputError(f"--out = {str(out)!r}: {MANIFEST} config_hash = {old['config_hash']!r} but this "
                                  f"run's is {chash!r} (other arguments or inputs); use another --out, or "
                                  "--overwrite to move it aside")
            if resume is False:
                raise OutputError(f"--out = {str(out)!r}: holds a {kind} run of this configuration; "
                                  f"{hint_resume} continues it, --overwrite moves it aside")
            old_key = code_key(old["code"])
            if old_key != ckey and not allow_code_change:
                raise OutputError(f"--out = {str(out)!r}: its results were computed by other code "
                                  f"({_code_diff(old['code'], code)}); --allow-code-change reuses them, "
                                  "--overwrite moves them aside and recomputes")
            resumed = True
        elif entries:
            moved = _move_aside(out, entries)
        manifest = {"kind": kind, "config_hash": chash, "code": code, "created": _now(),
                    "argv": list(argv) if argv is not None else list(sys.argv),
                    "run_key": config_hash({"config_hash": chash, "code_key": ckey}), "code_history": [code]}
        if resumed:
            manifest = dict(old)
            hist = list(old.get("code_history") or [old["code"]])
            if code_key(hist[-1]) != ckey or hist[-1].get("git_rev") != code["git_rev"]:
                hist.append(code)
            manifest.update(code_history=hist, resumed=_now())
        write_json_atomic(out / MANIFEST, manifest)
    except BaseException:
        if created:                  # refused: leave the folder as it was (the lock is still held here)
            (out / LOCK).unlink(missing_ok=True)
        os.close(fd)
        raise
    return RunFolder(path=out, kind=kind, config_hash=chash, run_key=manifest["run_key"], code=code,
                     resumed=resumed, moved_aside=moved, manifest=manifest, _fd=fd)
