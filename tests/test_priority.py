"""flexserve.priority: a raised priority reaches the scheduler's autogroups only for a session leader."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.live

_CHILD = ("from flexserve.priority import lower_nice; allowed = lower_nice(5); "
          "print(allowed, open('/proc/self/autogroup').read().split()[-1])")


def _run(new_session: bool) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=30,
                         start_new_session=new_session, check=True).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not os.path.exists("/proc/self/autogroup"), reason="kernel without autogroups")
def test_a_session_leader_takes_its_autogroup_along_and_a_shell_child_leaves_it() -> None:
    with open("/proc/self/autogroup") as f:
        ours = int(f.read().split()[-1])
    allowed, group_nice = _run(new_session=True)
    if not allowed:
        pytest.skip("lowering the nice value is not permitted here (no CAP_SYS_NICE)")
    child_nice = max(-20, os.getpriority(os.PRIO_PROCESS, 0) - 5)
    assert group_nice == (child_nice if child_nice < 0 else 0)  # a new session's autogroup starts at 0
    allowed, group_nice = _run(new_session=False)
    assert allowed and group_nice == ours  # the session it shares with this test is left as it was
