"""Trajectory files are loaded off the loop thread, only from service.trajectory_dir, and
their contents are never quoted back (issue 11, finding 4)."""

from __future__ import annotations

import math
import os
import stat
import time

import numpy as np
import pytest

from tmrctl.firmware.control import reference
from tmrctl.firmware.runtime.trajectory_loader import LoadError, TrajectoryLoader, lexical_check

SECRET = "root:$6$SECRETHASHxyz:19000:0:99999"


def write_path(path, n=200) -> None:
    t = np.arange(n) * 0.1
    rows = "".join(f"{a:.3f},{math.cos(a / 4):.6f},{math.sin(a / 4):.6f}\n" for a in t)
    path.write_text("t,x,y\n" + rows)


def wait_result(loader: TrajectoryLoader, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        res = loader.poll()
        if res is not None:
            return res
        time.sleep(0.01)
    raise AssertionError("the loader never answered")


@pytest.fixture
def tdir(tmp_path):
    d = tmp_path / "trajectories"
    d.mkdir()
    return d


def test_a_file_loads_in_the_worker_and_samples_like_the_parser(tdir):
    write_path(tdir / "lap.csv")
    loader = TrajectoryLoader(str(tdir))
    try:
        t0 = time.perf_counter()
        seq = loader.submit("lap.csv")  # a bare name is looked up in the directory
        submit_s = time.perf_counter() - t0
        res = wait_result(loader)
        assert res.seq == seq and res.error == "" and res.trajectory is not None
        ref = reference.from_csv(tdir / "lap.csv")
        for t in (0.0, 0.004, 3.21, 10.0, 19.85, 40.0):
            a, b = res.trajectory.sample(t), list(ref.sample(t))
            b[2] = math.atan2(math.sin(b[2]), math.cos(b[2]))
            assert max(abs(p - q) for p, q in zip(a, b, strict=True)) < 1e-9
        assert res.trajectory.name == "lap.csv"
        assert submit_s < 0.05  # a queue put, not a load
        assert loader.status()["last"]["ok"] is True
    finally:
        loader.close()


def test_fifo_device_directory_and_escapes_are_refused_without_blocking(tdir, tmp_path):
    os.mkfifo(tdir / "pipe.csv")  # nobody ever writes to it
    os.mknod(tdir / "zero.csv", stat.S_IFCHR | 0o600, os.makedev(1, 5))  # /dev/zero
    (tdir / "sub.csv").mkdir()
    outside = tmp_path / "outside.csv"
    write_path(outside)
    os.symlink(outside, tdir / "link.csv")
    os.symlink("/etc/shadow", tdir / "shadow.csv")
    loader = TrajectoryLoader(str(tdir))
    cases = {f"{tdir}/pipe.csv": "FIFO", f"{tdir}/zero.csv": "device",
             f"{tdir}/sub.csv": "directory", f"{tdir}/link.csv": "outside",
             f"{tdir}/shadow.csv": "outside", "/etc/shadow": "outside",
             f"{tdir}/../outside.csv": "outside", f"{tdir}/missing.csv": "No such file"}
    try:
        for name, why in cases.items():
            t0 = time.monotonic()
            loader.submit(name)
            res = wait_result(loader, timeout=5.0)
            assert res.trajectory is None and why in res.error, (name, res.error)
            assert name in res.error  # named as the operator gave it
            assert time.monotonic() - t0 < 3.0
    finally:
        loader.close()


def test_errors_never_quote_the_file(tdir):
    (tdir / "a.csv").write_text(SECRET + "\n")  # a header that is a secret
    (tdir / "b.csv").write_text("t,x,y\n0,0,0\n1," + SECRET + ",2\n")
    (tdir / "c.csv").write_text("t,x,y\n0,0,0\n1,1\n" + SECRET + "\n")
    loader = TrajectoryLoader(str(tdir))
    try:
        for name in ("a.csv", "b.csv", "c.csv"):
            loader.submit(name)
            res = wait_result(loader)
            assert res.trajectory is None and name in res.error
            assert "SECRET" not in res.error and "root" not in res.error, res.error
            assert "line" in res.error  # still names where
    finally:
        loader.close()


def test_size_and_time_limits(tdir):
    write_path(tdir / "lap.csv", n=2000)
    small = TrajectoryLoader(str(tdir), max_bytes=1000)
    slow = TrajectoryLoader(str(tdir), timeout_s=0.05)
    try:
        small.submit("lap.csv")
        res = wait_result(small)
        assert res.trajectory is None and "more than the 1000 allowed" in res.error
        slow.submit("lap.csv")
        res = wait_result(slow)
        assert res.trajectory is None and "not loaded within 0.05 s" in res.error
        with pytest.raises(LoadError, match="outside"):
            small.load_now("/etc/passwd")
    finally:
        small.close()
        slow.close()


@pytest.mark.parametrize(("name", "why"), [
    ("/etc/shadow", "outside"), ("rel/x.csv", "absolute"), ("/t/../etc/x.csv", "outside"),
    ("/t", "outside"), ("a\x00b", "not a usable path")])
def test_lexical_check_needs_no_file_system(name, why):
    assert why in lexical_check(name, "/t")
    assert lexical_check("/t/ok.csv", "/t") is None and lexical_check("ok.csv", "/t") is None
    assert "disabled" in lexical_check("/t/ok.csv", "")
