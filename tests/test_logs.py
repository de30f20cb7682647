"""Log lines from concurrent threads stay whole (issue 10, item 7)."""
import ast
import re
import sys
import threading
import time
from pathlib import Path

from tse_fb.logs import logger, write_line

ROOT = Path(__file__).resolve().parents[1]


class SlowStream:
    """A stream that yields the GIL inside every write, as a busy terminal or pipe does."""

    def __init__(self):
        self.parts = []

    def write(self, s):
        time.sleep(0)
        self.parts.append(s)
        return len(s)

    def flush(self):
        pass


def test_lines_from_two_threads_stay_whole(monkeypatch):
    stream = SlowStream()
    monkeypatch.setattr(sys, "stderr", stream)
    logs = [logger("mocap"), logger("control")]

    def run(k):
        for i in range(300):
            logs[k](f"thread {k} line {i} " + "x" * 40)

    threads = [threading.Thread(target=run, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lines = "".join(stream.parts).splitlines()
    assert len(lines) == 600
    pattern = re.compile(r"^(mocap: thread 0|control: thread 1) line \d+ x{40}$")
    assert all(pattern.match(line) for line in lines), [l for l in lines if not pattern.match(l)][:3]


def test_write_line_survives_a_closed_stream():
    class Closed:
        def write(self, s):
            raise ValueError("I/O operation on closed file")

        def flush(self):
            pass
    write_line("anything", Closed())


def test_no_program_prints_to_stderr_directly():
    offenders = []
    for folder in ("tse_fb", "bridges", "programs"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "logs.py":
                continue
            text = path.read_text()
            for node in ast.walk(ast.parse(text)):  # a call over several lines counts too
                if isinstance(node, ast.Call) and any(
                        k.arg == "file" and ast.unparse(k.value) == "sys.stderr" for k in node.keywords) and (
                        isinstance(node.func, ast.Name) and node.func.id == "print"):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
            for n, line in enumerate(text.splitlines(), 1):
                if "sys.stderr.write(" in line:
                    offenders.append(f"{path.relative_to(ROOT)}:{n}")
    assert not offenders, offenders
