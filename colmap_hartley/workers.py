"""Child processes that answer messages on pipes: the per-pair map's workers (`parallel`) and the
render worker (`export.worker`).

A child is ``python -m MODULE ARGS`` with this package first on its PYTHONPATH, so that it imports
the same code as its parent (also from a checkout that is not installed). Messages go on its stdin
and stdout either as length-prefixed pickles (`send_message`, `read_message`, `receive_message`) or
as JSON lines (`send_line`, `read_lines`; a prefix picks the replies out of what libraries print on
the same stdout). `Child.close` ends it: stdin closed (the child's loop ends at EOF), then killed if
it has not exited in time.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["Child", "child_env", "read_lines", "read_message", "receive_message", "send_line", "send_message"]

#: The folder that holds the `colmap_hartley` package.
PACKAGE_ROOT = str(Path(__file__).resolve().parents[1])
#: Seconds a child has to exit after its stdin closed before it is killed.
CLOSE_TIMEOUT_S = 5.0
_HEADER = 8  # bytes of a message's length


def child_env(*paths: str | None, **variables: str) -> dict[str, str]:
    """This process's environment with `variables` set and PYTHONPATH the package root, then `paths`
    (empty ones dropped, each once)."""
    env = dict(os.environ, **variables)
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(p for p in (PACKAGE_ROOT, *paths) if p))
    return env


class Child:
    """``python -m module *args`` with pipes on its stdin and stdout (text or bytes)."""

    def __init__(self, module: str, *args: str, env: dict[str, str], text: bool = False, stderr: int | None = None):
        self.proc = subprocess.Popen([sys.executable, "-m", module, *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=stderr, text=text, env=env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        """End the child: EOF on its stdin, then a kill after `CLOSE_TIMEOUT_S`."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=CLOSE_TIMEOUT_S)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def send_message(stream: IO[bytes], obj: Any) -> None:
    """`obj` pickled, after its length."""
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(len(data).to_bytes(_HEADER, "little"))
    stream.write(data)
    stream.flush()


def read_message(stream: IO[bytes]) -> bytes:
    """The next message's bytes (still pickled); EOFError when the other side closed its end."""
    header = stream.read(_HEADER)
    if len(header) < _HEADER:
        raise EOFError("the worker closed its output")
    size = int.from_bytes(header, "little")
    data = stream.read(size)
    if len(data) < size:
        raise EOFError("the worker's message was cut off")
    return data


def receive_message(stream: IO[bytes]) -> Any:
    """The next message, unpickled."""
    return pickle.loads(read_message(stream))


def send_line(stream: IO[str], obj: Any, prefix: str = "") -> None:
    """`obj` as one JSON line after `prefix`."""
    stream.write(prefix + json.dumps(obj) + "\n")
    stream.flush()


def read_lines(stream: IO[str], prefix: str = "") -> Iterator[Any]:
    """The JSON objects of the lines that start with `prefix`, until the stream ends."""
    for line in stream:
        if line.startswith(prefix):
            yield json.loads(line[len(prefix):])
