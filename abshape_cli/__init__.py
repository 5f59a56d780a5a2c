"""abshape: automatic abstractions of a task turned into potential-based reward shaping."""

__version__ = "0.1.0"
