"""The live 3D web viewer: a Viser page fed from the daemon's Zenoh keys.

``config`` (viewer.toml -> frozen dataclasses), ``scene`` (what is drawn: frames, the deflected
nozzle from the beam's shape functions, contact trail, normal and force arrows, surface mesh),
``panels`` (GUI readouts, health banner, display list, live plots, daemon controls), ``health``
(the daemon's Status in plain words), ``access`` (Origin check and operator token), ``app`` (the
Viser server, the Zenoh subscriptions and the paced update loop), ``cli`` (``flexserve view``).
"""
