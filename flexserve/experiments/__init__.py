"""Offline experiments: the physics plant, the estimation pipeline and the controller in one loop.

Above sim/ and core/ in the import order (they use both), below the commands that print their figures
(``flexserve reproduce``).
"""
