"""Fresh mode's walls (``harness replay --isolate --fresh``): what keeps one episode's worker
from leaving anything for the next one's.

The agent's process (``harness.runtime.agent_child``) makes the agent, then forks one worker
per episode. A fork shares nothing by itself but what the process held before it: open file
descriptors, shared memory mappings, child processes. Each worker therefore, before it reads
its first message:

- closes every file descriptor but the protocol's two and stderr (``close_inherited``): a
  pipe or socket made before the first fork would otherwise join every worker;
- refuses to run if the process holds a writable shared memory mapping (``shared_writable``),
  which every fork would share;
- restricts itself with Linux Landlock (``restrict``): no file may be written, created,
  removed or renamed anywhere, no TCP port bound or connected, no abstract unix socket or
  signal reach outside its own domain (ptrace of the process that forks it included). Files
  are still read (an agent loads its modules).

The forking process is a child subreaper (``become_subreaper``) and, once a worker has
exited, kills every process left under it (``sweep``) before it forks the next one, so a
worker cannot leave a process behind to hand its memory on. Then it tells the harness, over
a pipe of its own that no worker holds, that the old worker and everything it started are
gone: whatever the harness then finds unread on the protocol pipe was written by the old
worker after its episode ended, and stops the run (``harness.runtime.isolate``).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import time

#: prctl(2) options.
_PR_SET_PDEATHSIG = 1
_PR_SET_NO_NEW_PRIVS = 38
_PR_SET_CHILD_SUBREAPER = 36
# Landlock (linux/landlock.h); the three system calls have one number on every architecture.
_SYS_CREATE_RULESET, _SYS_RESTRICT_SELF = 444, 446
_CREATE_RULESET_VERSION = 1
# LANDLOCK_ACCESS_FS_*: every right that changes the file tree or a file's content.
_FS_WRITE = ((1 << 1) | (1 << 4) | (1 << 5) | (1 << 6) | (1 << 7) | (1 << 8) | (1 << 9)
             | (1 << 10) | (1 << 11) | (1 << 12))
_FS_REFER, _FS_TRUNCATE = 1 << 13, 1 << 14  # ABI 2, 3
_NET_TCP = (1 << 0) | (1 << 1)  # bind, connect (ABI 4)
_SCOPE = (1 << 0) | (1 << 1)  # abstract unix sockets, signals (ABI 6)


class _RulesetAttr(ctypes.Structure):
    _fields_ = [("handled_access_fs", ctypes.c_uint64), ("handled_access_net", ctypes.c_uint64),
                ("scoped", ctypes.c_uint64)]


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def landlock_abi() -> int:
    """The kernel's Landlock ABI version; 0 where there is none (not Linux, too old, off)."""
    if not sys.platform.startswith("linux"):
        return 0
    try:
        abi = int(_libc().syscall(_SYS_CREATE_RULESET, None, 0, _CREATE_RULESET_VERSION))
    except (OSError, AttributeError):
        return 0
    return max(abi, 0)


def restrict() -> None:
    """Forbid this process (and what it starts) to write any file, bind or connect TCP, and
    reach abstract unix sockets or signal processes outside it (as far as the kernel's
    Landlock ABI goes: version 1 restricts files only). Raises OSError where it cannot."""
    abi = landlock_abi()
    if abi < 1:
        raise OSError("Linux Landlock is not available to this process")
    fs = _FS_WRITE | (_FS_REFER if abi >= 2 else 0) | (_FS_TRUNCATE if abi >= 3 else 0)
    attr = _RulesetAttr(fs, _NET_TCP if abi >= 4 else 0, _SCOPE if abi >= 6 else 0)
    size = 24 if abi >= 6 else 16 if abi >= 4 else 8
    libc = _libc()
    fd = int(libc.syscall(_SYS_CREATE_RULESET, ctypes.byref(attr), size, 0))
    if fd < 0:
        raise OSError(ctypes.get_errno(), "landlock_create_ruleset")
    try:
        if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")
        if int(libc.syscall(_SYS_RESTRICT_SELF, fd, 0)) != 0:
            raise OSError(ctypes.get_errno(), "landlock_restrict_self")
    finally:
        os.close(fd)


def close_inherited(keep: set[int]) -> None:
    """Close every open file descriptor of this process but ``keep``."""
    for name in os.listdir("/proc/self/fd"):
        fd = int(name)
        if fd not in keep:
            try:
                os.close(fd)
            except OSError:
                pass  # the listing's own descriptor, closed already


def shared_writable() -> list[str]:
    """This process's writable shared memory mappings (``/proc/self/maps``)."""
    out = []
    with open("/proc/self/maps") as f:
        for line in f:
            parts = line.split()
            if len(parts) > 1 and "w" in parts[1] and "s" in parts[1]:
                out.append(" ".join(parts[:1] + parts[5:]))
    return out


def die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        _libc().prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def become_subreaper() -> None:
    """Orphans of this process's children become its children (and ``sweep`` finds them)."""
    if _libc().prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_CHILD_SUBREAPER)")


def _children(pid: int) -> list[int]:
    """The children of process ``pid`` (this one): its main thread's ``children`` file
    (orphans reparented to a subreaper are its children too), else a scan of ``/proc``."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        pass
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # the field after the command (which may hold spaces and parentheses) is the state,
        # then the parent's pid
        fields = stat[stat.rfind(")") + 2:].split()
        if len(fields) > 1 and int(fields[1]) == pid:
            out.append(int(name))
    return out


def sweep() -> None:
    """Kill and reap every process left under this one (a subreaper: its workers' orphans)."""
    me = os.getpid()
    for _ in range(100):
        left = _children(me)
        if not left:
            return
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for pid in left:
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass
        time.sleep(0.001)
    raise OSError("processes left by an episode's worker keep coming back")
