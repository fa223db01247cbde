"""Recording, replay and tool calibration.

``flexserve record`` (:mod:`.record`) writes every message of a daemon into an MCAP file that
Foxglove and the MCAP tools open (:mod:`.mcap_io`, schemas from the message definitions:
:mod:`.schemas`); ``flexserve replay`` (:mod:`.replay`) reruns the estimators on a recording
through the daemon's own per-block step (:mod:`flexserve.core.step`) or republishes it on Zenoh;
``flexserve calibrate`` (:mod:`.calibrate`) identifies the nozzle's EI, first natural frequency,
mass per length and damping from a press and a release. :mod:`.simulate` writes recordings from
the physics plant offline (with its truth, :mod:`.truth`), e.g. of the press-and-release
experiment of :mod:`.press_scenario`.
"""
