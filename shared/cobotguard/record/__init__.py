"""Recorders on the Zenoh keys: MCAP record and replay, rerun view, hz / echo / list (docs/recording.md)."""
