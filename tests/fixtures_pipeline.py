"""A small real prepared + features pair, made once per test session: synth -> prepare -> cache-features.

The session fixture `small_pipeline` (defined in tests/conftest.py, so test modules use it without importing it)
returns a `Pipeline` (paths, plus the tiny backbone's channel count for `model.feature_channels`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from recipes import letterbox_px, section

TINY_CHANNELS = 32


@dataclass(frozen=True)
class Pipeline:
    root: Path
    synth: Path
    prepared: Path
    features: Path
    backbone: Path
    channels: int


def build_pipeline(root: Path, images: int = 48, seed: int = 0) -> Pipeline:
    from moca3d_cli.config.data import FeaturesConfig, PrepareConfig
    from moca3d_cli.console import set_quiet
    from moca3d_cli.data.synth_scenes import SynthConfig, write_synth
    from moca3d_cli.model.random_backbone import make_random_original_checkpoint
    from moca3d_cli.recipe_loader import load_sections
    from moca3d_cli.stages.cache_features import run_cache_features
    from moca3d_cli.stages.prepare import run_prepare

    set_quiet(True)
    try:
        synth, prepared, features = root / "synth", root / "prepared", root / "features"
        write_synth(SynthConfig(images=images, seed=seed), synth)
        cfg = load_sections("demo", None, {"prepare": PrepareConfig})["prepare"]
        run_prepare(cfg, [synth / "Omni3D"], synth, prepared, letterbox_px=letterbox_px())   # the paper's 512
        backbone = make_random_original_checkpoint(root / "dinov3_tiny.pth", embed_dim=TINY_CHANNELS, depth=1,
                                                   num_heads=2, seed=seed)
        features_cfg = section("features", FeaturesConfig, num_workers=0, device="cpu")
        run_cache_features(prepared, backbone, features, features_cfg)
    finally:
        set_quiet(False)
    return Pipeline(root, synth, prepared, features, Path(backbone), TINY_CHANNELS)
