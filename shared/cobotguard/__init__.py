"""cobotguard: fast, tool-aware, learned collision avoidance for collaborative robots.

The common library. Services (``services/<name>/``) are thin Zenoh shells over the pure cores here;
training code (``training/``) imports from here too, never the reverse.
"""

__version__ = "0.1.0"
