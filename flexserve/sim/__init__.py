"""Simulated hardware: a physics plant and devices that speak the real wire protocols."""
