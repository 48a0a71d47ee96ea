"""Meta-World v3 simulation: tasks with instructions, scripted demonstrations, parallel rollouts.

MuJoCo picks its OpenGL backend when it is first imported, so the headless EGL backend is chosen
here, before any submodule imports it; a backend the user set explicitly is kept.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
