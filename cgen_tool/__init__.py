"""cgen-tool: hand-object and hand-hand interactions on demand, with the ContactGen method."""

__version__ = "0.1.0"
