"""Argument types shared by every ``tmrctl`` command: a number on the command line is
finite and in range, or the command stops before doing anything with one line naming the
option and what is allowed (argparse's ``prog: error: argument --X: ...``, exit 2).

A duration or a timeout that is NaN, infinite, zero or negative would make a loop that
never ends or ends at once; these types refuse them where they are parsed.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import NoReturn


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, but a usage error is one line (``prog: error: ...``, exit 2);
    the usage text stays available with ``--help``."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


MAX_SECONDS = 1e9  # ~31 years: beyond any run, below what time.sleep/settimeout accept


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def finite(text: str) -> float:
    """A finite number (e.g. a window bound ``--from S``)."""
    return _number(text)


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    v = _number(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is negative; allowed: a number >= 0")
    return v


def seconds(text: str) -> float:
    """A duration or timeout: finite, > 0 and at most MAX_SECONDS."""
    v = _number(text)
    if not 0.0 < v <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duration; allowed: seconds "
                                         f"> 0 and <= {MAX_SECONDS:g}")
    return v


def positive(text: str) -> float:
    """A finite number > 0 (a size, a rate)."""
    v = _number(text)
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number > 0")
    return v


def port(text: str) -> int:
    """A TCP/UDP port number, 0 (any free port) to 65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a port number") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{v} is not a port; allowed: 0 to 65535")
    return v


def output_file_problem(path: str | Path) -> str | None:
    """Why a file cannot be written at ``path`` (checked before a run, so the run is not
    lost at its end), or None. Nothing is created."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        return f"{path}: is a directory"
    if not parent.is_dir():
        return f"{path}: directory {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return f"{path}: not writable"
    return None


def output_dir_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be used (or made) as an output directory, or None."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{path}: not a directory"
    q = p
    while not q.exists():  # the nearest existing ancestor must be a writable directory
        q = q.parent
    if not q.is_dir():
        return f"{path}: {q} is not a directory"
    if not os.access(q, os.W_OK | os.X_OK):
        return f"{path}: {q} is not writable"
    return None
