"""Worker processes: each holds its own scenes and MuJoCo checkers and runs ``pathmod.repair``.

(About 470 lines: the process's side and its handle share the pipe's protocol and the pause's
clock, so they stay one module.)

Processes, not threads, so a repair that crashes (a segfault in native code, ``os._exit`` in a
plugin) or overruns its budget costs only its own request: the owner kills it and starts a new
one. One ``WorkerHandle`` is driven by exactly one thread of the service (not thread safe).

A task is a dict (pickled over a pipe): scene, states, settings (``pathmod.repair.settings_to_data``
of settings the service validated; rebuilt here without validating again), query, and ``reply`` (what the repair reply says besides the
result: request id, service, path id, metadata, receipt and dispatch times). The worker encodes
the reply itself, so the service only forwards bytes: the answer is ``("ok", reply bytes)`` or
``("error", code, message)`` with a protocol error code.

Pausing (issue 23: one identity's long request held a one-worker service while another's short
one waited): the service may stop a busy worker with SIGSTOP while a spare worker serves another
identity, and continue it with SIGCONT. The paused seconds are not the request's: in a worker,
``time.monotonic`` and ``time.perf_counter`` (the clocks every deadline and figure of
``pathmod.repair`` and its parts are taken on, ``pathmod.budget``) are CLOCK_MONOTONIC minus the
seconds the service held this process stopped, a shared double the service adds each pause to
before it sends SIGCONT. So a paused repair keeps its whole budget, and ``run`` does not count
the pause towards the overrun kill. A worker also dies with its fork server (PR_SET_PDEATHSIG),
so one left stopped by a service that was killed does not linger.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import threading
import time

#: the real clock, taken before a worker shifts its own (cross-process times use it:
#: ``received``/``sent`` are the service's)
_REAL_MONOTONIC = time.monotonic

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
    held0 = _paused_s()
    scene = _load(task["scene"], registry, checkers, loading, nthread)
    if isinstance(scene, tuple):
        return scene
    if task.get("warm"):  # only load (a spare worker, readied for what the workers serve)
        return ("ok", b"")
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
    return ("ok", encode_reply(task["reply"], scene, report.path.states, report.summary(), seconds, traj,
                               _paused_s() - held0))


def _load(name: str, registry, checkers: dict, loading, nthread):
    """The scene ``name`` with its checker in ``checkers`` (loaded the first time, bracketed by
    ``loading``), or the ``unknown_scene`` answer."""
    from pathmod.scene import SceneError
    from pathmod.validity import checker_class
    from .net.scene_registry import UnknownScene
    cold = name not in checkers
    if cold:
        loading(False)
    try:
        scene = registry.get(name)
        if cold:
            # a checker with batch threads (its class says so) gets the worker's share of the cores
            kw = {"nthread": nthread} if checker_class(scene.default_checker).threaded else {}
            checkers[name] = scene.checker(**kw)
        return scene
    except (UnknownScene, SceneError) as e:
        return ("error", "unknown_scene", str(e))
    finally:
        if cold:
            loading(True)


_PAUSED = None  # in a worker: the shared seconds it was held stopped (see the module's docstring)


def _paused_s() -> float:
    return _PAUSED.value if _PAUSED is not None else 0.0


def _shift_clocks(paused) -> None:
    """Make this process's ``time.monotonic``/``time.perf_counter`` exclude the seconds in
    ``paused`` (a worker only: every deadline of a repair is on them)."""
    global _PAUSED
    _PAUSED = paused
    mono, perf = time.monotonic, time.perf_counter
    time.monotonic = lambda: mono() - paused.value
    time.perf_counter = lambda: perf() - paused.value


def _die_with_parent() -> None:
    """SIGKILL when the fork server (our parent) exits: a worker the service stopped with
    SIGSTOP cannot notice by itself that the service is gone. The fork server exits once every
    holder of its "alive" pipe has closed it, and it hands that pipe to each process it starts
    (for processes they would start; a worker starts none): closed here, so the service is its
    only holder and the fork server goes, and its workers with it, when the service does."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: an orphan still exits at its pipe's end unless stopped
        return
    from multiprocessing import forkserver
    server = getattr(forkserver, "_forkserver", None)
    fd = getattr(server, "_forkserver_alive_fd", None)
    if fd is not None:
        try:
            os.close(fd)
        except OSError:
            pass
        server._forkserver_alive_fd = None


def encode_reply(info: dict, scene, states, summary, seconds: float, trajectory=None, paused: float = 0.0) -> bytes:
    """The repair reply's bytes. ``summary``: the report's ``RepairSummary``. ``info``:
    request_id, service, path_id, scene, seed, metadata, received and sent (CLOCK_MONOTONIC,
    which every process of a machine shares). ``seconds``: the repair's own, without ``paused``
    (seconds the service held the worker stopped for another identity's request; in the
    timings when there were any)."""
    from .net.protocol import PathMessage, RepairReply, encode
    meta = dict(info["metadata"])
    meta.update({"scene": info["scene"], "repaired_by": summary.strategy, "seed": info["seed"],
                 "service": info["service"]})
    now = _REAL_MONOTONIC()
    timings = {"queued": info["sent"] - info["received"], "repair": seconds, "service": now - info["received"]}
    if paused > 0:
        timings["paused"] = paused
    reply = RepairReply(info["request_id"], info["service"],
                        PathMessage(states, info["path_id"], info["scene"], scene.space.describe(), None, meta),
                        summary, timings, trajectory)
    return encode(reply)


def _worker_main(conn, scene_dir, plugins, nthread, memory_mb=None, paused=None):
    # Ctrl-C reaches the whole process group; the service decides what happens to running work
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    if paused is not None:
        _shift_clocks(paused)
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


def _wait_stopped(pid: int, timeout: float = 0.05) -> None:
    """Until ``pid`` is in state T (SIGSTOP is delivered asynchronously), at most ``timeout`` s."""
    end = _REAL_MONOTONIC() + timeout
    while _REAL_MONOTONIC() < end:
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
        except (OSError, IndexError):  # no /proc (or gone): a short wait instead
            time.sleep(0.002)
            return
        if state in (b"T", b"t", b"Z", b"X"):
            return
        time.sleep(0.0005)


class WorkerStartError(RuntimeError):
    pass


def start_all(handles) -> None:
    """Start every handle's worker (at once, then wait for each); on any failure close them all."""
    try:
        for h in handles:
            h.start()
        for h in handles:
            h.wait_ready()
    except BaseException:
        for h in handles:
            h.close(0.5)
        raise


class WorkerHandle:
    """One worker process and its pipe. ``run`` and the lifecycle are driven by one thread;
    ``pause``/``resume`` may be called from another."""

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
        self.scenes: set[str] = set()  # scenes this process has loaded (a spare is readied with them)
        self._plock = threading.Lock()  # pause state, shared with the thread that pauses
        self._paused = None  # the shared seconds held stopped (a RawValue the worker's clocks subtract)
        self._paused_at = None  # CLOCK_MONOTONIC when the current pause began, or None
        self._task = 0  # the running task's number (0: none): a pause names the one it meant
        self._held = 0.0  # seconds the current task has been held stopped, before the current pause
        self._cap = 0.0  # at most this many seconds of pause for the current task
        self.pauses = 0

    def start(self) -> None:
        ctx = _context()
        parent, child = ctx.Pipe()
        paused = ctx.RawValue("d", 0.0)
        proc = ctx.Process(target=_worker_main,
                           args=(child, self.scene_dir, self.plugins, self.nthread, self.memory_mb, paused),
                           name=f"pathmod-repair-worker-{self.index}", daemon=True)
        try:
            proc.start()
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
        with self._plock:
            self.proc, self.conn, self._paused, self._paused_at = proc, parent, paused, None
        self.scenes = set()  # only a started process: kill() and close() join it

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
        """Send ``task``, wait at most ``timeout`` seconds (not counting seconds paused) for its
        answer. A dead worker gives ``("error", "worker_crashed", ...)``; an overrun kills it and
        gives ``timeout``; either way the worker is replaced before this returns (unless the
        handle was closed)."""
        if self.closed:
            return ("error", "shutting_down", "the service is stopping")
        if self.proc is None or not self.proc.is_alive():  # died while idle: not this task's fault
            try:
                self.restart()
            except WorkerStartError as e:
                self.proc = None
                return ("error", "internal", str(e))
        try:
            with self._plock:
                self._task += 1
                self._held, self._cap = 0.0, 0.0
            self.conn.send(task)
            # loading a scene the first time is not the request's repair time: the worker
            # brackets it with "loading"/"loaded" and the clock restarts after it
            limit, t_ref, held_ref = timeout, _REAL_MONOTONIC(), 0.0
            while True:
                now = _REAL_MONOTONIC()
                held, paused = self._held_at(now)
                if paused and held >= self._cap:  # paused as long as it may be: it runs on
                    self.resume()
                    continue
                left = (self._cap - held if paused else t_ref + limit + (held - held_ref) - now)
                if left <= 0:
                    break
                # in slices: a pause may begin meanwhile, and its cap is kept here
                if not self.conn.poll(min(left, 0.1)):
                    continue
                msg = self.conn.recv()
                if msg == ("loading",):
                    limit, t_ref, held_ref = self.start_timeout, _REAL_MONOTONIC(), self.held()
                elif msg == ("loaded",):
                    limit, t_ref, held_ref = timeout, _REAL_MONOTONIC(), self.held()
                else:
                    self._idle()
                    if msg[0] == "ok":
                        self.scenes.add(task["scene"])
                    if msg[:2] == ("error", "resource"):  # the worker exits after it: replace it now, so
                        self.proc.join(5.0)  # the next task does not meet a dying process
                        self._replace()
                    return msg
        except (EOFError, OSError, BrokenPipeError):
            self._idle()
            self.proc.join(1.0)
            code = self.proc.exitcode
            self._replace()
            if self.closed:
                return ("error", "shutting_down", "the service stopped while this request ran")
            return ("error", "worker_crashed", f"the worker process died while repairing (exit code {code})")
        self._idle()
        self._replace()
        if self.closed:
            return ("error", "shutting_down", "the service stopped while this request ran")
        return ("error", "timeout", f"the repair did not finish within {timeout:.3g} s; its worker was stopped")

    # --- pausing (the module's docstring) --------------------------------------------------
    def task(self) -> int:
        """The running task's number (0: none), for ``pause``."""
        return self._task

    def _held_at(self, now: float) -> tuple[float, bool]:
        with self._plock:
            at = self._paused_at
            return self._held + (now - at if at is not None else 0.0), at is not None

    def held(self) -> float:
        """Seconds the running task has been held stopped so far."""
        return self._held_at(_REAL_MONOTONIC())[0]

    def paused(self) -> bool:
        return self._paused_at is not None

    def pause(self, task: int, cap: float) -> bool:
        """Stop the worker (SIGSTOP) if it still runs task ``task`` and is not paused; the task
        may be held at most ``cap`` seconds in all (then ``run`` continues it). Returns whether
        it was stopped."""
        with self._plock:
            proc = self.proc
            if self._paused_at is not None or task == 0 or task != self._task or proc is None:
                return False
            try:
                os.kill(proc.pid, signal.SIGSTOP)
            except (ProcessLookupError, TypeError):
                return False
            _wait_stopped(proc.pid)
            # taken once it is stopped: it read no clock after this, so its clock never steps back
            self._paused_at, self._cap = _REAL_MONOTONIC(), cap
            self.pauses += 1
            return True

    def resume(self, task: int | None = None) -> float:
        """Continue a paused worker (``task``: only if it still holds that task); the seconds it
        was held are added to its clocks' offset before SIGCONT. Returns them (0: was not paused)."""
        with self._plock:
            if self._paused_at is None or (task is not None and task != self._task):
                return 0.0
            d = _REAL_MONOTONIC() - self._paused_at
            self._paused.value += d  # before SIGCONT: its first look at the clock already excludes d
            self._held += d
            self._paused_at = None
            try:
                os.kill(self.proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            return d

    def _idle(self) -> None:
        """The task is over (answered, crashed or overran): nothing left to pause or continue."""
        with self._plock:
            if self._paused_at is not None and self.proc is not None:
                try:  # an overrun or crash while stopped: a killed process needs no SIGCONT, a live one does
                    os.kill(self.proc.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
            self._task, self._paused_at = 0, None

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
        self.resume()  # a stopped process reads nothing
        if self.proc is not None and self.proc.is_alive() and self.conn is not None:
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
            self.proc.join(timeout)
        self.kill()
