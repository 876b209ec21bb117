"""Ray: evaluation and experiments on a cluster (``--ray [ADDRESS]``), the optional extra
``marl-harvest[ray]`` (``ray==2.61.0``: Ray core only).

The work of a command is cut into tasks small enough to balance (one method on one chunk of
instances; pareto: one scenario, method, budget and chunk), each run with one thread, with
the same seeds and per-instance budgets as a local run, so deterministic methods give the
same results bit for bit and timed ones the same budgets.

* **Where.** ``--ray`` alone starts a local Ray with every CPU of this machine; ``--ray auto``
  joins the cluster that ``ray start`` made; ``--ray HOST:PORT`` a given head. Without
  ``--ray`` nothing here is imported and Ray is not needed.
* **What is sent.** Each task carries its instances (a few KiB) and the method's name. A
  policy file is read once by the driver, put in Ray's object store, and written by a worker
  that lacks it (or holds another file under that path) to a temporary file named by its
  SHA-256. Every node needs the project itself installed (the same version: checked first).
* **Failures.** A worker that dies has its tasks retried (Ray's ``max_retries``); a task that
  raises stops the job with one line naming its method and instances. Each finished task's
  result is written atomically to the job's folder (``--resume DIR``: JSON, no code), and a
  rerun with the same ``--resume DIR`` skips them; a folder of another job is refused.
* **Progress.** One bar for the whole job, in instances solved.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marl_harvest.atomic import atomic_text
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_TEXT_BYTES, load_json

RAY_PIN = "ray==2.61.0"
#: ``--ray`` alone (or ``--ray local``): a Ray started here, on this machine's CPUs.
LOCAL = "local"
#: Retries of a task whose worker died (a task that raises is not retried: it would again).
MAX_RETRIES = 3
#: Seconds to wait for a TCP answer from a named head before calling it unreachable.
CONNECT_TIMEOUT = 3.0
JOB_FILE = "job.json"


@dataclass(frozen=True)
class Task:
    """One unit of work: ``key`` (its file name in the job folder), what it is for people, how
    many instances it solves (the progress bar's unit), and the arguments of the job's
    function."""

    key: str
    what: str
    size: int
    args: tuple


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise HarvestError(
            f"--ray needs Ray, which is not installed: pip install 'marl-harvest[ray]' ({RAY_PIN})"
        ) from None
    return ray


def _reachable(address: str) -> None:
    host, _, port = address.rpartition(":")
    shown = repr(address) if len(address) <= 80 else repr(address[:77] + "...")
    if not host or not port.isdigit() or not 0 < int(port) < 65536 or len(host) > 253:
        raise HarvestError(f"--ray {shown}: expected local, auto, or HOST:PORT of a Ray head")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT):
            pass
    except (OSError, UnicodeError, ValueError) as e:
        why = getattr(e, "strerror", None) or str(e)[:80]
        raise HarvestError(
            f"--ray {shown}: nothing answers there ({why}); start a head with `ray start "
            "--head` and pass its address, or --ray auto on a node of the cluster"
        ) from None


def connect(address: str | None, num_cpus: int | None = None, package: str = "marl_harvest") -> Any:
    """Start or join Ray (module doc) and check that its workers run this project's version;
    returns the ``ray`` module (:func:`disconnect` ends it). A Ray this process already runs
    is used as it is when no address is given. ``package``: what the workers must import
    (tests name a missing one to see the error)."""
    ray = _ray()
    global _STARTED, _ADDRESS
    if ray.is_initialized() and num_cpus is None and package == "marl_harvest":
        if not _STARTED and address in (None, LOCAL):
            return ray  # this process's own Ray (an API user, a benchmark): use it, leave it up
        if _STARTED and address == _ADDRESS:
            return ray  # the one this job started for an earlier part
    if ray.is_initialized():
        ray.shutdown()
    if address not in (None, LOCAL, "auto"):
        _reachable(address)
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False}  # fmt: skip
    try:
        if address in (None, LOCAL):
            ray.init(num_cpus=num_cpus, **kwargs)
        else:
            with _quiet_stderr():  # Ray's C++ warnings while it retries a head that is not one
                ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise HarvestError(f"--ray {address}: could not join the cluster: {first}") from None
    import marl_harvest

    here = str(marl_harvest.__version__)

    _STARTED, _ADDRESS = True, address
    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    try:
        there = ray.get(probe.remote(package), timeout=120)
    except Exception as e:  # a worker that cannot import the project, or never starts
        disconnect(ray)
        first = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise HarvestError(
            f"--ray: the cluster's workers cannot run {package} ({first}); install the project "
            "on every node (pip install 'marl-harvest[ray]')"
        ) from None
    if package == "marl_harvest" and there != here:
        disconnect(ray)
        raise HarvestError(f"--ray: the cluster runs marl-harvest {there}, this is {here}; "
                           "install the same version on every node")  # fmt: skip
    return ray


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 to a temporary file for the block (what C++ code prints as well), so
    a failure is the one line the caller raises; written back if the block succeeds."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        ok = False
        try:
            yield
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if ok:
                held.seek(0)
                sys.stderr.write(held.read().decode(errors="replace")[-4000:])


def disconnect(ray: Any) -> None:
    """Shut down the Ray that :func:`connect` started (not one the process had already)."""
    global _STARTED
    if _STARTED:
        ray.shutdown()
        _STARTED = False


#: Whether :func:`connect` started (or joined) the Ray this process runs, and at which address.
_STARTED = False
_ADDRESS: str | None = None


def _probe(package: str) -> str:
    import importlib

    mod = importlib.import_module(package)
    return str(getattr(mod, "__version__", "?"))


# ----------------------------------------------------------------------------- policy files


def file_digest(path: str) -> str:
    """The SHA-256 of a file (what identifies a shipped policy, and a job's policies)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def ship_file(ray: Any, path: str) -> tuple[str, str, Any]:
    """(path, sha256, object ref of its bytes): a file a worker may need (a policy)."""
    data = Path(path).read_bytes()
    return path, hashlib.sha256(data).hexdigest(), ray.put(data)


def local_copy(shipped: tuple[str, str, Any]) -> str:
    """On a worker: the shipped file's path there, written from the object store to a temp
    file named by its hash where this node lacks it or holds other bytes under that path."""
    path, digest, ref = shipped
    p = Path(path)
    try:
        if p.is_file() and hashlib.sha256(p.read_bytes()).hexdigest() == digest:
            return path
    except OSError:
        pass
    import ray

    out = Path(tempfile.gettempdir()) / "marl_harvest_shipped" / f"{digest}{p.suffix}"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}")
        tmp.write_bytes(ray.get(ref))
        os.replace(tmp, out)  # whole or absent, whoever writes it first
    return str(out)


# ----------------------------------------------------------------------------- running


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    """Run on a worker: one thread, then the job's function."""
    import torch

    torch.set_num_threads(1)
    return fn(*args)


class JobFolder:
    """The job's folder of finished tasks (``--resume DIR``): ``job.json`` says which job it
    is; each task's result is ``<key>.json``, written atomically."""

    def __init__(self, folder: str | Path, job: dict[str, Any]) -> None:
        self.dir = Path(folder)
        if self.dir.exists() and not self.dir.is_dir():
            raise HarvestError(f"--resume {folder}: not a folder")
        self.dir.mkdir(parents=True, exist_ok=True)
        mine = self.dir / JOB_FILE
        if mine.exists():
            have = load_json(mine, "a job file", limit=MAX_TEXT_BYTES)
            if have != json.loads(json.dumps(job)):
                raise HarvestError(f"--resume {folder}: the folder holds another job's results "
                                   f"(its {JOB_FILE} differs); use a new folder")  # fmt: skip
        else:
            atomic_text(mine, json.dumps(job, indent=1) + "\n")

    def verify(self, tasks: Sequence[Task], check: Callable[[Any, Task], str | None]) -> None:
        """Check every finished task's file before any work (one line naming a bad one)."""
        for t in tasks:
            got = self.done(t)
            why = check(got, t) if got is not None else None
            if why is not None:
                raise HarvestError(f"--resume {self.dir}: {t.key}.json: {why}; remove it to run "
                                   "that task again")  # fmt: skip

    def done(self, task: Task) -> Any | None:
        p = self.dir / f"{task.key}.json"
        if not p.is_file():
            return None
        return load_json(p, "a task result", limit=1 << 30)

    def save(self, task: Task, result: Any) -> None:
        atomic_text(self.dir / f"{task.key}.json", json.dumps(result) + "\n")


def run_tasks(
    ray: Any,
    fn: Callable[..., Any],
    tasks: Sequence[Task],
    folder: JobFolder | None,
    bar: Any,
    check: Callable[[Any, Task], str | None] | None = None,
) -> list[Any]:
    """Every task's JSON result, in order: from ``folder`` where done, else from Ray (one CPU
    each, retried where a worker dies); ``bar`` advances by each task's size. ``check(result,
    task)``: what is wrong with a result read back from the folder (None: nothing)."""
    results: list[Any] = [None] * len(tasks)
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_call)
    pending: dict[Any, int] = {}
    for i, t in enumerate(tasks):
        got = folder.done(t) if folder is not None else None
        why = check(got, t) if got is not None and check is not None else None
        if why is not None and folder is not None:
            raise HarvestError(f"--resume {folder.dir}: {t.key}.json: {why}; remove it to run "
                               "that task again")  # fmt: skip
        if got is not None:
            results[i] = got
            bar.update(t.size)
        else:
            pending[remote.remote(fn, t.args)] = i
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        i = pending.pop(ready[0])
        try:
            results[i] = ray.get(ready[0])
        except Exception as e:
            for ref in pending:
                ray.cancel(ref, force=True)
            lines = [x for x in str(e).strip().splitlines() if x.strip()]
            raise HarvestError(f"--ray: task {tasks[i].what} failed: "
                               f"{lines[-1] if lines else type(e).__name__}") from None  # fmt: skip
        if folder is not None:
            folder.save(tasks[i], results[i])
        bar.update(tasks[i].size)
    return results


def chunks(count: int, size: int) -> list[range]:
    """``range(count)`` cut into consecutive pieces of at most ``size``."""
    return [range(i, min(i + size, count)) for i in range(0, count, size)]
