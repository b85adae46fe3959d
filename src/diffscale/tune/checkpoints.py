"""Checkpoints of a tuning run: completed stages as atomic pickles in ``DIR/state/`` (:class:`Stages`)."""
from __future__ import annotations

import pickle
from pathlib import Path

from .. import io as dio


def _save_pickle(path: Path, obj) -> None:
    dio.write_bytes_atomic(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _load_pickle(path: Path):
    with open(path, "rb") as f:
        return pickle.load(f)


class Stages:
    """Completed stages of a run in ``DIR/state/`` (atomic pickles); ``--resume`` reloads them."""

    def __init__(self, out: Path, resume: bool, fingerprint: str):
        self.dir = Path(out) / "state"
        self.dir.mkdir(parents=True, exist_ok=True)
        fp = self.dir / "fingerprint.txt"
        # the run folder's claim (diffscale.outputs) has checked config and code; this is a second guard
        if fp.exists() and fp.read_text() != fingerprint:
            raise ValueError(f"{out}: checkpoints of another run ({fp.read_text()} != {fingerprint}); use a new "
                             "--out")
        dio.write_text_atomic(fp, fingerprint)

    def get(self, name):
        p = self.dir / f"{name}.pkl"
        return _load_pickle(p) if p.exists() else None

    def put(self, name, obj) -> None:
        _save_pickle(self.dir / f"{name}.pkl", obj)
