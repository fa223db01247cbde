"""flexserve as a ROS 2 node on Zenoh, wire-compatible with ``rmw_zenoh_cpp`` (no ROS installation here).

The daemon's blocks become standard ROS 2 messages (CDR) on rmw_zenoh's key expressions, with its
attachments and liveliness tokens, so ``ros2 topic list`` on a machine running
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` shows the node and its topics. Off unless ``[ros2] enabled``.

* :mod:`.config` — the ``[ros2]`` table (:class:`Ros2Config`);
* :mod:`.keys` — rmw_zenoh's key expressions, liveliness tokens, QoS strings, attachments, GIDs
  (GIDs: the XXH3-128 hash of the liveliness token, from the ``xxhash`` package, as rmw_zenoh derives them);
* :mod:`.types` — message types, DDS type names and RIHS01 type hashes (rosbags' type system);
* :mod:`.cdr` — columnar CDR: k messages of a fixed layout encoded with numpy in one go;
* :mod:`.frames` — REP 103/105 frames, the fixed mount as static transforms, the nozzle's drawing;
* :mod:`.encode` — one daemon block → the CDR payloads of every topic (pure, no I/O);
* :mod:`.node` — :class:`Ros2Node`: publishers, services and tokens on the daemon's Zenoh session.
"""
