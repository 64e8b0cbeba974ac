"""InterSAD: interactive system-wise anomaly detection, composed from TorchRL parts."""

import importlib.util
import os
import sys

# InterSAD never renders: without this, importing dm_control probes for an OpenGL window system and
# warns on every headless machine (GLFWError: DISPLAY missing). A user who renders sets MUJOCO_GL.
os.environ.setdefault("MUJOCO_GL", "disable")

# tensordict writes every output of a TensorDictModule through TensorDict.from_any, which calls
# importlib.util.find_spec("pandas") each time: without pandas installed, that is a search of every
# sys.path entry on every module call (~0.1 ms; ~1 ms of each cheetah training iteration). Recording
# pandas as absent makes the lookup a dict hit; `import pandas` fails as it would anyway.
if importlib.util.find_spec("pandas") is None:
    sys.modules.setdefault("pandas", None)

__version__ = "0.1.0"
