"""scc-net: emulator and training toolkit for semantic communication in closed-loop SCC systems."""
__version__ = "0.1.0"
