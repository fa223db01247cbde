"""The Zenoh bus: key expressions (:mod:`.keys`), message schemas and codecs (:mod:`.schema`) and a
session wrapper to publish, subscribe, discover daemons and call their commands (:mod:`.client`)."""
