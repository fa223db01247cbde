"""A lower nice value where the user may: what keeps a simulated device or the daemon in real time
beside busy neighbours without a real-time scheduling class (which could starve the host).

Linux lets root (or a process with CAP_SYS_NICE) lower its nice value; anyone else keeps the one it
was started with, and the call says so by returning False. Children inherit the value.

Autogroups. With ``kernel.sched_autogroup_enabled`` (the default of most desktop kernels) the
scheduler first shares the CPU between *sessions*, each weighted by its autogroup's nice value, and
only then between the processes of a session by theirs. A process's own nice value then counts for
nothing against a browser in another session. So a process that leads its own session (the
children of ``flexserve demo``, a systemd service) gives its autogroup its own nice value
(:func:`follow_in_autogroup`); a process started from a shell leaves the shell's session alone.

A process in a CPU cgroup of its own (a container, a systemd slice with the cpu controller) is
scheduled by that cgroup, not by an autogroup: the kernel then shows an empty
``/proc/self/autogroup`` and :func:`autogroup_nice` returns None.
"""

from __future__ import annotations

import os

#: How much the simulator, the plant process and the demo lower their nice value where allowed:
#: enough that a CFS neighbour at nice 0 gets about a tenth of their CPU weight.
NICE_INCREMENT = 10
_AUTOGROUP = "/proc/self/autogroup"


def lower_nice(increment: int = NICE_INCREMENT) -> bool:
    """Lower this process's nice value by ``increment`` (0..19); True if it was allowed."""
    if not 0 <= increment <= 19:
        raise ValueError(f"nice increment = {increment!r}: must be an integer 0..19")
    if increment == 0:
        return True
    try:
        os.nice(-increment)
    except OSError:  # not permitted: carry on as started
        return False
    follow_in_autogroup()
    return True


def autogroup_nice() -> int | None:
    """The nice value of this process's autogroup, or None where no autogroup schedules it (kernel
    option off, a CPU cgroup of its own, not Linux). Never raises."""
    try:
        with open(_AUTOGROUP) as f:
            fields = f.read().split()  # "/autogroup-1275 nice 0", or empty
    except OSError:
        return None
    if len(fields) != 3 or fields[1] != "nice":
        return None
    try:
        return int(fields[2])
    except ValueError:
        return None


def follow_in_autogroup() -> bool:
    """If this process leads its own session, runs at a nice value below 0 and is scheduled by an
    autogroup, give the autogroup that value (module docstring); True if it did. Never raises."""
    try:
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        if nice >= 0 or os.getsid(0) != os.getpid() or autogroup_nice() is None:
            return False
        with open(_AUTOGROUP, "w") as f:
            f.write(str(nice))
    except OSError:  # no autogroups (kernel option off, not Linux) or not permitted
        return False
    return True
