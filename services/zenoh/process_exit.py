"""Leave a process that opened Zenoh sessions without the interpreter's finalization.

Zenoh's own threads call into Python (subscriber callbacks, query replies, liveliness). One that
does so while the interpreter finalizes either aborts the process (SIGABRT, "FATAL: exception not
rethrown") after its work is done, so the exit code lies, or blocks on the GIL while the main
thread waits on Zenoh's runtime, so the process never ends and a parent waiting on it (or on a
pipe it inherited) waits too. Every entry point that may have a session open ends here instead.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import NoReturn

__all__ = ["leave"]


def leave(code: int) -> NoReturn:
    """Flush what was written, close logging's handlers as a normal exit would, then `os._exit`."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing left to write
            pass
    os._exit(code)
