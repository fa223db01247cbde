"""The pure pipeline: time alignment, the estimation step and the estimator wiring over blocks of samples.

No sockets, no clocks, no threads: the daemon, replay, ``flexserve reproduce`` and the controller's offline
loop all feed it arrays and get arrays back.
"""
