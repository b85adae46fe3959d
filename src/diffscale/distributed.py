"""Several processes, one job: ``jax.distributed`` as the multi-host engine of the sweeps.

Every process runs the same program on the same inputs (SPMD). The episode batches of
:func:`diffscale.rollout.run_batch` are sharded over the *global* device mesh (every device of every
process); each process feeds only its own devices (the episodes are sampled from the seed on every
process, nothing is sent) and every process gets the whole result back (gathered over the collectives:
gloo on CPU, NCCL on GPU). So every process holds the same host state, and only process 0 touches the
run folder: it claims it, reads its caches (:func:`cached` shares what it read) and writes the outputs.

Set up with three values, from the flags of :func:`add_arguments` or, where a flag is absent, from the
environment: ``JAX_COORDINATOR_ADDRESS`` (JAX's own), ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``.
Without any of them the job is one process, as before.

    python sweeps/monte_carlo.py ... --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 0   # host A
    python sweeps/monte_carlo.py ... --coordinator 10.0.0.1:1234 --num-processes 2 --process-id 1   # host B
"""
from __future__ import annotations

import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import ConfigError
from .outputs import RunFolder

ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
       "process_id": "JAX_PROCESS_ID"}
FLAGS = {"coordinator": "--coordinator", "num_processes": "--num-processes", "process_id": "--process-id"}


@dataclass(frozen=True)
class Cluster:
    coordinator: str          # HOST:PORT of process 0's coordinator service
    num_processes: int
    process_id: int


def add_arguments(parser) -> None:
    """``--coordinator HOST:PORT --num-processes N --process-id I`` (all three, or none: one process)."""
    g = parser.add_argument_group("several processes (jax.distributed; diffscale.distributed)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help=f"process 0's address and a free port, the same for every process (default: ${ENV['coordinator']}, "
                        "else one process)")
    g.add_argument("--num-processes", default=None, metavar="N",
                   help=f"number of processes of the job (default: ${ENV['num_processes']})")
    g.add_argument("--process-id", default=None, metavar="I",
                   help=f"this process, 0..N-1; process 0 writes --out (default: ${ENV['process_id']})")


def _int(name: str, text: str, src: str, lo: int, hi: int | None = None) -> int:
    try:
        v = int(str(text).strip())
    except ValueError:
        raise ConfigError(f"{src} = {text}: expected an integer") from None
    if v < lo or (hi is not None and v > hi):
        raise ConfigError(f"{src} = {text}: expected {lo}..{hi}" if hi is not None else
                          f"{src} = {text}: expected >= {lo}")
    return v


def resolve(args=None, environ=None) -> Cluster | None:
    """The cluster named by the flags (``args``: argparse namespace of :func:`add_arguments`) and the
    environment, or None for one process. Raises :class:`ConfigError` (one line) on a bad or partial set."""
    environ = os.environ if environ is None else environ
    got, src = {}, {}
    for k in ENV:
        v = getattr(args, k, None) if args is not None else None
        if v is not None:
            got[k], src[k] = v, FLAGS[k]
        elif environ.get(ENV[k], "") != "":
            got[k], src[k] = environ[ENV[k]], ENV[k]
    if not got:
        return None
    missing = [f"{FLAGS[k]} (or ${ENV[k]})" for k in ENV if k not in got]
    if missing:
        have = ", ".join(f"{src[k]} = {got[k]}" for k in got)
        raise ConfigError(f"{have}: several processes also need {' and '.join(missing)}")
    n = _int("num_processes", got["num_processes"], src["num_processes"], 1)
    i = _int("process_id", got["process_id"], src["process_id"], 0, n - 1)
    addr = str(got["coordinator"]).strip()
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"{src['coordinator']} = {addr}: expected HOST:PORT with a port 1..65535")
    return Cluster(coordinator=addr, num_processes=n, process_id=i)


def initialize(cluster: Cluster | None, *, timeout_s: int = 120, heartbeat_s: int = 30,
               shutdown_s: int = 120) -> None:
    """``jax.distributed.initialize`` for ``cluster`` (nothing for None or one process). Call before any JAX
    computation. On CPU the cross-process collectives are gloo's (TCP). ``timeout_s``: how long to wait for
    every process to connect; ``heartbeat_s``: a process silent this long counts as dead and ends the job;
    ``shutdown_s``: how long a process that finished waits at exit for the others (a process that failed
    waits there too, while the others may be blocked in a collective: the job then ends after it)."""
    if cluster is None or cluster.num_processes == 1:
        return
    import jax
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, ValueError):       # a JAX without the option: its own default
        pass
    jax.distributed.initialize(coordinator_address=cluster.coordinator, num_processes=cluster.num_processes,
                               process_id=cluster.process_id, initialization_timeout=timeout_s,
                               heartbeat_timeout_seconds=heartbeat_s, shutdown_timeout_seconds=shutdown_s)


def process_count() -> int:
    """Processes of the job (1 when JAX was never imported: nothing can have initialized a cluster, and the
    refusals before any work must not need JAX, which a companion computer's install lacks)."""
    if "jax" not in sys.modules:
        return 1
    import jax
    return jax.process_count()


def is_writer() -> bool:
    """True on the process that owns the run folder (process 0; the only process of a one-process job)."""
    if "jax" not in sys.modules:
        return True
    import jax
    return jax.process_index() == 0


def default_devices() -> list:
    """The devices a batch is sharded over: every process's (the global mesh) when several processes
    run, else this process's own."""
    import jax
    return jax.devices() if jax.process_count() > 1 else jax.local_devices()


# --------------------------------------------------------------------------- host values, shared
def share(value: Any) -> Any:
    """Process 0's ``value`` (any picklable object) on every process, bit for bit (pickled, sent as bytes).
    One process: ``value`` itself. Every process must call it at the same point."""
    if process_count() == 1:
        return value
    from jax.experimental import multihost_utils as mh
    data = np.frombuffer(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL), np.uint8) if is_writer() \
        else np.zeros(0, np.uint8)
    n = int(mh.broadcast_one_to_all(np.asarray([data.size], np.int32))[0])
    buf = np.zeros(n, np.uint8)
    if is_writer():
        buf[:] = data
    got = np.asarray(mh.broadcast_one_to_all(buf)).astype(np.uint8)
    return value if is_writer() else pickle.loads(got.tobytes())


def cached(path: Path | None, load: Callable[[Path], Any], compute: Callable[[], Any],
           save: Callable[[Path, Any], None]) -> tuple[Any, bool]:
    """A result cached in ``path``: process 0 reads it if it exists and shares it; else every process
    computes it (together: ``compute`` may run sharded batches) and process 0 saves it.
    Returns ``(value, was_cached)``."""
    hit = share(path is not None and is_writer() and Path(path).exists())
    if hit:
        return share(load(path) if is_writer() else None), True
    value = compute()
    if path is not None and is_writer():
        save(path, value)
    return value, False


def check_same(what: str, text: str) -> None:
    """Refuse (:class:`ConfigError` on every process) unless ``text`` (e.g. a config hash) is the same on every
    process: processes with other inputs or other code would compute another job's shards."""
    if process_count() == 1:
        return
    import hashlib
    from jax.experimental import multihost_utils as mh
    mine = np.frombuffer(hashlib.sha256(text.encode()).digest(), np.uint8)
    rows = np.asarray(mh.process_allgather(mine)).reshape(process_count(), -1)
    bad = [i for i in range(len(rows)) if not np.array_equal(rows[i], rows[0])]
    if bad:
        raise ConfigError(f"{what}: process{'es' if len(bad) > 1 else ''} {', '.join(map(str, bad))} "
                          f"differ{'' if len(bad) > 1 else 's'} from process 0; every process needs the same "
                          "arguments, input files and code")


def claim(out, kind: str, config: dict, *, mirror: str | None = None, **kw):
    """:func:`diffscale.outputs.claim` for a job of one or several processes.

    Every process checks that it has process 0's inputs and code (:func:`check_same`); process 0 claims
    ``out`` and shares the outcome: a refusal is raised on every process, else the other processes get a
    stand-in :class:`~diffscale.outputs.RunFolder` (same ``run_key``, no lock) whose ``path`` is ``out``,
    which they must not write, or, with ``mirror="state"``, a private scratch folder holding a copy of
    process 0's ``out/state/`` (for code that reads and writes its folder on every process, e.g. the tuning
    job's checkpoints; the copy is deleted on release)."""
    from . import outputs
    from .io import config_hash
    if process_count() == 1:
        return outputs.claim(out, kind, config, **kw)
    check_same("the run's inputs and code", config_hash({"config": config, "code": outputs.code_key(
        outputs.code_fingerprint())}))
    rf, err = None, None
    if is_writer():
        try:
            rf = outputs.claim(out, kind, config, **kw)
        except outputs.OutputError as e:
            err = str(e)
    if is_writer():
        mine = {"error": err} if err is not None else {
            "error": None, "run_key": rf.run_key, "config_hash": rf.config_hash, "code": rf.code,
            "resumed": rf.resumed, "manifest": rf.manifest,
            "state": _pack(Path(out) / "state") if mirror == "state" else None}
    got = share(mine if is_writer() else None)
    if got["error"] is not None:
        raise outputs.OutputError(got["error"])
    if is_writer():
        return rf
    path = Path(out)
    if mirror == "state":
        import tempfile
        path = Path(tempfile.mkdtemp(prefix=f"diffscale-process{_index()}-"))
        _unpack(got["state"], path / "state")
    return _Mirror(path=path, kind=kind, config_hash=got["config_hash"], run_key=got["run_key"], code=got["code"],
                   resumed=got["resumed"], manifest=got["manifest"], scratch=mirror == "state")


def _index() -> int:
    import jax
    return jax.process_index()


def _pack(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*")) if p.is_file()} if folder.is_dir() else {}


def _unpack(files: dict, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (folder / name).write_bytes(data)


@dataclass
class _Mirror(RunFolder):
    """A non-writer process's stand-in for the claimed run folder (see :func:`claim`): no lock; a scratch
    folder is deleted on release."""
    scratch: bool = False

    def release(self) -> None:
        if self.scratch and self.path.exists():
            import shutil
            shutil.rmtree(self.path, ignore_errors=True)
