"""flexserve: live contact-point and surface-normal estimation for a robot holding a flexible tool."""

__version__ = "0.1.0"
