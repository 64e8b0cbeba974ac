"""InterSAD: interactive system-wise anomaly detection, composed from TorchRL parts."""

import os

# InterSAD never renders: without this, importing dm_control probes for an OpenGL window system and
# warns on every headless machine (GLFWError: DISPLAY missing). A user who renders sets MUJOCO_GL.
os.environ.setdefault("MUJOCO_GL", "disable")

__version__ = "0.1.0"
