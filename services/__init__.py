"""Service shells: each folder is one process wiring Zenoh to a pure core in ``cobotguard``."""
