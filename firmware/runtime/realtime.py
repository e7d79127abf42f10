"""Real-time set-up of the control thread: SCHED_FIFO, locked memory, timer slack, and
the CPUs' wake-up latency.

Everything here is *tried*, never required. On the robot the service runs with
``CAP_SYS_NICE`` and ``CAP_IPC_LOCK`` (or raised ``RLIMIT_RTPRIO`` / ``RLIMIT_MEMLOCK``)
and write access to ``/dev/cpu_dma_latency``, and gets all four; on a developer's
machine or in CI it may get none, and the loop runs anyway. :func:`setup_realtime`
reports what it obtained in an :class:`RtReport` whose :meth:`RtReport.describe` line
belongs in the start-up log.

Scope of each setting (Linux):

- ``SCHED_FIFO`` is per *thread*. ``os.sched_setscheduler(0, ...)`` passes pid 0 to
  the syscall, which Linux reads as "the calling thread" (a thread is a task with its
  own tid, ``threading.get_native_id()``), not the whole process. So call
  :func:`setup_realtime` from the control thread itself; every other thread (log
  writers, sockets) stays ``SCHED_OTHER``. That is deliberate: a FIFO thread that
  waits on the GIL held by a FIFO sibling gains nothing (see platform.md: do not use
  systemd's ``CPUSchedulingPolicy=``, it makes every thread FIFO).
- ``mlockall(MCL_CURRENT | MCL_FUTURE)`` is per *process* (one address space). With
  MCL_FUTURE every later mapping is locked and faulted in, including each new
  thread's stack (8 MiB by default): start few threads, or lower
  ``threading.stack_size()`` before starting them.
- ``prctl(PR_SET_TIMERSLACK)`` is per *thread*; 1 ns halves the p50 lateness of a
  sleep-based 1 kHz loop on the reference VM. Recent kernels (6.x) give SCHED_FIFO
  threads no slack at all, so a FIFO thread reads back 0 ns: that is expected.

- The CPU latency request (``/dev/cpu_dma_latency``, the kernel's PM QoS interface, as
  cyclictest uses it) is *system-wide* and lasts while its file stays open: this process
  holds it until :func:`release_cpu_latency` or its exit (a crash releases it too). At
  0 us the idle CPUs poll instead of halting: a loop that sleeps most of its period wakes
  promptly and finds its caches warm, where a halted CPU (a virtual one above all) comes
  back with them cold. It costs power: the CPUs spin while idle.

- CPU affinity (:func:`pin_to_cpu`) is per thread too, and inherited by the threads
  and processes started afterwards: pin first thing in a process, before any thread
  starts.

Call :func:`freeze_gc` once start-up is done, so the collector never walks the
start-up objects again (a full collection costs 3 ms at 31k objects).
"""

from __future__ import annotations

import ctypes
import errno
import gc
import os
import resource
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["RtReport", "setup_realtime", "freeze_gc", "pin_to_cpu", "die_with_parent",
           "configured_cpu_latency", "release_cpu_latency"]

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_cpu_latency_fd: list[int] = []  # the open request (at most one), see the module doc


@dataclass
class RtReport:
    """What :func:`setup_realtime` obtained for the calling thread (and process).

    ``fifo_priority`` is the SCHED_FIFO priority obtained, or ``None`` when the thread
    kept its normal policy. ``memory_locked`` says whether mlockall succeeded.
    ``timer_slack_ns`` is the thread's timer slack as read back afterwards (``None``
    when it could not be read). ``reasons`` holds one human-readable line per thing
    that was requested but not obtained (what was refused, the limit in force, and
    the capability or unit setting that would grant it).
    """

    thread_id: int
    requested_priority: int | None
    fifo_priority: int | None = None
    memory_locked: bool = False
    lock_requested: bool = False
    timer_slack_ns: int | None = None
    requested_timer_slack_ns: int | None = None
    cpu_latency_us: int | None = None  # the request held, us (None: none)
    reasons: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """True when everything that was requested was obtained."""
        return not self.reasons

    def describe(self) -> str:
        """One line for the start-up log, e.g. ``rt: SCHED_FIFO 80 on tid 42; ...``."""
        if self.fifo_priority is not None:
            sched = f"SCHED_FIFO {self.fifo_priority}"
        elif self.requested_priority is None:
            sched = "SCHED_OTHER (FIFO not requested)"
        else:
            sched = "SCHED_OTHER (no real-time priority)"
        if self.memory_locked:
            mem = "memory locked"
        elif self.lock_requested:
            mem = "memory NOT locked"
        else:
            mem = "memory not locked (not requested)"
        slack = (
            f"timer slack {self.timer_slack_ns} ns"
            if self.timer_slack_ns is not None
            else "timer slack unknown"
        )
        line = f"rt: {sched} on tid {self.thread_id}; {mem}; {slack}"
        if self.cpu_latency_us is not None:
            line += f"; CPU wake-up latency <= {self.cpu_latency_us} us"
        if self.reasons:
            line += " | " + " | ".join(self.reasons)
        return line


def _libc() -> ctypes.CDLL | None:
    """The C library with errno capture, or None when it cannot be loaded."""
    for name in ("libc.so.6", None):  # None: the symbols already in the process
        try:
            return ctypes.CDLL(name, use_errno=True)
        except OSError:
            continue
    return None


PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM,
                    then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets ``sig`` when the thread
    that started it dies (``PR_SET_PDEATHSIG``), and at once if its parent is already
    gone, so that a companion or an emulator never outlives what it serves. ``then``
    runs after (e.g. CPU pinning). Where prctl is missing the child simply lacks it.

    Start such children from a thread that lives as long as they should (the main
    thread): the signal follows the thread, not the process."""
    parent = os.getpid()
    libc = _libc()  # resolved before the fork: the child only calls it
    prctl = getattr(libc, "prctl", None) if libc is not None else None

    def arm() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
            if os.getppid() != parent:  # the parent died before the prctl took hold
                os.kill(os.getpid(), sig)
        if then is not None:
            then()

    return arm


def _fmt_limit(value: int, unit: str = "") -> str:
    """Render an rlimit value (RLIM_INFINITY as 'unlimited')."""
    if value == resource.RLIM_INFINITY:
        return "unlimited"
    if unit == "bytes":
        return f"{value / 1048576:.1f} MiB"
    return str(value)


def _rlimit(which: int) -> int | None:
    """The soft limit of ``which``, or None if unreadable."""
    try:
        return resource.getrlimit(which)[0]
    except (OSError, ValueError):
        return None


def _errname(code: int) -> str:
    """EPERM-style name of an errno value."""
    return errno.errorcode.get(code, f"errno {code}")


def _try_fifo(priority: object, report: RtReport) -> None:
    """Set SCHED_FIFO ``priority`` on the calling thread; record the outcome."""
    if priority is None:
        return
    if not isinstance(priority, int) or isinstance(priority, bool):
        report.reasons.append(f"SCHED_FIFO priority {priority!r} is not an integer")
        return
    try:
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
    except (AttributeError, OSError) as exc:
        report.reasons.append(f"SCHED_FIFO unsupported here ({exc})")
        return
    if not lo <= priority <= hi:
        report.reasons.append(f"SCHED_FIFO priority {priority} outside {lo}..{hi}")
        return
    try:
        # pid 0 = the calling thread on Linux (per-task scheduling), see module doc.
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        code = exc.errno or 0
        rtprio = _rlimit(resource.RLIMIT_RTPRIO)
        limit = _fmt_limit(rtprio) if rtprio is not None else "unknown"
        report.reasons.append(
            f"SCHED_FIFO {priority} refused ({_errname(code)}): RLIMIT_RTPRIO is {limit}; "
            f"needs CAP_SYS_NICE or LimitRTPRIO>={priority}"
        )
        return
    try:
        got = os.sched_getparam(0).sched_priority
        policy = os.sched_getscheduler(0)
    except OSError:
        got, policy = priority, os.SCHED_FIFO
    if policy == os.SCHED_FIFO:
        report.fifo_priority = got
    else:  # pragma: no cover - the kernel accepted but did not apply
        report.reasons.append(f"SCHED_FIFO {priority} accepted but policy is {policy}")


def _try_mlockall(libc: ctypes.CDLL | None, report: RtReport) -> None:
    """mlockall(MCL_CURRENT | MCL_FUTURE) for the whole process; record the outcome."""
    if libc is None:
        report.reasons.append("memory not locked: libc not loadable")
        return
    try:
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (AttributeError, OSError) as exc:
        report.reasons.append(f"memory not locked: mlockall unavailable ({exc})")
        return
    if rc == 0:
        report.memory_locked = True
        return
    code = ctypes.get_errno()
    memlock = _rlimit(resource.RLIMIT_MEMLOCK)
    limit = _fmt_limit(memlock, "bytes") if memlock is not None else "unknown"
    report.reasons.append(
        f"memory not locked ({_errname(code)}): RLIMIT_MEMLOCK is {limit}; "
        "needs CAP_IPC_LOCK or LimitMEMLOCK=infinity"
    )


def _try_timer_slack(libc: ctypes.CDLL | None, slack_ns: object, report: RtReport) -> None:
    """prctl(PR_SET_TIMERSLACK, slack_ns) on the calling thread; record and read back."""
    report.requested_timer_slack_ns = slack_ns if isinstance(slack_ns, int) else None
    if libc is None:
        report.reasons.append("timer slack unchanged: libc not loadable")
        return
    try:
        prctl = libc.prctl
        prctl.restype = ctypes.c_int
    except AttributeError as exc:
        report.reasons.append(f"timer slack unchanged: prctl unavailable ({exc})")
        return
    if slack_ns is None:
        pass
    elif not isinstance(slack_ns, int) or isinstance(slack_ns, bool) or slack_ns < 1:
        # 0 would mean "reset to the default" (50 us): refuse it explicitly.
        report.reasons.append(f"timer slack {slack_ns!r} ns invalid (need an integer >= 1)")
    else:
        rc = prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)
        if rc != 0:
            code = ctypes.get_errno()
            report.reasons.append(f"timer slack {slack_ns} ns refused ({_errname(code)})")
    rc = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    report.timer_slack_ns = rc if rc >= 0 else None


def _try_cpu_latency(latency_us: object, report: RtReport,
                     device: str = CPU_LATENCY_DEVICE) -> None:
    """Hold a CPU latency request of ``latency_us`` (replacing this process's earlier
    one); record the outcome."""
    if latency_us is None:
        return
    if not isinstance(latency_us, int) or isinstance(latency_us, bool) \
            or not 0 <= latency_us <= 2_000_000_000:
        report.reasons.append(f"CPU latency {latency_us!r} us invalid (need an integer >= 0)")
        return
    release_cpu_latency()
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        report.reasons.append(
            f"CPU latency unchanged: {device} not writable ({_errname(exc.errno or 0)}); "
            "needs write access to it (docs/install.md)")
        return
    try:
        os.write(fd, latency_us.to_bytes(4, sys.byteorder, signed=True))  # an s32
    except OSError as exc:
        os.close(fd)
        report.reasons.append(f"CPU latency {latency_us} us refused ({_errname(exc.errno or 0)})")
        return
    _cpu_latency_fd.append(fd)
    report.cpu_latency_us = latency_us


def configured_cpu_latency(latency_us: int) -> int | None:
    """``service.cpu_latency_us`` as :func:`setup_realtime`'s request: -1 (make none) is
    None."""
    return latency_us if latency_us >= 0 else None


def release_cpu_latency() -> None:
    """Drop this process's CPU latency request, if it holds one (the CPUs may halt when
    idle again)."""
    while _cpu_latency_fd:
        try:
            os.close(_cpu_latency_fd.pop())
        except OSError:
            pass


def setup_realtime(
    priority: int | None = 80, lock_memory: bool = True, timer_slack_ns: int | None = 1,
    cpu_latency_us: int | None = None,
) -> RtReport:
    """Try to make the calling thread real-time; report what was obtained, never raise.

    ``priority`` is the SCHED_FIFO priority for the calling thread (``None``: leave the
    policy alone). ``lock_memory`` asks for ``mlockall(MCL_CURRENT | MCL_FUTURE)``
    (process-wide). ``timer_slack_ns`` is set with ``prctl(PR_SET_TIMERSLACK)`` on the
    calling thread (``None``: leave it). ``cpu_latency_us``: hold a CPU latency request
    of that many microseconds while the process runs (``None``: none; see the module
    doc). Failures such as EPERM (no CAP_SYS_NICE, or
    RLIMIT_RTPRIO too low) and ENOMEM (RLIMIT_MEMLOCK too low) are caught and
    described in :attr:`RtReport.reasons`.
    """
    report = RtReport(thread_id=threading.get_native_id(), requested_priority=None)
    try:
        report.requested_priority = priority if isinstance(priority, int) else None
        report.lock_requested = bool(lock_memory)
        libc = _libc()
        _try_fifo(priority, report)
        if lock_memory:
            _try_mlockall(libc, report)
        _try_timer_slack(libc, timer_slack_ns, report)
        _try_cpu_latency(cpu_latency_us, report)
    except Exception as exc:  # the contract is "never raise"
        report.reasons.append(f"real-time set-up failed unexpectedly: {exc!r}")
    return report


def freeze_gc() -> int:
    """Collect once, then move every live object to the permanent generation.

    Call after start-up (config parsed, devices configured, buffers preallocated) so
    later collections only look at objects created by the running loop. Returns the
    number of frozen objects.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def pin_to_cpu(cpu: int, pid: int = 0, allowed: set[int] | None = None) -> str:
    """Pin ``pid`` (0: the calling thread, and what it starts later) to one CPU.

    ``cpu < 0`` leaves the affinity alone. ``allowed``: the CPUs it may use (default:
    its current affinity; a child of a pinned process passes its parent's original
    set). Never raises: returns one line for the start-up log saying what was done or
    why not (a CPU this machine does not have, or a refused call).
    """
    if cpu < 0:
        return "CPU affinity unchanged"
    try:
        if allowed is None:
            allowed = os.sched_getaffinity(pid)
    except (OSError, AttributeError) as e:
        return f"CPU affinity unchanged: cannot read it ({e})"
    if cpu not in allowed:
        return (f"CPU affinity unchanged: CPU {cpu} is not one of the CPUs allowed here "
                f"({', '.join(str(c) for c in sorted(allowed))})")
    try:
        os.sched_setaffinity(pid, {cpu})
    except OSError as e:
        return f"CPU affinity unchanged: pinning to CPU {cpu} refused ({_errname(e.errno or 0)})"
    return f"pinned to CPU {cpu}"
