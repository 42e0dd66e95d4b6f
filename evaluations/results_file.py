"""The results file of ``recal eval``: one JSON record per line, appended as episodes finish.

A long evaluation is stopped, killed and run again, so the file is built for it:

- Each record goes out as one ``os.write`` of one whole line on an ``O_APPEND`` descriptor,
  then ``fsync``: a reader sees whole records, and a kill can at worst cut the very last line.
- A torn last line (no newline after it, and no whole JSON object) is dropped with a ``TornRecordWarning``, and the
  writer cuts it off before appending: its episode simply runs again. A bad line anywhere
  else is not a kill's doing and is refused, naming the file and the line.
- One run per file: the writer holds an exclusive ``fcntl.flock`` on ``<file>.lock`` while it
  runs. A second ``recal eval`` on the same ``--out`` refuses at once with one line naming the
  lock (rather than wait: it would only find the episodes done, or run them twice over).
  The operating system drops the lock when its holder exits, killed or not.
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from pathlib import Path


class TornRecordWarning(UserWarning):
    """The last line of a results file was cut short (a kill during its write) and is dropped."""


def _parse(line: bytes) -> dict | None:
    """The record a whole line holds; None for a line that is not one."""
    try:
        record = json.loads(line)
    except ValueError:
        return None
    return record if isinstance(record, dict) else None


def _good_prefix(path: Path) -> tuple[list[dict], int]:
    """The records of ``path`` and the byte length of the text they come from. What follows the
    last newline is either a whole record that lacks its newline (kept; a file written by
    hand) or a torn line (no proper prefix of a JSON object is one): dropped, with a warning.
    A bad line before it raises ValueError naming it."""
    if not path.exists():
        return [], 0
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    records = []
    for number, line in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if line.strip():
            record = _parse(line)
            if record is None:
                raise ValueError(f"results: {path} line {number} is not a JSON record")
            records.append(record)
    tail = data[end:]
    if tail.strip():
        record = _parse(tail)
        if record is None:
            warnings.warn(f"{path}: its last line is cut short (a kill during its write); dropped, its episode "
                          "runs again", TornRecordWarning, stacklevel=3)
        else:
            records.append(record)
            end = len(data)
    return records, end


def read_records(path: str | Path) -> list[dict]:
    """The whole records of a results file (a torn last line dropped, with a warning)."""
    return _good_prefix(Path(path))[0]


class ResultsFile:
    """The locked, append-only results file of one run (a context manager).

    On entry: takes the lock (``ValueError`` naming it when another run holds it), reads the
    records already there (``records``) and cuts a torn last line off. ``append`` writes one.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.records: list[dict] = []
        self._lock_fd: int | None = None
        self._fd: int | None = None

    def __enter__(self) -> "ResultsFile":
        self._lock_fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._lock_fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(self._lock_fd)
            self._lock_fd = None
            raise ValueError(f"out: {self.lock_path} is held by another recal eval (pid {holder}) on this "
                             "folder; wait for it to finish or choose another --out") from None
        os.ftruncate(self._lock_fd, 0)
        os.pwrite(self._lock_fd, f"{os.getpid()}\n".encode(), 0)
        try:
            self.records, end = _good_prefix(self.path)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            if os.fstat(self._fd).st_size > end:
                os.ftruncate(self._fd, end)  # the torn line goes; O_APPEND writes after what is left
            elif end and not self.path.read_bytes().endswith(b"\n"):
                os.write(self._fd, b"\n")  # a whole last record without its newline: end its line
        except BaseException:
            self.__exit__()
            raise
        return self

    def append(self, record: dict) -> None:
        """Write ``record`` as one line, in one write, and make it durable."""
        if self._fd is None:
            raise RuntimeError("ResultsFile.append: outside its with-block")
        line = (json.dumps(record) + "\n").encode()
        written = os.write(self._fd, line)
        if written != len(line):  # a regular file takes it whole unless the disk is full
            raise OSError(f"{self.path}: wrote {written} of {len(line)} bytes (disk full?)")
        os.fsync(self._fd)

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None
