"""CPU time of processes and threads from Linux's /proc, shared by the benchmarks."""

from __future__ import annotations

import os
from pathlib import Path

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _stat_fields(path: str | Path) -> list[str]:
    """The fields of a /proc .../stat file after the command name (which may hold spaces)."""
    text = Path(path).read_text()
    return text[text.rindex(")") + 2:].split()


def cpu_s(pid: int, tid: int | None = None) -> float:
    """utime + stime of a live process (or one of its threads) [s] (OSError once it is gone)."""
    fields = _stat_fields(f"/proc/{pid}/stat" if tid is None else f"/proc/{pid}/task/{tid}/stat")
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S


def thread_cpu_s(pid: int) -> dict[int, float]:
    """utime + stime of each thread of a live process [s], by thread id."""
    return {int(tid): cpu_s(pid, int(tid)) for tid in os.listdir(f"/proc/{pid}/task")}


def descendants(root: int) -> dict[int, str]:
    """pid -> command line of ``root`` and every process below it."""
    children: dict[int, list[int]] = {}
    names: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int(_stat_fields(entry / "stat")[1])
            names[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = {}, [root]
    while todo:
        pid = todo.pop()
        out[pid] = names.get(pid, "?")
        todo += children.get(pid, [])
    return out


def tree_cpu_s(pids: dict[int, str] | list[int]) -> dict[int, float]:
    """utime + stime of each of ``pids`` still alive [s] (e.g. the processes of :func:`descendants`)."""
    out = {}
    for pid in pids:
        try:
            out[pid] = cpu_s(pid)
        except OSError:
            pass
    return out
