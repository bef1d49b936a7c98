"""moca3d: the MoCA3D method as a command-line suite (prepare, cache-features, train, eval, predict).

`from moca3d_cli import Predictor` gives the in-process API (predictor.py); it is loaded on first
use so that `import moca3d_cli` (and `moca3d --help`) stays free of torch.
"""

__version__ = "0.1.0"

_LAZY = {"Predictor": "predictor", "BoxResult": "results", "Cuboid": "results", "CubeBox": "results"}
__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
