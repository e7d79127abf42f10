"""How the host tools run: a user-facing error is one line per problem and an exit code,
never a traceback; Ctrl-C is exit 130; warnings raised on the way are printed once each."""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable

from tmrctl.host.log.load import LogError


class ToolError(Exception):
    """A failure the user can act on: its message is printed, ``code`` is the exit code."""

    def __init__(self, msg: str, code: int = 2) -> None:
        super().__init__(msg)
        self.code = code


def run_tool(prog: str, body: Callable[[argparse.Namespace], int], args: argparse.Namespace,
             already_said: str | None = None) -> int:
    """``body(args)``'s exit code; a LogError or ToolError becomes ``prog: error: ...``
    lines and its code (2 for a LogError). Warnings are printed afterwards, once each,
    except those containing ``already_said`` (reported by the body itself)."""
    error = ""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = body(args)
        except (LogError, ToolError) as e:
            error = str(e)
            for line in error.splitlines():
                print(f"{prog}: error: {line}", file=sys.stderr)
            code = e.code if isinstance(e, ToolError) else 2
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            code = 130
    for text in dict.fromkeys(str(w.message) for w in caught):
        if already_said is not None and already_said in text:
            continue
        if error and text.split(": ", 1)[0] in error:
            continue  # a warning about the file the error already names
        print(f"{prog}: warning: {text}", file=sys.stderr)
    return code
