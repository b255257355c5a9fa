"""Shared by every kpam service: messages and codec, keys, bus helpers, geometry, robot, objects."""

import os

# MuJoCo picks its OpenGL backend at import: software EGL (Mesa llvmpipe) unless the user chose.
os.environ.setdefault("MUJOCO_GL", "egl")
