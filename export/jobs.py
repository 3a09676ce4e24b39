"""The exit status of a command-line job: the one place a command turns errors into text."""

from __future__ import annotations

import sys
from collections.abc import Callable

from edge.errors import GestureEdgeError


def exit_status(prog: str, job: Callable[[], object]) -> int:
    """Run ``job``; 0, or 2 with ``prog: <error>`` on stderr for an error of this package
    (the message names the value and the fix; a traceback would bury it). Other exceptions
    are bugs and propagate."""
    try:
        job()
    except GestureEdgeError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0
