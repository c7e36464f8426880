"""Demos made by running a learned policy: expert relabelling of the states it reaches (takeover)."""
