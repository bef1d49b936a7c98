"""`moca3d synth`: a synthetic dataset in the Omni3D layout (data/synth_scenes.py renders it)."""

from __future__ import annotations

from pathlib import Path

from ..data.synth_scenes import SynthConfig, write_synth


def run_synth(cfg: SynthConfig, out: Path, *, overwrite: bool = False) -> dict:
    """Write `cfg.images` rendered images and their Omni3D JSONs to `out`; returns the counts."""
    return write_synth(cfg, Path(out), overwrite=overwrite)
