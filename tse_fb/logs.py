"""One line per message on stderr, whole: ``prog: message``.

Every program's messages go through :func:`logger` (or :func:`write_line`), which
writes each line with a single ``write`` under one process-wide lock, so lines
from two threads (the receive thread, zenoh's callbacks, the stats thread) never
run together as ``print(..., file=sys.stderr)`` can (it writes the text and the
newline separately).
"""
from __future__ import annotations

import sys
import threading
from typing import Callable, TextIO

_LOCK = threading.Lock()


def write_line(text: str, stream: TextIO | None = None) -> None:
    """Write ``text`` and a newline in one piece to ``stream`` (``sys.stderr`` at call time), flushed."""
    out = sys.stderr if stream is None else stream
    line = text if text.endswith("\n") else text + "\n"
    with _LOCK:
        try:
            out.write(line)
            out.flush()
        except (ValueError, OSError):   # stderr closed at interpreter exit: nothing to tell
            pass


def logger(prog: str, stream: TextIO | None = None) -> Callable[[str], None]:
    """A ``log(message)`` callable writing ``"<prog>: <message>"`` lines through :func:`write_line`."""
    def log(message) -> None:
        write_line(f"{prog}: {message}", stream)
    log.prog = prog
    return log


__all__ = ["logger", "write_line"]
