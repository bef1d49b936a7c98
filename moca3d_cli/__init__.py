"""moca3d: the MoCA3D method as a command-line suite (prepare, cache-features, train, eval, predict)."""

__version__ = "0.1.0"
