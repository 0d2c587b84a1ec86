"""Worker pools that end with their command: signals, a dying main process, a clean stop.

Used by every command that runs worker processes (``qdp collect``, ``qdp eval``, ``qdp
eval-hierarchy``, ``qdp collect-states``): :class:`StopOnSignals` turns SIGTERM and SIGINT into
:class:`Stopped` in the main process (never inside a commit), :func:`end_pool` terminates the
workers, and :func:`worker_init` makes each worker leave SIGINT to the main process and exit as
soon as the main process is gone, however it ended. The CLI exits ``128 + signal`` (143, 130).

:func:`executor` is :func:`worker_pool` with a second back-end: ``ray=ADDRESS`` runs the same
tasks on a Ray cluster (:func:`ray_pool`: one actor per worker, each running the initializer
once), with the same ``submit`` returning :class:`concurrent.futures.Future` objects, so a
command's loop (``wait``/``as_completed``, results committed in the main process inside
``with stop.commit():``) is the same for both. Ray is an optional extra (``pip install
'qdp[ray]'``), imported only when asked for.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time


def worker_init(main_pid: int, init=None, *initargs) -> None:
    """Workers leave SIGINT to the main process (a Ctrl-C reaches the whole process group) and
    exit as soon as the main process is gone, however it ended (even by a SIGKILL of it alone:
    the workers hold the forkserver's liveness pipe open, so nothing else would end them)."""
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        try:
            import select

            fd = os.pidfd_open(main_pid)
            select.select([fd], [], [])  # readable when the process exits
        except ProcessLookupError:
            pass
        except (OSError, AttributeError):  # no pidfd: poll
            while True:
                time.sleep(1.0)
                try:
                    os.kill(main_pid, 0)
                except ProcessLookupError:
                    break
                except PermissionError:
                    pass
        os._exit(1)

    threading.Thread(target=watch, name="qdp-main-watch", daemon=True).start()
    if init is not None:  # the pool's own initializer
        init(*initargs)




class Stopped(KeyboardInterrupt):
    """A command was stopped by SIGTERM or SIGINT; what it committed stays committed."""

    def __init__(self, signum: int, message: str = ""):
        super().__init__(message or f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


class StopOnSignals:
    """SIGTERM and SIGINT raise :class:`Stopped` in the main thread, but never inside a commit:
    one that arrives during :meth:`commit` is raised when the commit is done."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.pending: int | None = None
        self.committing = False
        self.saved: dict = {}

    def _handler(self, signum, frame):
        if self.committing:
            self.pending = signum
        else:
            raise Stopped(signum)

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self.saved[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self.saved.items():
            signal.signal(s, h)
        return False

    @contextlib.contextmanager
    def commit(self):
        self.committing = True
        try:
            yield
        finally:
            self.committing = False
        if self.pending is not None:
            raise Stopped(self.pending)


def end_pool(pool) -> None:
    """Terminate the workers now (the episodes in flight are lost; nothing committed is)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)
    # the executor's manager thread sees its workers gone and ends; wait for it so that nothing
    # of the pool is left for the interpreter's exit handlers
    pool.shutdown(wait=True, cancel_futures=True)



@contextlib.contextmanager
def worker_pool(workers: int, initializer=None, initargs: tuple = (), what: str = ""):
    """``with worker_pool(n) as (pool, stop):`` a forkserver ``ProcessPoolExecutor`` of ``n``
    workers (each through :func:`worker_init`, then ``initializer(*initargs)``) that ends with the
    command: SIGTERM or SIGINT in the main thread raises :class:`Stopped` (deferred while the
    body is inside ``with stop.commit():``), and any exception terminates the workers at once.
    ``what`` ends the :class:`Stopped` message (e.g. how to resume)."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    stop = StopOnSignals()
    pool = ProcessPoolExecutor(max(1, int(workers)), mp_context=get_context("forkserver"), initializer=worker_init,
                               initargs=(os.getpid(), initializer, *initargs))
    try:
        with stop:
            yield pool, stop
    except Stopped as e:
        end_pool(pool)
        raise Stopped(e.signum, f"stopped by {signal.Signals(e.signum).name}" + (f": {what}" if what else "")) from None
    except BaseException:
        end_pool(pool)
        raise
    pool.shutdown(wait=True)


RAY_MISSING = "--ray needs Ray, an optional extra: pip install 'qdp[ray]' (ray==2.61.0)"


def _import_ray():
    """Ray, or a RuntimeError that says how to install it (the CLI's exit 2 with that message)."""
    try:
        import ray
    except ImportError as e:  # ModuleNotFoundError, or a broken install
        raise RuntimeError(f"{RAY_MISSING}; {e}") from e
    return ray


def parse_ray_address(address: str) -> tuple[str | None, int | None]:
    """``--ray`` as ``ray.init`` wants it: ``auto`` (a running cluster: ``ray start --head`` on
    this node, or ``$RAY_ADDRESS``), ``HOST:PORT`` or ``ray://HOST:PORT`` (a cluster's head), or
    ``local`` / ``local:N`` (start a local instance, of N CPUs) -> ``(address, num_cpus)``."""
    a = str(address).strip()
    if a == "local" or a.startswith("local:"):
        n = a.partition(":")[2]
        if n and not (n.isdigit() and int(n) >= 1):
            raise ValueError(f"--ray {address!r}: local:N needs a number of CPUs N >= 1")
        return None, int(n) if n else None
    if not a:
        raise ValueError("--ray needs an address: auto, HOST:PORT, ray://HOST:PORT or local:N")
    return a, None


def check_ray_address(address: str | None) -> None:
    """A bad ``--ray`` value fails when the configuration is built (without importing Ray)."""
    if address is not None:
        parse_ray_address(address)


class _RayActor:
    """One Ray worker: the command's initializer once, then its tasks (body of the Ray actor)."""

    def __init__(self, cwd: str, initializer=None, initargs: tuple = ()):
        # threads: Ray sets OMP_NUM_THREADS to the actor's one CPU; the tasks that use torch set theirs
        if os.path.isdir(cwd):  # relative paths (checkpoints/, data/) mean what they mean on the driver
            os.chdir(cwd)
        if initializer is not None:
            initializer(*initargs)

    def run(self, fn, args):
        return fn(*args)


class RayPool:
    """``submit(fn, *args)`` like an executor's, on Ray actors: each task goes to the next idle
    actor (a dispatcher thread waits on the running ones with ``ray.wait``), so long and short
    tasks balance as in the process pool; the returned futures are plain
    :class:`concurrent.futures.Future` objects, done when the task's result has been fetched."""

    def __init__(self, ray, actors: list):
        import threading

        self.ray = ray
        self.actors = list(actors)
        self.idle = list(actors)
        self.pending: list = []
        self.running: dict = {}
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.closed = False
        self.thread = threading.Thread(target=self._loop, name="qdp-ray-dispatch", daemon=True)
        self.thread.start()

    def submit(self, fn, *args):
        from concurrent.futures import Future

        if self.closed:
            raise RuntimeError("submit on a closed Ray pool")
        fut = Future()
        with self.lock:
            self.pending.append((fut, fn, args))
        self.wake.set()
        return fut

    def _dispatch(self) -> None:
        with self.lock:
            while self.idle and self.pending:
                fut, fn, args = self.pending.pop(0)
                if not fut.set_running_or_notify_cancel():
                    continue
                actor = self.idle.pop(0)
                self.running[actor.run.remote(fn, args)] = (actor, fut)

    def _loop(self) -> None:
        ray = self.ray
        while not self.closed:
            try:
                self._dispatch()
                refs = list(self.running)
                if not refs:
                    self.wake.wait(0.2)
                    self.wake.clear()
                    continue
                ready, _ = ray.wait(refs, num_returns=1, timeout=0.2)
                for ref in ready:
                    actor, fut = self.running.pop(ref)
                    try:
                        value = ray.get(ref)
                    except BaseException as e:  # the task's error (a RayTaskError that is also its type)
                        fut.set_exception(e)
                    else:
                        fut.set_result(value)
                    with self.lock:
                        self.idle.append(actor)
            except BaseException as e:  # Ray itself failed (the cluster went away): fail what waits
                if self.closed:
                    return
                with self.lock:
                    waiting = [f for _, f in self.running.values()] + [f for f, _, _ in self.pending]
                    self.running.clear()
                    self.pending.clear()
                for f in waiting:
                    if not f.done():
                        f.set_exception(e)
                time.sleep(0.2)

    def close(self) -> None:
        """Stop dispatching, cancel what has not started and kill the actors (the tasks in flight are lost)."""
        self.closed = True
        self.wake.set()
        self.thread.join(timeout=5)
        with self.lock:
            for f, _, _ in self.pending:
                f.cancel()
            for _, f in self.running.values():
                f.cancel()
            self.pending.clear()
            self.running.clear()
        for a in self.actors:
            with contextlib.suppress(Exception):
                self.ray.kill(a)


@contextlib.contextmanager
def ray_pool(workers: int, initializer=None, initargs: tuple = (), address: str = "auto"):
    """``with ray_pool(n, init, args, address) as pool:`` ``n`` Ray actors (one CPU each; at most
    the cluster's CPUs), each running ``initializer(*initargs)`` once; ``pool.submit(fn, *args)``.

    ``address``: see :func:`parse_ray_address`. A Ray already initialised in this process (a
    test's, a notebook's) is used as it is; an instance this call started is shut down at the end.
    The functions and arguments go to the actors pickled by reference: every node needs the same
    qdp (and Python packages) importable, and the same relative data paths under the driver's
    working directory (or a ``runtime_env`` given to ``ray start`` / ``$RAY_RUNTIME_ENV``). Any
    exception (a :class:`Stopped` too) kills the actors at once."""
    import sys

    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        addr, cpus = parse_ray_address(address)
        import logging

        kw = {"include_dashboard": False, "num_cpus": cpus or max(1, int(workers))} if addr is None else {}
        saved = {s: signal.getsignal(s) for s in StopOnSignals.SIGNALS}
        try:
            ray.init(address=addr, logging_level=logging.WARNING, log_to_driver=True, **kw)
        finally:  # ray.init sets a SIGTERM handler of its own (sys.exit): the command's stays in force
            import threading

            if threading.current_thread() is threading.main_thread():
                for s, h in saved.items():
                    if h is not None:
                        signal.signal(s, h)
        started = True
    pool = None
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        n = max(1, int(workers))
        if cpus and n > cpus:
            print(f"qdp: {n} workers asked for, the Ray cluster has {cpus} CPUs: using {cpus} actors",
                  file=sys.stderr)
            n = cpus
        Actor = ray.remote(num_cpus=1)(_RayActor)
        pool = RayPool(ray, [Actor.remote(os.getcwd(), initializer, tuple(initargs)) for _ in range(n)])
        yield pool
    finally:
        if pool is not None:
            pool.close()
        if started:
            ray.shutdown()


@contextlib.contextmanager
def executor(workers: int, initializer=None, initargs: tuple = (), what: str = "", ray: str | None = None):
    """``with executor(n, init, args, what, ray) as (pool, stop):`` :func:`worker_pool` when
    ``ray`` is None, else the same on Ray (:func:`ray_pool` at address ``ray``) with the same
    signal protocol: SIGTERM or SIGINT raise :class:`Stopped` (deferred inside ``stop.commit()``),
    any exception ends the workers (here: kills the actors)."""
    if ray is None:
        with worker_pool(workers, initializer, initargs, what=what) as both:
            yield both
        return
    stop = StopOnSignals()
    try:
        with ray_pool(workers, initializer, initargs, address=ray) as pool:
            with stop:
                yield pool, stop
    except Stopped as e:
        raise Stopped(e.signum, f"stopped by {signal.Signals(e.signum).name}" + (f": {what}" if what else "")) from None


__all__ = ["RAY_MISSING", "RayPool", "StopOnSignals", "Stopped", "check_ray_address", "end_pool", "executor",
           "parse_ray_address", "ray_pool", "worker_init", "worker_pool"]
