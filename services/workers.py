"""Worker processes: each holds its own scenes and MuJoCo checkers and runs ``pathmod.repair``.

Processes, not threads, so a repair that crashes (a segfault in native code, ``os._exit`` in a
plugin) or overruns its budget costs only its own request: the owner kills it and starts a new
one. One ``WorkerHandle`` is driven by exactly one thread of the service (not thread safe).

A task is a dict (pickled over a pipe): scene, states, settings (``pathmod.repair.settings_to_data``
of settings the service validated; rebuilt here without validating again), query, and ``reply`` (what the repair reply says besides the
result: request id, service, path id, metadata, receipt and dispatch times). The worker encodes
the reply itself, so the service only forwards bytes: the answer is ``("ok", reply bytes)`` or
``("error", code, message)`` with a protocol error code.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import time

# modules every worker needs, imported once in the fork server so a (re)started worker is ready
# in milliseconds instead of the second a fresh interpreter takes to import numpy and MuJoCo
_PRELOAD = ["numpy", "mujoco", "pathmod.repair", "pathmod.scenes", "pathmod.strategies", "services.net.scene_registry",
            "services.net.protocol"]


def _context():
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return mp.get_context("spawn")


def run_task(task: dict, registry, checkers: dict, loading=lambda done: None, nthread: int | None = None):
    """Run one repair task in this process; returns the answer tuple (never raises).
    ``loading(False)``/``loading(True)`` bracket the first load of a scene and its checker, which
    does not count against the request's time budget."""
    from pathmod.path import Path, PathError
    from pathmod.repair import repair, settings_from_data
    from pathmod.scene import SceneError
    from pathmod.validity import checker_class
    from .net.scene_registry import UnknownScene
    cold = task["scene"] not in checkers
    if cold:
        loading(False)
    try:
        scene = registry.get(task["scene"])
        if cold:
            # a checker with batch threads (its class says so) gets the worker's share of the cores
            kw = {"nthread": nthread} if checker_class(scene.default_checker).threaded else {}
            checkers[task["scene"]] = scene.checker(**kw)
    except (UnknownScene, SceneError) as e:
        return ("error", "unknown_scene", str(e))
    finally:
        if cold:
            loading(True)
    try:
        settings = settings_from_data(task["settings"])
    except ValueError as e:  # the service checked them; a worker whose plugins differ may not know a part
        return ("error", "bad_settings", str(e))
    checker = checkers[task["scene"]]
    try:
        path = Path(task["states"], scene.space)
    except PathError as e:
        return ("error", "bad_path", str(e))
    t0 = time.perf_counter()
    try:
        report = repair(scene, path, settings, checker, query=task.get("query", "scene"))
    except (ValueError, TypeError) as e:  # a part that refuses this path or scene at run time
        return ("error", "bad_settings", f"{type(e).__name__}: {e}")
    seconds = time.perf_counter() - t0
    traj = None
    if task.get("timed") is not None:  # the timed repair (pathmod.trajectory), when asked for
        from pathmod import trajectory as tj
        try:
            lim = tj.limits_for(scene, task["timed"].get("vmax"), task["timed"].get("amax"))
            ts = task.get("timestamps")
            traj = tj.retime(scene.space, report.path.states, lim, checker=checker,
                             operator=(ts, task["states"]) if ts is not None else None)
        except tj.TrajectoryError as e:
            return ("error", "bad_path", f"timed repair: {e}")
    return ("ok", encode_reply(task["reply"], scene, report.path.states, report.summary(), seconds, traj))


def encode_reply(info: dict, scene, states, summary, seconds: float, trajectory=None) -> bytes:
    """The repair reply's bytes. ``summary``: the report's ``RepairSummary``. ``info``:
    request_id, service, path_id, scene, seed, metadata, received and sent (CLOCK_MONOTONIC,
    which every process of a machine shares)."""
    from .net.protocol import PathMessage, RepairReply, encode
    meta = dict(info["metadata"])
    meta.update({"scene": info["scene"], "repaired_by": summary.strategy, "seed": info["seed"],
                 "service": info["service"]})
    now = time.monotonic()
    reply = RepairReply(info["request_id"], info["service"],
                        PathMessage(states, info["path_id"], info["scene"], scene.space.describe(), None, meta),
                        summary,
                        {"queued": info["sent"] - info["received"], "repair": seconds, "service": now - info["received"]},
                        trajectory)
    return encode(reply)


def _worker_main(conn, scene_dir, plugins, nthread, memory_mb=None):
    # Ctrl-C reaches the whole process group; the service decides what happens to running work
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for mod in plugins:
            importlib.import_module(mod)
        from .net.scene_registry import SceneRegistry
        registry = SceneRegistry(scene_dir)
        if memory_mb:
            from .net.procs import limit_memory
            limit_memory(memory_mb)
    except Exception as e:
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", os.getpid()))
    checkers: dict = {}
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):  # the service went away: nothing left to do
            return
        if task is None:
            return
        try:
            answer = run_task(task, registry, checkers, lambda done: conn.send(("loaded" if done else "loading",)),
                              nthread)
        except MemoryError:  # past the worker's memory limit: this request fails alone
            answer = ("error", "resource", f"the repair needed more memory than a worker may use ({memory_mb:g} MB "
                      "above its start); ask for less (smaller parameters, a shorter path)")
        except Exception as e:  # a bug in a strategy must not take the worker down
            answer = ("error", "internal", f"{type(e).__name__}: {e}")
        try:
            conn.send(answer)
        except (OSError, ValueError):
            return
        if answer[1:2] == ("resource",):
            return  # start afresh: the owner replaces a worker it finds dead before the next task


class WorkerStartError(RuntimeError):
    pass


class WorkerHandle:
    """One worker process and its pipe."""

    def __init__(self, index: int, scene_dir: str | None = None, plugins=(), nthread: int | None = None,
                 start_timeout: float = 60.0, memory_mb: float | None = None):
        """nthread: threads of the worker's MuJoCo batch checker (None: all cores; a pool of
        workers should split the cores between them, or they fight over them). memory_mb: how
        far the worker's address space may grow past its size at start (RLIMIT_AS; None: no limit);
        a request that needs more gets a ``resource`` error."""
        self.index, self.scene_dir, self.plugins, self.nthread = index, scene_dir, tuple(plugins), nthread
        self.memory_mb = memory_mb
        self.start_timeout = start_timeout
        self.proc = self.conn = None
        self.closed = False
        self.restarts = 0

    def start(self) -> None:
        ctx = _context()
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_worker_main, args=(child, self.scene_dir, self.plugins, self.nthread, self.memory_mb),
                           name=f"pathmod-repair-worker-{self.index}", daemon=True)
        try:
            proc.start()
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
        self.proc, self.conn = proc, parent  # only a started process: kill() and close() join it

    def wait_ready(self) -> None:
        if not self.conn.poll(self.start_timeout):
            self.kill()
            raise WorkerStartError(f"worker {self.index} did not start within {self.start_timeout:g} s")
        try:
            msg = self.conn.recv()
        except EOFError:
            raise WorkerStartError(f"worker {self.index} died while starting") from None
        if msg[0] != "ready":
            raise WorkerStartError(f"worker {self.index} failed to start: {msg[1]}")

    def restart(self) -> None:
        self.kill()
        if self.closed:
            return
        self.restarts += 1
        self.start()
        self.wait_ready()

    def run(self, task: dict, timeout: float):
        """Send ``task``, wait at most ``timeout`` seconds for its answer. A dead worker gives
        ``("error", "worker_crashed", ...)``; an overrun kills it and gives ``timeout``; either way
        the worker is replaced before this returns (unless the handle was closed)."""
        if self.closed:
            return ("error", "shutting_down", "the service is stopping")
        if self.proc is None or not self.proc.is_alive():  # died while idle: not this task's fault
            try:
                self.restart()
            except WorkerStartError as e:
                self.proc = None
                return ("error", "internal", str(e))
        try:
            self.conn.send(task)
            # loading a scene the first time is not the request's repair time: the worker
            # brackets it with "loading"/"loaded" and the clock restarts after it
            limit = timeout
            while self.conn.poll(limit):
                msg = self.conn.recv()
                if msg == ("loading",):
                    limit = self.start_timeout
                elif msg == ("loaded",):
                    limit = timeout
                else:
                    if msg[:2] == ("error", "resource"):  # the worker exits after it: replace it now, so
                        self.proc.join(5.0)  # the next task does not meet a dying process
                        self._replace()
                    return msg
        except (EOFError, OSError, BrokenPipeError):
            self.proc.join(1.0)
            code = self.proc.exitcode
            self._replace()
            if self.closed:
                return ("error", "shutting_down", "the service stopped while this request ran")
            return ("error", "worker_crashed", f"the worker process died while repairing (exit code {code})")
        self._replace()
        if self.closed:
            return ("error", "shutting_down", "the service stopped while this request ran")
        return ("error", "timeout", f"the repair did not finish within {timeout:.3g} s; its worker was stopped")

    def _replace(self) -> None:
        try:
            self.restart()
        except WorkerStartError:
            # leave it dead: the next run() tries again, and the error shows in the logs/status
            self.proc = None

    def interrupt(self) -> None:
        """Kill the process only (safe from another thread): the thread in ``run`` sees the pipe
        close and cleans up; with ``closed`` set it does not start a new one."""
        proc = self.proc
        if proc is not None and proc.is_alive():
            proc.kill()

    def kill(self) -> None:
        """Kill the process and close the pipe; only from the thread that drives ``run``."""
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
        if self.proc is not None:
            self.proc.join(2.0)
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
        self.conn = None

    def close(self, timeout: float = 2.0) -> None:
        """Ask the worker to exit; kill it if it does not."""
        self.closed = True
        if self.proc is not None and self.proc.is_alive() and self.conn is not None:
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
            self.proc.join(timeout)
        self.kill()
