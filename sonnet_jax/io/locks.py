"""Exclusive lock files shared by every command that writes a directory (and by sweep points).

A lock is a file held with ``fcntl.flock``: the kernel gives it to at most one process and takes it
back when that process dies (kill -9 included), so a lock can never be left "stale" and there is
nothing to break, no race between breakers and no heartbeat thread. The file holds the holder's
pid, host and start time, for messages only.

Acquire: open (create) the file, ``flock(LOCK_EX | LOCK_NB)``, then check that the path still names
the inode we locked (a releasing holder unlinks it; a process that opened the old inode retries).
Release: unlink while still holding, then close. On a network file system flock works where the
client maps it to byte-range locks (Linux NFSv4 does); a lock file left by a dead holder is simply
acquired by the next process.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FileLock:
    """``FileLock(path).try_acquire()`` -> bool; ``acquire()`` waits when ``wait=True``;
    ``release()``; also a context manager (raises RuntimeError when it cannot take the lock)."""

    def __init__(self, path: str | os.PathLike, wait: bool = False, poll: float = 0.2):
        self.path, self.wait, self.poll = Path(path), wait, poll
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def try_acquire(self) -> bool:
        if self._fd is not None:
            return True
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(20):  # retries only when a releasing holder unlinked the file under us
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return False
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}).encode())
            self._fd = fd
            return True
        return False

    def acquire(self) -> bool:
        while not self.try_acquire():
            if not self.wait:
                return False
            time.sleep(self.poll)
        return True

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def is_stale(self) -> bool:
        """True when nobody holds the lock (no file, or a file no live process has locked)."""
        if self._fd is not None:
            return False
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CLOEXEC)
        except FileNotFoundError:
            return True
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        finally:
            os.close(fd)
        return True

    def describe_holder(self) -> str:
        try:
            info = json.loads(self.path.read_text())
            return f"pid {info.get('pid')} on {info.get('host')}, since {time.ctime(info.get('time', 0))}"
        except (OSError, ValueError):
            return "holder unknown"

    def __enter__(self):
        if not self.acquire():
            raise RuntimeError(f"{self.path}: held by another process ({self.describe_holder()})")
        return self

    def __exit__(self, *exc):
        self.release()
