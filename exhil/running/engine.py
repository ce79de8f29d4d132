"""Where the closed-loop runs of a campaign or a tuning go: Dask distributed.

    with Engine(workers=None) as engine:                 # an embedded LocalCluster, one process per core
        for result in engine.map_ordered(fn, jobs): ...  # in submission order (tune: decisions stay
                                                          #   independent of timing)
        for done in engine.stream(fn, jobs, names): ...  # as they complete (campaigns: rows stream out)
    Engine(scheduler="tcp://HOST:8786")                   # a cluster: `dask scheduler`, `dask worker tcp://...`

The embedded cluster runs worker processes of one thread each (the plant model and the control laws
hold the GIL), its scheduler on a free port (several of them may run on one machine). A worker that dies has its
task run again on another: a job must be a pure function of its arguments, which every closed-loop
run here is (seeded, simulated time). A task whose workers died `distributed.scheduler.allowed-failures`
(3) times comes back as `Done(lost=True)`. `workers_lost()` says which workers left the cluster since
the last `stream` started (from the scheduler's own events) and which of its jobs each was running.

A job carries what it needs: scenarios travel as their parsed content (`shipped_scenario`), not as a
path on this machine, and a worker writes them to a file of its own (`scenario_file`).
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

from exhil_lib.errors import UserError


@dataclass
class Done:
    """One finished job of Engine.stream: its name, and its result or what went wrong."""

    name: object
    result: object = None
    error: BaseException | None = None
    lost: bool = False          # the engine lost it (its workers died), not the job's own error


class Engine:
    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        self.scheduler = scheduler
        self.workers = workers
        self.cluster = None
        self.client = None
        self._since = None          # the scheduler's clock when the last stream started
        self._names: dict = {}      # task key -> job name, of the last stream

    # ------------------------------------------------------------------ life
    def start(self) -> "Engine":
        from dask.distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.WARNING)   # not a line per worker start and stop
        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout=20)
            except (OSError, TimeoutError) as exc:
                raise UserError(f"no Dask scheduler answers at {self.scheduler} ({exc}); start one with "
                                f"`dask scheduler` and workers with `dask worker {self.scheduler}`") from None
            return self
        n = int(self.workers or os.cpu_count() or 1)
        if n < 1:
            raise UserError(f"workers must be at least 1, not {n}")
        self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                    dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
        self.client = Client(self.cluster)
        return self

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def __enter__(self) -> "Engine":
        return self.start() if self.client is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ facts
    def worker_count(self) -> int:
        return len(self.client.scheduler_info()["workers"])

    def worker_pids(self) -> dict:
        """{worker address: its process id} (the embedded cluster: processes of this machine)."""
        return self.client.run(os.getpid)

    def wait_for_workers(self, n: int, timeout: float = 60.0) -> None:
        self.client.wait_for_workers(n, timeout=timeout)

    def on_every_worker(self, fn, *args):
        """fn(*args) on every worker now, all at once; {worker address: result}."""
        return self.client.run(fn, *args)

    def quiet_node_logs(self) -> None:
        """The nodes' warnings (a latched fault, an aborted cycle) are not printed by the workers, those
        started later included: a campaign's rows carry them, and hundreds of them would bury its progress."""
        from distributed.diagnostics.plugin import WorkerPlugin

        class QuietNodeLogs(WorkerPlugin):
            name = "exhil-quiet-node-logs"

            def setup(self, worker):
                for name in ("exhil", "gateway", "plant_server", "ecu_sim"):
                    logging.getLogger(name).setLevel(logging.ERROR)

        self.client.register_plugin(QuietNodeLogs())

    def workers_lost(self) -> list[dict]:
        """Workers that left the cluster since the last `stream` started, from the scheduler's events:
        [{"worker": address, "at": scheduler time (s since the epoch), "expected": bool (retired on
        purpose, not died), "running": [names of that stream's jobs it was running]}]. Their jobs were
        (or are being) run again on other workers."""
        if self._since is None:
            return []
        out = []
        for at, msg in self.client.get_events("all"):
            if at >= self._since and isinstance(msg, dict) and msg.get("action") == "remove-worker":
                keys = msg.get("processing-tasks") or ()
                out.append({"worker": msg.get("worker"), "at": at, "expected": bool(msg.get("expected")),
                            "running": sorted((self._names[k] for k in keys if k in self._names), key=str)})
        return out

    # ------------------------------------------------------------------ work
    def map_ordered(self, fn, jobs):
        """fn(job) for every job, spread over the workers; the results in the order of `jobs`."""
        jobs = list(jobs)
        if not jobs:
            return
        futures = self.client.map(fn, jobs, pure=False)
        try:
            for f in futures:
                yield f.result()
        finally:
            self.client.cancel(futures)

    def stream(self, fn, jobs, names):
        """fn(job) for every job; yields a Done per job as it completes, in whatever order that is."""
        from dask.distributed import as_completed
        from distributed.scheduler import KilledWorker

        import time

        token = uuid.uuid4().hex[:8]
        futures = {}
        self._since = self.client.run_on_scheduler(time.time)
        self._names = {}
        for job, name in zip(jobs, names):
            f = self.client.submit(fn, job, key=f"{fn.__name__}-{name}-{token}", pure=False)
            futures[f.key] = (f, name)
            self._names[f.key] = name
        try:
            for f in as_completed([f for f, _ in futures.values()]):
                _, name = futures.pop(f.key)
                if f.status == "finished":
                    done = Done(name, result=f.result())
                else:
                    exc = f.exception() if f.status == "error" else None
                    done = Done(name, error=exc, lost=exc is None or isinstance(exc, KilledWorker))
                f.release()
                yield done
        finally:
            if futures:
                self.client.cancel([f for f, _ in futures.values()])


# ---------------------------------------------------------------------------- data that travels with a job
def shipped_scenario(scenario) -> dict:
    """A scenario (name, path or parsed dict) as content a worker elsewhere can use: its base chain
    resolved, without the keys that name files on this machine."""
    from exhil_lib.scenario import load_scenario

    sc = scenario if isinstance(scenario, dict) else load_scenario(scenario)
    return {k: v for k, v in sc.items() if k not in ("source", "base")}


_FILES: dict[str, str] = {}


def scenario_file(scenario: dict, folder: str | Path | None = None) -> str:
    """The path of a file holding `scenario` (shipped_scenario's content) on this machine.

    Without `folder`: in a shared temporary folder, written once per content (named by its hash, kept
    for the next job with the same content: a tuning's 200 runs share one), atomically, so that workers
    sharing the folder never read half a file. With `folder`: written there (the caller removes it)."""
    from exhil.running.toml_writer import toml_dumps

    text = toml_dumps(scenario)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(scenario.get("name", "scenario")))
    if folder is not None:
        target = Path(folder) / f"{name}-{digest}.toml"
        target.write_text(text)
        return str(target)
    path = _FILES.get(digest)
    if path is not None and os.path.exists(path):
        return path
    folder = Path(tempfile.gettempdir()) / f"exhil-scenarios-{os.getuid()}"
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{name}-{digest}.toml"
    if not target.exists():
        tmp = folder / f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}"
        tmp.write_text(text)
        tmp.replace(target)
    _FILES[digest] = str(target)
    return str(target)
