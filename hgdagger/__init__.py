"""hgdagger: human-gated DAgger data collection and post-training for a VLA folding cloth in MuJoCo."""

import os

# MuJoCo picks its OpenGL backend when first imported: default to headless EGL before anything imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
