"""flexserve.priority: a raised priority reaches the scheduler's autogroups only for a session leader."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from flexserve.priority import autogroup_nice

_CHILD = ("from flexserve.priority import autogroup_nice, lower_nice; allowed = lower_nice(5); "
          "print(allowed, autogroup_nice())")


def _run(new_session: bool) -> tuple[bool, int | None]:
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=30,
                         start_new_session=new_session, check=True).stdout.split()
    return out[0] == "True", None if out[1] == "None" else int(out[1])


@pytest.mark.live
@pytest.mark.skipif(autogroup_nice() is None, reason="not scheduled by an autogroup here")
def test_a_session_leader_takes_its_autogroup_along_and_a_shell_child_leaves_it() -> None:
    ours = autogroup_nice()
    allowed, group_nice = _run(new_session=True)
    if not allowed:
        pytest.skip("lowering the nice value is not permitted here (no CAP_SYS_NICE)")
    child_nice = max(-20, os.getpriority(os.PRIO_PROCESS, 0) - 5)
    assert group_nice == (child_nice if child_nice < 0 else 0)  # a new session's autogroup starts at 0
    allowed, group_nice = _run(new_session=False)
    assert allowed and group_nice == ours  # the session it shares with this test is left as it was


@pytest.mark.unit
@pytest.mark.parametrize("text", ["", "garbage", "/autogroup-3 nice x", "/autogroup-3 nice"])
def test_an_autogroup_file_that_does_not_apply_reads_as_none(tmp_path, monkeypatch, text: str) -> None:
    import flexserve.priority as priority

    path = tmp_path / "autogroup"
    path.write_text(text)
    monkeypatch.setattr(priority, "_AUTOGROUP", str(path))
    assert priority.autogroup_nice() is None
    assert priority.follow_in_autogroup() is False
