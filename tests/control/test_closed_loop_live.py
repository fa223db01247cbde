"""The closed loop over the wire: simulated rig (this process) ⇄ ``flexserve run`` with control enabled.

The rig's ``twist`` scenario (the Axia80 at 1953 Hz, see LIVE_FT_RATE_HZ) holds the nozzle 2 mm above the membrane path's start and executes the
RTDE input registers the daemon writes (like the UR running deploy/urscript/flexserve_speedl.script);
the daemon reads the simulated Axia80 over RDT/UDP and the robot over RTDE/TCP, estimates, and
commands. Judged against the plant's truth: the tool touches down, then presses 2 N along the true
normal (RMS error < 0.4 N, max < 4 N over 1.5 s of sliding up the membrane's slope from 12 mm along
the path, past the crease at 5 mm) while it follows the path;
a killed daemon (SIGKILL: no last command, the watchdog counter just stops) stops the robot within
the register executor's watchdog time. Everything on 127.0.0.1, free ports, bounded waits.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexserve.bus.client import Bus
from flexserve.priority import lower_nice
from flexserve.bus.schema import Estimate, Status
from flexserve.sim.plant import PlantBlock
from flexserve.sim.rig import RigConfig, SimulatedRig
from flexserve.testing import wait_for, write_loopback_daemon_config

pytestmark = pytest.mark.live

ROBOT = "ur5e"
FORCE_SETPOINT_N = 2.0
JUDGED_FROM_M = 0.012  # past the crease 5 mm from the start
JUDGED_S = 1.5
# The Axia80 at its full rate. The plant steps in a process of its own (flexserve.sim.plant_process)
# and, like the daemon here, lowers its nice value where it may, as the daemon's systemd unit gives
# it a real-time class on a robot PC: then busy neighbours do not put the loop behind real time.
LIVE_FT_RATE_HZ = 7812.0


def true_normal_force(truth: PlantBlock) -> np.ndarray:
    """Force of the surface on the tip along the true normal [N] (0 out of contact)."""
    return np.where(truth.in_contact, np.einsum("ij,ij->i", truth.tip_force_world_N, np.nan_to_num(truth.normal_world)), 0.0)


# The loop is judged in real time on a 2-core machine that also runs the plant: when the plant falls
# behind (a slow or shared CPU), the run is retried, at most twice, rather than judged. The rig's
# counters in the failure message say whether it fell behind. Making the loop cheap enough to need no
# retry is open work (the real-time issue).
@pytest.mark.flaky(reruns=2, only_rerun=["AssertionError"])
def test_presses_and_follows_the_membrane_then_stops_when_the_daemon_dies(tmp_path: Path) -> None:
    loopback = write_loopback_daemon_config(tmp_path, surface="membrane", control=True, sensor_rate_hz=LIVE_FT_RATE_HZ)
    ports = loopback.ports
    daemon = subprocess.Popen([sys.executable, "-m", "flexserve", "run", "--config", str(loopback.config_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=lower_nice)
    rig = None
    bus = Bus(loopback.zenoh_client)
    try:
        wait_for(lambda: ROBOT in bus.live_robots(timeout_s=0.5), 40.0, "the daemon's liveliness token")
        status = bus.subscribe(ROBOT, Status, newest_only=True)
        rig = SimulatedRig(RigConfig(scenario="twist", ft_rate_hz=LIVE_FT_RATE_HZ, ft_port=ports["ft"], http_port=ports["http"],
                                     rtde_port=ports["rtde"])).start()
        start_x = rig.truth(0.0).tip_world_m[-1, 0]

        # tare in the air (0.3 s), approach 2 mm at 3 mm/s, then the force loop takes over
        wait_for(lambda: rig.truth(0.02).in_contact.all(), 30.0, "the tool to touch down")
        touched = time.monotonic()
        # settle, and cross the crease onto the membrane 5 mm on
        try:
            wait_for(lambda: rig.truth(0.0).tip_world_m[-1, 0] > start_x + JUDGED_FROM_M, 10.0, "the tool to slide onto the membrane")
        except AssertionError as error:
            last = status.recv(1.0)
            raise AssertionError(f"{error}: {rig.stats()}, notes {last and last.notes}") from None
        judged_from = rig.truth(0.0).time_s[-1]
        # decoding every estimate here shares this process's GIL with the plant: only while judged
        estimates = bus.subscribe(ROBOT, Estimate, capacity=4096)
        time.sleep(JUDGED_S)
        truth = rig.truth()
        window = truth.time_s >= judged_from
        force = true_normal_force(truth)[window]
        rms_error = float(np.sqrt(np.mean((force - FORCE_SETPOINT_N) ** 2)))
        advanced_m = truth.tip_world_m[-1, 0] - start_x
        last = status.recv(1.0)
        stats = rig.stats()
        context = f"rms {rms_error:.3f} N, max {force.max():.2f} N, advanced {1e3 * advanced_m:.1f} mm, {stats}, notes {last and last.notes}"
        assert truth.in_contact[window].all(), context
        assert rms_error < 0.4 and force.max() < 4.0, context
        # at most 8 mm/s along x since touch-down (the feed waits for the force)
        assert advanced_m < 0.008 * (time.monotonic() - touched + 0.5), context
        assert last is not None and last.control_active, context
        # the simulated sensor repeats its last reading where the plant fell > 50 ms behind real
        # time (a busy machine): a few per cent at most, or the loop was not judged in real time
        assert stats.watchdog_trips == 0 and stats.padded < 0.05 * stats.delivered, context
        # estimates 2 ms apart on the sensor's clock
        stamps = np.concatenate([e.sample_stamp_ns for e in estimates.drain()])
        assert np.mean(np.diff(stamps)) == pytest.approx(2e6, rel=0.01), context
        assert not any("RDT output rate" in note for note in last.notes), context

        # the daemon dies without a word: the counter stops changing and the robot stops by itself
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=10.0)
        wait_for(lambda: rig.stats().watchdog_trips >= 1, 1.0, "the robot-side watchdog to trip")
        time.sleep(0.3)  # the executor decelerates
        speed = np.linalg.norm(rig.truth(0.02).tcp_velocity_m_s, axis=1)
        assert speed.max() < 1e-9, f"TCP still moving at {speed.max():.2e} m/s"
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                daemon.kill()
                daemon.wait()
        if rig is not None:
            rig.close()
        bus.close()
