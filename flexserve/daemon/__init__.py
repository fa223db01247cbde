"""The estimator daemon: time alignment (:mod:`.timesync`), the block pipeline and the I/O service."""
