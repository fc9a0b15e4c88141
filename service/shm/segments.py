"""POSIX shared-memory segments as the rotation ring and the preview slot use them.

One mapping helper (``Shm``: ``shm_open`` + ``mmap``, unknown to ``multiprocessing``'s resource
tracker), unlinking, the instance-name rule (``check_instance``) and the removal of a segment a
crashed owner left behind (``remove_stale_segment``, ``sweep_stale``). Both layouts keep a magic
number and their owner's pid in int64 words of their header; that is all this module reads.
"""

from __future__ import annotations

import enum
import importlib
import mmap
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "SHM_DIR",
    "HandleState",
    "Shm",
    "check_instance",
    "pid_alive",
    "remove_stale_segment",
    "segment_name",
    "shm_unlink",
    "sweep_stale",
]

#: Where Linux shows POSIX shared-memory segments as files.
SHM_DIR = Path("/dev/shm")

_INSTANCE = re.compile(r"[a-z0-9](?:[a-z0-9-]{0,30}[a-z0-9])?")

# shm_open/shm_unlink, as multiprocessing.shared_memory calls them (no public binding exists)
_posixshmem: Any = importlib.import_module("_posixshmem")


class HandleState(enum.Enum):
    """Life of a handle on a segment (a ring's or a preview slot's): usable until ``close()``,
    which is final."""

    OPEN = "open"
    CLOSED = "closed"


def segment_name(instance: str, what: str) -> str:
    """The shared-memory name of an instance's segment: ``jointangles-<instance>-<what>``."""
    return f"jointangles-{check_instance(instance)}-{what}"


def check_instance(instance: str) -> str:
    """``instance`` when it may name segments: 1-32 characters of ``[a-z0-9-]``, starting and
    ending with a letter or digit; ``ValueError`` otherwise."""
    if not isinstance(instance, str) or not _INSTANCE.fullmatch(instance):
        raise ValueError(f"instance: expected 1-32 characters of [a-z0-9-], starting and ending "
                         f"with a letter or digit, got {instance!r}")
    return instance


class Shm:
    """A POSIX shared-memory segment mapped into this process, unknown to any resource tracker.

    Not ``multiprocessing.shared_memory.SharedMemory``: on 3.11 that registers the segment with
    the resource tracker also on attach (gh-82300), and unregistering right after attaching
    races when processes share a tracker (spawned children do): REGISTER, REGISTER,
    UNREGISTER, UNREGISTER makes the tracker print a KeyError traceback. ``track=False`` comes
    only with 3.13.
    """

    def __init__(self, name: str, *, create: bool = False, size: int = 0) -> None:
        flags = os.O_RDWR | (os.O_CREAT | os.O_EXCL if create else 0)
        fd: int = _posixshmem.shm_open("/" + name, flags, mode=0o600)
        try:
            if create:
                os.ftruncate(fd, size)
            self.size = os.fstat(fd).st_size
            if self.size == 0:
                raise ValueError(f"shared memory {name!r} is empty: its creator died before sizing it")
            self.mm = mmap.mmap(fd, self.size)  # keeps its own descriptor
        except BaseException:
            if create:
                shm_unlink(name)
            raise
        finally:
            os.close(fd)
        self.name = name
        self.buf = memoryview(self.mm)

    def close(self) -> None:
        self.buf.release()
        self.mm.close()


def shm_unlink(name: str) -> bool:
    """Remove the segment ``name``; False if there is none."""
    try:
        _posixshmem.shm_unlink("/" + name)
    except FileNotFoundError:
        return False
    return True


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_segment(name: str, *, what: str, magic: int, header_bytes: int, magic_word: int,
                         owner_word: int) -> None:
    """Unlink the shared-memory segment ``name`` unless the owner recorded in its header (int64
    word ``owner_word``, valid when word ``magic_word`` holds ``magic``) is alive; a live owner
    raises ``FileExistsError``."""
    try:
        shm = Shm(name)
    except FileNotFoundError:
        return
    except ValueError:  # empty: its creator died before sizing it
        shm_unlink(name)
        return
    owner = 0
    if shm.size >= header_bytes:
        head = shm.buf[:header_bytes].cast("q")
        if head[magic_word] == magic:
            owner = head[owner_word]
        head.release()
    shm.close()
    if owner != os.getpid() and pid_alive(owner):
        raise FileExistsError(f"{what} {name!r} belongs to a running owner (pid {owner}): "
                              f"use another instance name, or stop that process")
    shm_unlink(name)


def sweep_stale(pattern: str, remove: Callable[[str], None]) -> list[str]:
    """Apply ``remove(name)`` (a layout's stale-segment check) to every segment in ``SHM_DIR``
    whose name matches the glob ``pattern``; the names removed. A segment whose owner is alive
    is left (its ``FileExistsError`` is swallowed), so this is safe beside a running service."""
    removed = []
    for path in sorted(SHM_DIR.glob(pattern)):
        try:
            remove(path.name)
        except FileExistsError:
            continue
        removed.append(path.name)
    return removed
