"""Command-line tools that operate a running system from outside (health checks, commands, status)."""
