"""Recorder service (MCAP) of the cobotguard bus."""
