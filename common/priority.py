"""A process's CPU priority under Linux's autogroup scheduling (sched(7)).

With autogroups (``/proc/sys/kernel/sched_autogroup_enabled``, on by default in desktop kernels)
the processes of a session share one group, and the CPU is shared between groups first: a
process's nice value ranks it only within its group, the group's own nice value against the
others. A service that starts a session of its own (so a terminal's Ctrl-C reaches only its
parent) therefore needs its group's nice set too, or a busy program in another terminal gets as
much CPU as it does, whatever its nice value.
"""

from __future__ import annotations

import contextlib


def group_nice(pid: int | str = "self") -> int | None:
    """The nice value of a process's autogroup; None without autogroups (or the process gone)."""
    try:
        with open(f"/proc/{pid}/autogroup") as group:
            return int(group.read().split()[-1])  # "/autogroup-123 nice -10"
    except (OSError, ValueError, IndexError):
        return None


def set_group_nice(nice: int) -> None:
    """Give the calling process's autogroup ``nice`` where allowed (lower than the group's needs
    root or CAP_SYS_NICE; without autogroups there is nothing to set)."""
    with contextlib.suppress(OSError), open("/proc/self/autogroup", "w") as group:
        group.write(str(nice))
