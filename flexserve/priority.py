"""A lower nice value where the user may: what keeps a simulated device or the daemon in real time
beside busy neighbours without a real-time scheduling class (which could starve the host).

Linux lets root (or a process with CAP_SYS_NICE) lower its nice value; anyone else keeps the one it
was started with, and the call says so by returning False. Children inherit the value.
"""

from __future__ import annotations

import os

#: How much the simulator, the plant process and the demo lower their nice value where allowed:
#: enough that a CFS neighbour at nice 0 gets about a tenth of their CPU weight.
NICE_INCREMENT = 10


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
    return True
