"""The reference's kept-sample counts, so `prepare` can show whether a user's data matches the paper's.

Source: the MoCA3D reference's per-source training counts (Good quality, tight box annotated or completed
with SAM2.1 Hiera-L, min area 32² in the 512 letterbox), from the paper's data. The reference
publishes no val/test counts, so those have none here rather than a guess.
"""

from __future__ import annotations

REFERENCE_KEPT = {
    "train": {"ARKitScenes": 30_850, "Hypersim": 250_344, "KITTI": 4_435, "nuScenes": 37_297,
              "Objectron": 28_887, "SUNRGBD": 12_130},
}


def reference_kept(source: str, split: str) -> int | None:
    """The reference's kept count for one `<Source>_<split>` file, or None where it gives none."""
    return REFERENCE_KEPT.get(split, {}).get(source)
