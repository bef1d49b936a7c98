"""`moca3d eval` and `moca3d compare`: scoring, Omni3D AP, reports, side-by-side tables."""
