# The paper's recipe on Omni3D (MoCA3D, feature mode on frozen DINOv3 ViT-L/16 features).
# Each stage reads its own sections; override any key on the command line with section.key=value.
