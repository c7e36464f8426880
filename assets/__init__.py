"""Data-only package: URDF parts and light robot visuals (installed as ``cmaskill_sim.assets``)."""
