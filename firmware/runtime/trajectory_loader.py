"""Trajectory files for ``start``, loaded off the loop thread (issue 11, finding 4).

``tmrctl ctl start --trajectory FILE`` used to parse the CSV inside the loop thread: a
10^6-row file stopped the loop for seconds, a FIFO hung it, and a refused file had its
first line quoted back. Here:

* the loop only calls :meth:`TrajectoryLoader.submit` (a string check and a queue put)
  and :meth:`TrajectoryLoader.poll` (an attribute read): neither blocks;
* a loader thread does the file-system work: the name is resolved under
  ``service.trajectory_dir`` (symlinks resolved, the result must stay inside), opened
  with ``O_NONBLOCK | O_NOFOLLOW`` (a FIFO cannot hang the open), checked with
  ``fstat`` to be a regular file no larger than ``max_bytes`` (FIFOs, devices,
  directories and sockets are refused), and the path the descriptor really names
  (``/proc/self/fd``) is checked again, so a rename in between cannot escape;
* the parsing itself runs in a worker *process* (``python -m
  tmrctl.firmware.runtime.trajectory_loader``) under ``SCHED_IDLE`` (only CPU time nobody else
  wants: a nice-19 worker still delayed the bench's PLC peer enough to make the loop
  skip ticks on the loaded CI VM), an address-space limit and a CPU-time limit, because
  a parse in a thread of the control process would hold the GIL for milliseconds at a
  time and make the loop late. The worker reads the already opened
  descriptor (inherited; no path is opened twice), builds the trajectory with
  ``reference.make`` (the one CSV implementation) and sends it back as a table on the
  uniform 10 ms grid: a JSON header line and the float64 rows. The thread gives up
  after ``timeout_s`` and kills the worker;
* every error names the file as the operator gave it and the problem, never the file's
  contents (the parser's messages that quote a line are cut before the quote).

The result is a :class:`TabulatedTrajectory`: the same per-tick ``sample`` as
``reference.SampledTrajectory`` (linear interpolation on the grid, plain floats).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import re
import selectors
import stat
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from tmrctl.firmware.control import reference

BUILTIN = ("figure8", "circle", "line")
MAX_BYTES = 128 * 1024 * 1024  # a 10^6-row t,x,y CSV is ~30 MB
MAX_ROWS = 4_000_000  # grid rows (10 ms): 11 h of path, 224 MB of table
TIMEOUT_S = 60.0  # a 10^6-row CSV: 6.5 s of CPU (21 s at nice 19 on the loaded CI VM)
WORKER_MEMORY = 3 * 1024**3  # address space of the worker process, bytes
GRID_DT = 0.01  # s, the grid the worker sends (reference.SampledTrajectory's)


class TabulatedTrajectory(reference.Trajectory):
    """A trajectory given as rows (x, y, phi unwrapped, v, w, v', w') on a uniform grid."""

    def __init__(self, name: str, t0: float, dt: float, table: np.ndarray) -> None:
        if table.ndim != 2 or table.shape[1] != 7 or len(table) < 2:
            raise reference.TrajectoryError(f"{name}: the loader sent a malformed table")
        self.name = name
        self.t0, self.dt, self.n = float(t0), float(dt), len(table)
        self.duration = (self.n - 1) * self.dt
        self.table = table

    def sample(self, t: float) -> reference.RefState:
        """Linear interpolation between two grid rows (plain floats; ~2 us)."""
        u = (t - self.t0) / self.dt
        if u <= 0.0:
            a = self.table[0].tolist()
            f, b = 0.0, a
        else:
            i = int(u)
            if i >= self.n - 1:
                a = self.table[self.n - 1].tolist()
                f, b = 0.0, a
            else:
                f = u - i
                a, b = self.table[i].tolist(), self.table[i + 1].tolist()
        x, y, p, v, w, dv, dw = (a[k] + f * (b[k] - a[k]) for k in range(7))
        return x, y, math.atan2(math.sin(p), math.cos(p)), v, w, dv, dw


class LoadError(reference.TrajectoryError):
    """A trajectory file that is not loaded; the message names the file and why."""


def lexical_check(name: str, trajectory_dir: str) -> str | None:
    """Why ``name`` cannot be a trajectory file under ``trajectory_dir``, judged from the
    string alone (no file-system call: safe on the loop thread); None if it may be."""
    if not trajectory_dir:
        return "trajectory files are disabled (service.trajectory_dir is empty)"
    if "\x00" in name or len(name) > 4096:
        return "not a usable path"
    if "/" in name and not os.path.isabs(name):
        return "a path must be absolute (or a bare file name in service.trajectory_dir)"
    full = os.path.normpath(name if os.path.isabs(name) else os.path.join(trajectory_dir, name))
    root = os.path.normpath(trajectory_dir)
    if not full.startswith(root.rstrip("/") + "/"):
        return f"outside service.trajectory_dir ({root})"
    return None


def open_trajectory_file(name: str, trajectory_dir: str,
                         max_bytes: int = MAX_BYTES) -> tuple[int, str]:
    """Open a trajectory file for the worker: (descriptor, resolved path). Raises LoadError.

    File-system calls: for the loader thread, never the loop thread."""
    why = lexical_check(name, trajectory_dir)
    if why is not None:
        raise LoadError(f"trajectory {name}: {why}")
    try:
        root = os.path.realpath(trajectory_dir, strict=True)
    except OSError as e:
        raise LoadError(f"trajectory {name}: service.trajectory_dir {trajectory_dir}: "
                        f"{e.strerror or e}") from None
    full = name if os.path.isabs(name) else os.path.join(trajectory_dir, name)
    try:
        real = os.path.realpath(full, strict=True)
    except OSError as e:
        raise LoadError(f"trajectory {name}: cannot open: {e.strerror or e}") from None
    if os.path.commonpath([root, real]) != root or real == root:
        raise LoadError(f"trajectory {name}: resolves outside service.trajectory_dir "
                        f"({trajectory_dir})")
    try:
        fd = os.open(real, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_CLOEXEC
                     | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise LoadError(f"trajectory {name}: cannot open: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else
                    "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                    "a directory" if stat.S_ISDIR(st.st_mode) else
                    "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise LoadError(f"trajectory {name}: is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise LoadError(f"trajectory {name}: {st.st_size} bytes, more than the "
                            f"{max_bytes} allowed")
        try:  # what the descriptor names now, after any rename since the check
            now = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            now = real
        if os.path.commonpath([root, now]) != root:
            raise LoadError(f"trajectory {name}: resolves outside service.trajectory_dir "
                            f"({trajectory_dir})")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, real


_QUOTES = ((re.compile(r"; got (?![0-9]).*$"), ""),  # "expected a header...; got <line 1>"
           (re.compile(r"( (?:not a number|non-finite value)) in .*$"), r"\1"))


def redact(message: str, shown: str, internal: str) -> str:
    """The parser's message about ``internal`` as the operator should see it: the file as
    they named it, and no quoted file contents."""
    msg = message.replace(internal, shown)
    for pat, keep in _QUOTES:
        msg = pat.sub(keep, msg)
    if len(msg) > 300:
        msg = msg[:300] + "..."
    return msg


@dataclass
class LoadResult:
    """One finished load: ``trajectory`` or ``error`` (a message)."""

    seq: int
    name: str
    trajectory: reference.Trajectory | None
    error: str
    seconds: float


class TrajectoryLoader:
    """A loader thread plus one worker process per file (module doc).

    ``submit(name) -> seq`` from the loop; ``poll()`` returns each finished LoadResult
    once (None meanwhile). One load at a time: ``busy`` says whether one is running."""

    def __init__(self, trajectory_dir: str, speed: float = 1.0, *,
                 max_bytes: int = MAX_BYTES, timeout_s: float = TIMEOUT_S,
                 max_rows: int = MAX_ROWS) -> None:
        self.trajectory_dir = trajectory_dir
        self.speed = float(speed)
        self.max_bytes = int(max_bytes)
        self.timeout_s = float(timeout_s)
        self.max_rows = int(max_rows)
        self.seq = 0
        self.busy = False
        self.loads = 0
        self.failures = 0
        self.last: LoadResult | None = None
        self._done: LoadResult | None = None
        self._proc: _Worker | None = None
        self._q: queue.SimpleQueue[tuple[int, str] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="trajectory-loader",
                                        daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- loop side
    def submit(self, name: str) -> int:
        """Queue ``name`` for loading; returns its sequence number. Never blocks."""
        self.seq += 1
        self.busy = True
        self._q.put((self.seq, name))
        return self.seq

    def poll(self) -> LoadResult | None:
        """The load that finished since the last poll, or None. Never blocks."""
        done = self._done
        if done is None:
            return None
        self._done = None
        return done

    def status(self) -> dict[str, Any]:
        """For the service's status reply."""
        last = self.last
        return {"busy": self.busy, "seq": self.seq, "loads": self.loads,
                "failures": self.failures,
                "last": None if last is None else
                {"seq": last.seq, "name": last.name, "ok": last.trajectory is not None,
                 "error": last.error, "seconds": round(last.seconds, 3)}}

    def load_now(self, name: str) -> reference.Trajectory:
        """Load in the calling thread (before the loop runs: autostart). Raises LoadError."""
        result = self._load(0, name)
        if result.trajectory is None:
            raise LoadError(result.error)
        return result.trajectory

    def close(self) -> None:
        """Stop the loader thread and kill a running worker."""
        self._q.put(None)
        proc = self._proc
        if proc is not None and proc.poll() is None:
            try:
                proc.kill()
            except OSError:
                pass

    # ---------------------------------------------------------------- loader thread
    def _serve(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            seq, name = item
            result = self._load(seq, name)
            self.loads += 1
            self.failures += result.trajectory is None
            self.last = result
            self._done = result
            self.busy = False

    def _load(self, seq: int, name: str) -> LoadResult:
        t0 = time.monotonic()
        try:
            traj = self._load_file(name)
            return LoadResult(seq, name, traj, "", time.monotonic() - t0)
        except reference.TrajectoryError as e:
            return LoadResult(seq, name, None, str(e), time.monotonic() - t0)
        except Exception as e:  # noqa: BLE001 - a loader failure is a refused start
            return LoadResult(seq, name, None, f"trajectory {name}: loader failed: "
                              f"{type(e).__name__}", time.monotonic() - t0)

    def _load_file(self, name: str) -> reference.Trajectory:
        fd, real = open_trajectory_file(name, self.trajectory_dir, self.max_bytes)
        deadline = time.monotonic() + self.timeout_s
        try:
            env = {k: v for k, v in os.environ.items()
                   if k in ("PATH", "PYTHONPATH", "VIRTUAL_ENV", "HOME", "LANG")}
            env |= {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                    "MKL_NUM_THREADS": "1"}
            proc = _Worker(
                [sys.executable, "-m", "tmrctl.firmware.runtime.trajectory_loader", "--fd", "0",
                 "--parent", str(os.getpid()),
                 "--name", os.path.basename(real), "--speed", repr(self.speed),
                 "--max-rows", str(self.max_rows), "--cpu-s", str(math.ceil(self.timeout_s))],
                env, fd)
        finally:
            os.close(fd)
        self._proc = proc
        try:
            return self._receive(proc, name, real, deadline)
        finally:
            self._proc = None
            if proc.poll() is None:
                proc.kill()
            proc.wait(5.0)
            proc.close()

    def _receive(self, proc: _Worker, name: str, real: str,
                 deadline: float) -> reference.Trajectory:
        out = proc.stdout
        sel = selectors.DefaultSelector()
        sel.register(out, selectors.EVENT_READ)
        try:
            head = bytearray()
            while b"\n" not in head:
                if len(head) > 65536:
                    raise LoadError(f"trajectory {name}: the loader sent a malformed reply")
                chunk = self._read_some(sel, out, 65536, deadline, name)
                if not chunk:
                    raise LoadError(f"trajectory {name}: the loader exited "
                                    f"({self._exit_reason(proc)})")
                head += chunk
            nl = head.index(b"\n")
            try:
                meta = json.loads(head[:nl])
            except ValueError:
                raise LoadError(f"trajectory {name}: the loader sent a malformed reply") from None
            if "error" in meta:
                raise LoadError(redact(str(meta["error"]), name, str(meta.get("file", ""))
                                       or os.path.basename(real)))
            n = int(meta["n"])
            if not 2 <= n <= self.max_rows:
                raise LoadError(f"trajectory {name}: the loader sent a malformed reply")
            body = bytearray(n * 7 * 8)
            view = memoryview(body)
            got = min(len(head) - nl - 1, len(body))
            view[:got] = head[nl + 1:nl + 1 + got]
            while got < len(body):
                # one bounded read at a time: the loop thread gets the GIL between them
                k = self._readinto(sel, out, view[got:got + (1 << 20)], deadline, name)
                if k == 0:
                    raise LoadError(f"trajectory {name}: the loader exited mid-reply "
                                    f"({self._exit_reason(proc)})")
                got += k
            view.release()
            table = np.frombuffer(body, dtype=np.float64).reshape(n, 7)
            if not np.isfinite(table).all():
                raise LoadError(f"trajectory {name}: non-finite values in the path")
            return TabulatedTrajectory(os.path.basename(real), float(meta["t0"]),
                                       float(meta["dt"]), table)
        finally:
            sel.close()

    def _wait_readable(self, sel: selectors.BaseSelector, deadline: float, name: str) -> None:
        left = deadline - time.monotonic()
        if left <= 0 or not sel.select(left):
            raise LoadError(f"trajectory {name}: not loaded within {self.timeout_s:g} s")

    def _read_some(self, sel: selectors.BaseSelector, fd: int, n: int, deadline: float,
                   name: str) -> bytes:
        self._wait_readable(sel, deadline, name)
        return os.read(fd, n)

    def _readinto(self, sel: selectors.BaseSelector, fd: int, view: memoryview,
                  deadline: float, name: str) -> int:
        self._wait_readable(sel, deadline, name)
        return os.readv(fd, [view])

    @staticmethod
    def _exit_reason(proc: _Worker) -> str:
        rc = proc.wait(1.0)
        if rc is None:
            return "still running"
        if rc < 0:
            return {9: "killed: memory or CPU limit", 24: "CPU time limit"}.get(
                -rc, f"signal {-rc}")
        return f"exit {rc}"


class _Worker:
    """The worker process: ``posix_spawn`` (the service is not forked, so the loop's
    pages are not made copy-on-write) with SCHED_IDLE from its first instruction, the
    trajectory file as its stdin, a pipe as its stdout, stderr to /dev/null."""

    def __init__(self, argv: list[str], env: dict[str, str], file_fd: int) -> None:
        r, w = os.pipe()
        devnull = os.open(os.devnull, os.O_WRONLY | os.O_CLOEXEC)
        actions = [(os.POSIX_SPAWN_DUP2, file_fd, 0), (os.POSIX_SPAWN_DUP2, w, 1),
                   (os.POSIX_SPAWN_DUP2, devnull, 2)]
        try:
            try:
                self.pid = os.posix_spawn(argv[0], argv, env, file_actions=actions,
                                          scheduler=(os.SCHED_IDLE, os.sched_param(0)))
            except OSError:  # no SCHED_IDLE here: the worker lowers itself (nice 19)
                self.pid = os.posix_spawn(argv[0], argv, env, file_actions=actions)
        except BaseException:
            os.close(r)
            raise
        finally:
            os.close(w)
            os.close(devnull)
        self.stdout = r
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.returncode = -1
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float) -> int | None:
        end = time.monotonic() + timeout
        while self.poll() is None and time.monotonic() < end:
            time.sleep(0.01)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, 9)
            except ProcessLookupError:
                pass

    def close(self) -> None:
        if self.stdout >= 0:
            os.close(self.stdout)
            self.stdout = -1


# -------------------------------------------------------------------- worker process
def _worker(argv: list[str] | None = None) -> int:
    """Parse the trajectory on the inherited descriptor; write header + table to stdout."""
    ap = argparse.ArgumentParser(prog="tmrctl.firmware.runtime.trajectory_loader")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--max-rows", type=int, default=MAX_ROWS)
    ap.add_argument("--cpu-s", type=int, default=int(TIMEOUT_S))
    ap.add_argument("--parent", type=int, default=0)
    a = ap.parse_args(argv)
    out = sys.stdout.buffer
    try:
        import ctypes
        import resource
        import signal

        # die with the service (set here: a preexec_fn would make the service fork
        # instead of vfork, and every page the loop then writes would be copied)
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # PDEATHSIG
        if a.parent and os.getppid() != a.parent:
            return 2

        if os.sched_getscheduler(0) != getattr(os, "SCHED_IDLE", -1):
            os.nice(19)  # posix_spawn could not set SCHED_IDLE
        resource.setrlimit(resource.RLIMIT_AS, (WORKER_MEMORY, WORKER_MEMORY))
        resource.setrlimit(resource.RLIMIT_CPU, (a.cpu_s, a.cpu_s + 1))
    except (OSError, ValueError, AttributeError):
        pass
    internal = f"/proc/self/fd/{a.fd}"
    try:
        # reference.make chooses by the name: a CSV path of the descriptor itself
        traj = reference.from_csv(internal, a.speed)
        if not (0.0 < traj.duration < math.inf):
            raise reference.TrajectoryError(f"{internal}: the path has no duration")
        table = _tabulate(traj, a.max_rows)
        n = len(table)
    except MemoryError:
        out.write(json.dumps({"error": f"{a.name}: too large to load", "file": internal})
                  .encode() + b"\n")
        return 2
    except reference.TrajectoryError as e:
        out.write(json.dumps({"error": str(e), "file": internal}).encode() + b"\n")
        return 2
    except Exception as e:  # noqa: BLE001 - one line for the service, never a traceback
        out.write(json.dumps({"error": f"{a.name}: cannot load: {type(e).__name__}",
                              "file": internal}).encode() + b"\n")
        return 2
    out.write(json.dumps({"n": n, "t0": 0.0, "dt": GRID_DT, "name": a.name}).encode() + b"\n")
    out.write(np.ascontiguousarray(table, dtype=np.float64).tobytes())
    out.flush()
    return 0


def _tabulate(traj: reference.Trajectory, max_rows: int) -> np.ndarray:
    """Rows (x, y, phi unwrapped, v, w, v', w') of ``traj`` on the 10 ms grid from 0."""
    tab = getattr(traj, "table", None)
    if (isinstance(tab, np.ndarray) and tab.ndim == 2 and tab.shape[1] == 7
            and getattr(traj, "dt", None) == GRID_DT and getattr(traj, "t0", None) == 0.0):
        n = len(tab)  # reference.SampledTrajectory's own grid: the same rows
    else:
        n = int(traj.duration / GRID_DT + 0.5) + 1
        tab = None
    if n > max_rows:
        raise reference.TrajectoryError(
            f"{traj.name}: the path lasts {traj.duration:.0f} s, more than the "
            f"{(max_rows - 1) * GRID_DT:.0f} s allowed")
    if tab is not None:
        return tab
    rows = np.array([traj.sample(k * GRID_DT) for k in range(n)], dtype=np.float64)
    rows[:, 2] = np.unwrap(rows[:, 2])
    return rows


if __name__ == "__main__":
    sys.exit(_worker())
