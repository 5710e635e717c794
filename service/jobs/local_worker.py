"""The embedded worker: a process the app spawns (``multiprocessing`` spawn context) that loads the model once and
runs jobs from the database queue; and the supervisor that keeps it alive.

Spawn, not fork: the API process has threads (the event loop's pool) and may have touched CUDA, both of which make
forking unsafe. The worker exits within moments when its API process dies, mid-job included: a thread blocks on the
parent's sentinel (the read end of a pipe whose write end only the parent holds; the kernel closes it when the parent
dies, however it dies), gives the running job back to the queue without using up an attempt, and ends the process.
No signal is involved (``PR_SET_PDEATHSIG`` would fire when the parent *thread* that spawned the worker exits, and
the supervisor spawns from pool and maintenance threads). The supervisor (in the API process) restarts a dead worker
with back-off and immediately recovers the jobs it held (requeued while attempts remain), without waiting for their
leases to expire; and at start-up the API recovers the jobs of this host's workers whose processes are gone
(:meth:`JobStore.reclaim_dead_owners`), so a restarted API does not wait for its previous worker's leases either.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import threading
import time
import uuid
from typing import Any

from service.core.workers import WorkerRegistry, start_heartbeat
from service.errors import infra_fault
from service.jobs.execute import EngineFactory, EngineUnavailable, JobRunner
from service.jobs.store import JobStore
from service.settings import Settings

log = logging.getLogger("calibbev.service.worker")

MODEL_RETRY_SECONDS = 30.0


def load_and_report(runner: JobRunner, registry: WorkerRegistry) -> bool:
    """Load the model and record the outcome in the worker's row; True when loaded."""
    try:
        runner.load()
    except EngineUnavailable as exc:
        log.error("worker %s: %s", runner.worker_id, exc)
        registry.set_model(runner.worker_id, None, None, str(exc))
        return False
    info, card = runner.model_report()
    registry.set_model(runner.worker_id, info, card, None)
    return True


def worker_main(settings: Settings, worker_id: str, engine_factory: EngineFactory | None = None) -> None:
    """Entry point of the spawned worker process. SIGTERM asks it to stop: a running job is given back to the queue
    at its next batch boundary (no multiprocessing primitives: nothing to leak if the parent dies).
    ``engine_factory`` (picklable: it crosses the spawn) builds the engine here, in the worker."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if settings.worker_nice:
        # The worker shares the CPUs with the API process: inference at full priority makes poll latency follow
        # the model's batches (p99 in the hundreds of ms on 2 cores); niced, the scheduler serves the API first.
        os.nice(settings.worker_nice)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the whole group; the app stops us in order
    from service.db.database import Database

    db = Database(settings.db_url)
    registry = WorkerRegistry(db, stale_after_s=3 * settings.heartbeat_interval)
    registry.register(worker_id, "local", settings.device)
    runner = JobRunner(settings, db, engine_factory=engine_factory, worker_id=worker_id, stop_requested=stop.is_set)
    beat = start_heartbeat(registry, worker_id, lambda: runner.current_job, min(settings.heartbeat_interval, 2.0))
    parent = multiprocessing.parent_process()
    if parent is not None:
        watch_parent(parent.sentinel, lambda: _parent_gone(runner, registry, worker_id))
    ready = load_and_report(runner, registry)
    retry_at = time.monotonic() + MODEL_RETRY_SECONDS
    log.info("worker %s started (pid %d, model %s)", worker_id, os.getpid(), "loaded" if ready else "not loaded")
    try:
        while not stop.is_set():
            if parent is not None and not parent.is_alive():  # the watcher's backstop
                log.warning("worker %s: the API process is gone; exiting", worker_id)
                break
            if not runner.ready:
                if time.monotonic() >= retry_at:
                    load_and_report(runner, registry)
                    retry_at = time.monotonic() + MODEL_RETRY_SECONDS
                stop.wait(settings.poll_seconds)
                continue
            try:
                state = runner.run_next()
            except Exception as exc:  # the database went away, say: wait and try again
                if infra_fault(exc) is not None:
                    log.warning("worker %s: cannot claim jobs: %s", worker_id, exc)
                else:
                    log.exception("worker %s: claiming a job failed", worker_id)
                stop.wait(1.0)
                continue
            if state is None:
                stop.wait(settings.poll_seconds)
    finally:
        beat.set()
        try:
            registry.remove(worker_id)
        except Exception:  # exiting anyway
            pass
        db.dispose()


def watch_parent(sentinel: int, on_gone: Any) -> threading.Thread:
    """A daemon thread that waits for ``sentinel`` (the parent's death pipe) to become readable, then calls
    ``on_gone()``."""
    from multiprocessing.connection import wait

    def run() -> None:
        wait([sentinel])
        on_gone()

    t = threading.Thread(target=run, name="parent-watch", daemon=True)
    t.start()
    return t


def _parent_gone(runner: JobRunner, registry: WorkerRegistry, worker_id: str) -> None:
    """The API process died: hand the running job back (no attempt used: the worker was not at fault), leave the
    registry, and end the process now, mid-batch if need be. Bounded: after 5 s the process ends regardless."""
    log.warning("worker %s: the API process is gone; giving back job %s and exiting", worker_id, runner.current_job)

    def tidy() -> None:
        job = runner.current_job
        try:
            if job is not None:
                runner.store.release(job, worker_id, "the worker's API process died")
            registry.remove(worker_id)
        except Exception as exc:  # the lease expiry (or the next API's start-up reclaim) recovers it
            log.warning("worker %s: could not give back job %s: %s", worker_id, job, exc)

    t = threading.Thread(target=tidy, daemon=True)
    t.start()
    t.join(5.0)
    logging.shutdown()
    os._exit(0)


class LocalWorkerSupervisor:
    """Starts, watches and restarts the embedded worker process (all from the API process)."""

    def __init__(self, settings: Settings, store: JobStore, registry: WorkerRegistry,
                 engine_factory: EngineFactory | None = None, on_restart: Any = None) -> None:
        self.settings = settings
        self.engine_factory = engine_factory
        self.store = store
        self.registry = registry
        self.on_restart = on_restart
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self.worker_id: str | None = None
        self.restarts = 0
        self._next_start = 0.0
        self._backoff = 1.0
        self._stopping = False
        self._lock = threading.Lock()

    def start(self) -> None:
        with self._lock:
            self._spawn()

    def _spawn(self) -> None:
        self.worker_id = f"local-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._proc = self._ctx.Process(target=worker_main, args=(self.settings, self.worker_id, self.engine_factory),
                                       name="calibbev-worker", daemon=False)
        self._proc.start()
        self._started_at = time.monotonic()
        log.info("embedded worker started: pid %s (%s)", self._proc.pid, self.worker_id)

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def check(self) -> None:
        """Restart the worker if it died (with back-off), recovering the jobs it held. Called periodically."""
        with self._lock:
            if self._stopping or self._proc is None or self._proc.is_alive():
                if self._proc is not None and self._proc.is_alive() and time.monotonic() - self._started_at > 60:
                    self._backoff = 1.0  # it has been up a while: forget earlier crashes
                return
            now = time.monotonic()
            if self._next_start == 0.0:
                code = self._proc.exitcode
                dead = self.worker_id or "?"
                log.error("embedded worker %s died (exit code %s); recovering its jobs and restarting", dead, code)
                try:
                    self.store.release_owner(dead, f"the worker process died (exit code {code})")
                    self.registry.remove(dead)
                except Exception as exc:  # the lease expiry recovers them anyway
                    log.warning("could not recover the jobs of %s yet: %s", dead, exc)
                self._next_start = now + (self._backoff if now - self._started_at < 10 else 0.0)
                self._backoff = min(30.0, self._backoff * 2)
            if now >= self._next_start:
                self._next_start = 0.0
                self.restarts += 1
                if self.on_restart is not None:
                    self.on_restart()
                self._spawn()

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the worker to stop (a running job is given back to the queue between batches), then make sure."""
        with self._lock:
            self._stopping = True
            proc = self._proc
            if proc is None:
                return
            proc.terminate()  # SIGTERM: the worker stops between batches and gives its job back
            proc.join(timeout)
            if proc.is_alive():
                proc.kill()
                proc.join(3)
            if self.worker_id:
                try:
                    self.store.release_owner(self.worker_id, "the worker was stopped")
                    self.registry.remove(self.worker_id)
                except Exception:  # shutting down; leases recover the rest
                    pass


class Maintenance:
    """One background thread in the API process: watches the embedded worker, requeues jobs with expired leases and
    re-sends undelivered ones to Celery."""

    def __init__(self, settings: Settings, store: JobStore, dispatcher: Any, registry: WorkerRegistry,
                 supervisor: LocalWorkerSupervisor | None, uploads: Any = None, bind_guard: Any = None) -> None:
        self.settings = settings
        self.store = store
        self.dispatcher = dispatcher
        self.registry = registry
        self.supervisor = supervisor
        self.uploads = uploads
        self.bind_guard = bind_guard
        self._last_warning: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="calibbev-maintenance", daemon=True)
        self.last_sweep = 0.0

    def start(self) -> None:
        self._thread.start()

    def sweep(self) -> None:
        """Requeue expired leases and the jobs of dead local workers, and re-dispatch lost messages (also callable
        directly, e.g. in tests)."""
        self.store.requeue_expired()
        self.store.reclaim_dead_owners()
        self.dispatcher.sweep()
        self.last_sweep = time.monotonic()

    def _task(self, name: str, fn: Any) -> None:
        """Run one periodic task; a failure is logged (an infrastructure fault at most every 30 s, as a warning)."""
        try:
            fn()
        except Exception as exc:  # keep the loop alive whatever one task met
            if infra_fault(exc) is None:
                log.exception("maintenance: %s failed", name)
                return
            now = time.monotonic()
            if now - self._last_warning.get(name, -1e9) >= 30.0:
                self._last_warning[name] = now
                log.warning("maintenance: %s failed (%s); retrying", name, exc)

    def _run(self) -> None:
        s = self.settings
        start = time.monotonic()
        next_sweep = 0.0
        next_prune = start + 600
        next_beat = 0.0
        next_upload_sweep = start + min(30.0, s.upload_stale_seconds / 2)
        while not self._stop.wait(0.25):
            now = time.monotonic()
            if self.supervisor is not None:
                self._task("worker check", self.supervisor.check)
            if now >= next_sweep:
                self._task("lease sweep", self.sweep)
                next_sweep = now + s.reaper_seconds
            if self.uploads is not None and now >= next_beat:
                self._task("upload heartbeat", self.uploads.heartbeat)
                next_beat = now + s.upload_heartbeat_seconds
            if self.uploads is not None and now >= next_upload_sweep:
                self._task("upload sweep", self.uploads.sweep_stale)
                next_upload_sweep = now + min(30.0, s.upload_stale_seconds / 2)
            if self.bind_guard is not None and not self.bind_guard.checked and now - start > 1.0:
                self._task("bind check", self.bind_guard.check)
            if now >= next_prune:
                self._task("worker prune", self.registry.prune)
                next_prune = now + 600

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
