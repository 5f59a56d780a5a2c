"""Where a training session's tasks run: ``local`` (this machine: the coordinating process itself with one
job, else a pool of worker processes; the default, no Ray needed) or ``ray`` (a Ray cluster, or a Ray
instance started on this machine; Ray is imported only when chosen: ``pip install 'abshape[ray]'``).

A *task* is a module-level function ``job(messages, *args)`` that computes and sends what it produces
through ``messages.put(message)`` (or ``put_nowait``) as it goes. An executor only carries tasks and
their messages: it never touches the run store. The driver (:func:`abshape_cli.pipeline.scheduler.run_session`) is
the single writer: it records a stage only when its whole result has arrived, so workers on other
machines need neither the store nor a shared file system.

On Ray a task is a streaming generator: each message is an object in Ray's object store (a stage's
artifacts travel there), owned by the driver, so it survives the worker that made it. A task whose
worker dies is run again (``MAX_RETRIES``) and Ray replays its stream from where the driver had read
it; a job must therefore send the same messages in the same order on every run, which abshape's stage
computations do (seeded, bit for bit).

Nothing here imports torch: the CLI checks a user's ``--executor`` before it loads the stages layer.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import queue as queue_module
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing.managers import SyncManager
from typing import Any, Protocol

from abshape_cli.errors import AbshapeError

EXECUTORS = ("local", "ray")
RAY_ADDRESS_ENV = "RAY_ADDRESS"
INSTALL_RAY = "pip install 'abshape[ray]' (or, in a checkout, make install RAY=1)"
MAX_RETRIES = 3
"""How often Ray runs a task again whose worker died (a node lost, the process killed); a task that
raised an error is not retried: it would raise it again."""

Job = Callable[..., None]
OnMessage = Callable[[tuple], None]
OnDone = Callable[[int, BaseException | None], None]


@dataclass(frozen=True)
class Resources:
    """What one task asks the executor for (Ray schedules by it; the local pool runs one task per worker)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0

    @property
    def threads(self) -> int:
        """The torch threads a task uses: its CPUs."""
        return max(1, int(self.num_cpus))


class Executor(Protocol):
    slots: int
    """How many tasks run at once: the driver splits a request's seeds into at most this many batches."""

    def submit(self, job: Job, args: tuple, resources: Resources) -> int:
        """Start ``job(messages, *args)``; returns the task's handle."""

    def share(self, value: Any) -> Any:
        """``value`` made ready to go to many tasks: itself where every task pickles its arguments anyway
        (in-process, the local pool), a handle to one stored copy on Ray (:func:`shared` reads it)."""

    def poll(self, on_message: OnMessage, on_done: OnDone, timeout: float) -> None:
        """Wait up to ``timeout`` s for news, then hand every message that has arrived to ``on_message`` and
        each finished task to ``on_done(handle, error)`` (``None`` when it completed), after its messages."""

    def stop(self, on_message: OnMessage) -> None:
        """Ctrl-C: hand on the messages already here, then stop every task now."""

    def close(self) -> None:
        """The session ended normally: release the workers."""


@dataclass(frozen=True)
class Choice:
    """The executor a user chose, checked (Ray importable) but not started."""

    name: str = "local"
    address: str | None = None

    def start(self, jobs: int | None) -> Executor:
        """``jobs``: tasks at once (default: 1 locally; the cluster's CPUs on Ray)."""
        if self.name == "ray":
            return RayExecutor(self.address, jobs)
        if (jobs or 1) <= 1:
            return InlineExecutor()
        return PoolExecutor(jobs or 1)


def choose(name: str = "local", address: str | None = None) -> Choice:
    """Check a user's choice before anything is written: a known executor, Ray installed when it is
    asked for, an address only for Ray. ``address`` (or ``$RAY_ADDRESS``): a cluster to join; neither:
    a Ray instance started on this machine for the session."""
    if name not in EXECUTORS:
        raise AbshapeError(f"unknown executor '{name}'; choose one of: {', '.join(EXECUTORS)}")
    if name == "local":
        if address is not None:
            raise AbshapeError(f"--ray-address {address} is for --executor ray")
        return Choice()
    try:
        import ray  # noqa: F401
    except ImportError:
        raise AbshapeError(f"--executor ray needs Ray, which is not installed: {INSTALL_RAY}") from None
    return Choice("ray", address or os.environ.get(RAY_ADDRESS_ENV) or None)


# -- local: in this process, or a pool of worker processes --------------------------------------------

class _Direct:
    """A task's ``messages`` when it runs in the driver: each message is handled as it is sent."""

    def __init__(self, on_message: OnMessage) -> None:
        self.put = self.put_nowait = on_message


class InlineExecutor:
    """``local`` with one job: tasks run one after another in this process, no worker to start."""

    slots = 1

    def __init__(self) -> None:
        self._queue: deque[tuple[int, Job, tuple]] = deque()
        self._handles = 0

    def submit(self, job: Job, args: tuple, resources: Resources) -> int:
        self._handles += 1
        self._queue.append((self._handles, job, args))
        return self._handles

    def share(self, value: Any) -> Any:
        return value

    def poll(self, on_message: OnMessage, on_done: OnDone, timeout: float) -> None:
        if not self._queue:
            return
        handle, job, args = self._queue.popleft()
        try:
            job(_Direct(on_message), *args)
        except Exception as error:  # Ctrl-C (not an Exception) goes on to the driver
            on_done(handle, error)
            return
        on_done(handle, None)

    def stop(self, on_message: OnMessage) -> None:
        self._queue.clear()

    def close(self) -> None:
        return None


def ignore_interrupts() -> None:
    """In a worker process: Ctrl-C is the driver's to handle; it stops the workers itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


PR_SET_PDEATHSIG = 1
PARENT_POLL_S = 1.0
"""How often a worker checks that its driver still lives, where the kernel cannot tell it (not Linux)."""


def _exit_with_parent(parent: int) -> None:
    while True:
        if os.getppid() != parent:  # the driver died: this process was handed to init (or a subreaper)
            os._exit(1)
        time.sleep(PARENT_POLL_S)


def worker_init(parent: int, death_signal: bool = True) -> None:
    """In a worker process (a pool's worker, its manager): ignore Ctrl-C (the driver stops the workers
    itself), and die with the driver ``parent``, however it ends (``kill -9`` included), instead of computing
    on for no one. On Linux the kernel sends SIGKILL when the parent goes (``PR_SET_PDEATHSIG``, where
    ``death_signal``: the process was started from the driver's main thread, whose end is the driver's); a
    thread checks ``os.getppid()`` every second everywhere, which also covers a driver that died before this
    ran."""
    ignore_interrupts()
    if death_signal and sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl in this libc: the thread below still watches
            pass
    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=_exit_with_parent, args=(parent,), name="abshape-watch-driver", daemon=True).start()


def _terminate_as_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


class PoolExecutor:
    """``local`` with several jobs: spawned worker processes; messages come back through a manager queue.

    The workers (and the manager) end with the driver: a driver killed (``kill -9``) takes them with it
    (:func:`worker_init`), and while the pool runs, SIGTERM reaches the driver as Ctrl-C does (a
    ``KeyboardInterrupt``: the running stages are marked interrupted and the workers stopped)."""

    def __init__(self, jobs: int) -> None:
        self.slots = jobs
        context = multiprocessing.get_context("spawn")  # fork and torch's threads do not mix
        main = threading.current_thread() is threading.main_thread()
        init = (os.getpid(), main)
        self._manager = SyncManager(ctx=context)
        self._manager.start(worker_init, init)
        self._pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=worker_init, initargs=init)
        self._messages = self._manager.Queue()
        self._futures: dict[Future, int] = {}
        self._handles = 0
        self._sigterm: Any = None
        if main and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:  # a caller's own handler stays
            self._sigterm = signal.signal(signal.SIGTERM, _terminate_as_interrupt)

    def _restore_sigterm(self) -> None:
        if self._sigterm is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._sigterm)
            self._sigterm = None

    def submit(self, job: Job, args: tuple, resources: Resources) -> int:
        self._handles += 1
        self._futures[self._pool.submit(job, self._messages, *args)] = self._handles
        return self._handles

    def share(self, value: Any) -> Any:
        return value  # a pool pickles every task's arguments; on one machine that costs milliseconds

    def poll(self, on_message: OnMessage, on_done: OnDone, timeout: float) -> None:
        done = wait(self._futures, timeout=timeout, return_when=FIRST_COMPLETED).done if self._futures else set()
        self._drain(on_message)  # a finished task's messages were all queued before its future completed
        for future in done:
            on_done(self._futures.pop(future), future.exception())

    def _drain(self, on_message: OnMessage) -> None:
        while True:
            try:
                message = self._messages.get_nowait()
            except (queue_module.Empty, OSError, EOFError):  # empty, or the manager gone
                return
            on_message(message)

    def stop(self, on_message: OnMessage) -> None:
        self._drain(on_message)
        for process in list(getattr(self._pool, "_processes", {}).values()):  # no public API stops a busy worker
            process.terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._manager.shutdown()
        self._restore_sigterm()

    def close(self) -> None:
        self._pool.shutdown()
        self._manager.shutdown()
        self._restore_sigterm()


# -- Ray ----------------------------------------------------------------------------------------------

_END = ("end",)


class _Put:
    """A task's ``messages`` inside a Ray worker: a queue its generator yields from."""

    def __init__(self, messages: queue_module.SimpleQueue) -> None:
        self.put = self.put_nowait = messages.put


def stream(job: Job, args: tuple) -> Iterator[tuple]:
    """The Ray task around ``job``: it computes in a thread and this generator yields each message as it
    is sent (Ray stores each in its object store and streams it to the driver)."""
    messages: queue_module.SimpleQueue = queue_module.SimpleQueue()
    failure: list[BaseException] = []

    def run() -> None:
        try:
            job(_Put(messages), *args)
        except BaseException as error:  # raised below, in the task, so Ray reports it to the driver
            failure.append(error)
        finally:
            messages.put(_END)

    worker = threading.Thread(target=run, name="abshape-task", daemon=True)
    worker.start()
    while (message := messages.get()) is not _END:
        yield message
    worker.join()
    if failure:
        raise failure[0]


def code_env() -> dict:
    """The runtime environment of a session on a cluster: this checkout's abshape and run-store code go
    with it, so every worker runs (and stores stages under the id of) the driver's code version."""
    import abshape_cli
    import registry

    return {"py_modules": [abshape_cli, registry]}


class RayExecutor:
    """``ray``: each task a streaming Ray task with its :class:`Resources`; retried when its worker dies."""

    def __init__(self, address: str | None, jobs: int | None) -> None:
        import ray

        self._ray = ray
        self._owner = not ray.is_initialized()  # a script that started Ray itself keeps it
        if self._owner:
            quiet: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                     "logging_level": logging.WARNING}
            if address is None:  # a local instance for this session, even where a `ray start` one runs
                ray.init(address="local", num_cpus=jobs, **quiet)
            else:
                try:
                    ray.init(address=address, runtime_env=code_env(), **quiet)
                except (ConnectionError, ValueError) as error:
                    raise AbshapeError(f"cannot join the Ray cluster at {address}: {error}") from None
        self._notices_to_stderr()
        self.slots = jobs or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote = ray.remote(stream)
        self._tasks: dict[Any, int] = {}  # ObjectRefGenerator -> handle
        self._handles = 0

    def _notices_to_stderr(self) -> None:
        """Ray prints its raylet's notices (a worker died, its task is retried) on stdout, where abshape's
        answer goes (``--json``): they go to stderr instead. (Ray has no setting for it; this wraps the
        private function its notice thread calls, and leaves Ray as it is where that has changed.)"""
        from ray._private import worker

        printer = getattr(worker, "print_to_stdstream", None)
        if printer is None or getattr(printer, "abshape", False):
            return

        def to_stderr(data: dict, ignore_prefix: bool) -> None:
            printer({**data, "is_err": True}, ignore_prefix)

        to_stderr.abshape = True  # type: ignore[attr-defined]
        worker.print_to_stdstream = to_stderr

    def submit(self, job: Job, args: tuple, resources: Resources) -> int:
        self._handles += 1
        task = self._remote.options(num_cpus=resources.num_cpus, num_gpus=resources.num_gpus,
                                    max_retries=MAX_RETRIES, name=getattr(job, "__name__", "abshape-task"))
        self._tasks[task.remote(job, args)] = self._handles
        return self._handles

    def share(self, value: Any) -> Any:
        return self._ray.put(value)  # stored once on the cluster; each task carries only the reference

    def poll(self, on_message: OnMessage, on_done: OnDone, timeout: float) -> None:
        ray = self._ray
        if not self._tasks:
            return
        ray.wait(list(self._tasks), num_returns=1, timeout=timeout)  # returns at the first news
        ready, _ = ray.wait(list(self._tasks), num_returns=len(self._tasks), timeout=0)
        for generator in ready:
            self._read(generator, on_message, on_done)

    def _read(self, generator: Any, on_message: OnMessage, on_done: OnDone) -> None:
        """Everything ``generator`` has streamed so far; its end or its error last."""
        ray = self._ray
        while True:
            try:
                ref = next(generator)
            except StopIteration:
                on_done(self._tasks.pop(generator), None)
                return
            try:
                message = ray.get(ref)
            except Exception as error:  # the task raised (or its worker died MAX_RETRIES + 1 times)
                on_done(self._tasks.pop(generator), unwrap(error))
                return
            on_message(message)
            if not ray.wait([generator], timeout=0)[0]:
                return

    def stop(self, on_message: OnMessage) -> None:
        try:
            ready, _ = self._ray.wait(list(self._tasks), num_returns=len(self._tasks), timeout=0)
            for generator in ready:  # what has already arrived is kept
                self._read(generator, on_message, lambda handle, error: None)
        finally:
            for generator in self._tasks:
                self._ray.cancel(generator, force=True)
            self._tasks.clear()

    def close(self) -> None:
        if self._owner:
            self._ray.shutdown()


def unwrap(error: BaseException) -> BaseException:
    """A task's own error as the driver reports it: a user's mistake (:class:`AbshapeError`) as itself,
    one line; anything else as Ray gives it, with the worker's traceback."""
    cause = getattr(error, "cause", None)
    return cause if isinstance(cause, AbshapeError) else error


# -- many small tasks from one driver loop: map over an executor ----------------------------------------

def shared(value: Any) -> Any:
    """In a task: what :meth:`Executor.share` made of a value, the value again. A Ray reference is read
    from the object store once per worker process (the last one is kept: a generation's tasks share it)."""
    ray = sys.modules.get("ray")
    if ray is None or not isinstance(value, ray.ObjectRef):
        return value
    if _last_shared[0] != value.hex():
        _last_shared[:] = [value.hex(), ray.get(value)]
    return _last_shared[1]


_last_shared: list[Any] = [None, None]


def apply_job(messages, fn: Callable[[Any], Any], index: int, item: Any) -> None:
    """The task of :class:`TaskMap`: ``fn(item)``, sent back with its place (``fn`` as the executor shared it)."""
    messages.put(("value", index, shared(fn)(item)))


class TaskMap:
    """``map(fn, items)`` where every item is one task of an executor, for a computation whose driver
    loop stays in this process (World Models' CMA-ES: each generation's episodes). The results come back
    in order; this process only gathers them, so the run store stays the driver's alone.

    Never a hang, never a lost task: a task that ended with an error (a worker died, the pool broke), or
    that is still out when no task has come back for ``task_timeout_s`` (it stalled), is run again once
    on a fresh executor, and if it fails again its place holds ``failed(error)``. ``fn`` itself should
    catch its own errors (World Models' episodes score a failure themselves); what reaches here is the
    infrastructure's. Ctrl-C stops the executor's tasks and goes on to the caller."""

    def __init__(self, start: Callable[[], Executor], failed: Callable[[BaseException], Any], *,
                 task_timeout_s: float | None = None, retries: int = 1) -> None:
        self.start, self.failed, self.task_timeout_s, self.retries = start, failed, task_timeout_s, retries
        self.executor: Executor | None = None

    @property
    def slots(self) -> int:
        return self._executor().slots

    def _executor(self) -> Executor:
        if self.executor is None:
            self.executor = self.start()
        return self.executor

    def __call__(self, fn: Callable[[Any], Any], items) -> list[Any]:
        items = list(items)
        results: dict[int, Any] = {}
        errors: dict[int, BaseException] = {}
        pending = list(range(len(items)))
        for _ in range(self.retries + 1):
            errors |= self._run(fn, items, pending, results)
            pending = [i for i in pending if i not in results]
            if not pending:
                break
            self._restart()  # a broken pool (or a stalled task) takes its executor with it
        for i in pending:
            results[i] = self.failed(errors.get(i) or TimeoutError("the task did not finish"))
        return [results[i] for i in range(len(items))]

    def _run(self, fn, items: list, pending: list[int], results: dict[int, Any]) -> dict[int, BaseException]:
        executor = self._executor()
        fn = executor.share(fn)  # World Models' evaluator (the encoder and M, ~7 MB) travels once, not per task
        handles = {executor.submit(apply_job, (fn, i, items[i]), Resources()): i for i in pending}
        errors: dict[int, BaseException] = {}

        news = [time.monotonic()]  # when a task last came back

        def on_message(message: tuple) -> None:
            if message[0] == "value":
                results.setdefault(message[1], message[2])

        def on_done(handle: int, error: BaseException | None) -> None:
            i = handles.pop(handle)
            news[0] = time.monotonic()
            if error is not None and i not in results:
                errors[i] = error

        timeout = self.task_timeout_s
        try:
            while handles:
                if timeout is not None and time.monotonic() - news[0] > timeout:
                    for i in handles.values():
                        errors[i] = TimeoutError(f"no task came back for {timeout:g} s: this one stalled")
                    break
                executor.poll(on_message, on_done, 0.2)
        except BaseException:
            self.close(stop=True)
            raise
        return errors

    def _restart(self) -> None:
        self.close(stop=True)

    def close(self, stop: bool = False) -> None:
        """Release the executor (``stop``: stop its tasks now), if one was started."""
        executor, self.executor = self.executor, None
        if executor is None:
            return
        if stop:
            executor.stop(lambda message: None)
        else:
            executor.close()
