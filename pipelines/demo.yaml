# The demo recipe: a small model and a short schedule that learns on `moca3d synth` data on a CPU
# in a few minutes. Same sections as omni3d_paper.yaml.
