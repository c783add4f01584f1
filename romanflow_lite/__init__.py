"""romanflow-lite: a CPU-sized course and reproduction kit for RoMAN-Flow.

Autoregressive normalizing-flow policies (AR-NF), NF-IQL offline RL with prefix chunk
critics, and one-step distillation, on MetaWorld MT50 and robosuite Lift/Can/Square.
"""
import os

# MuJoCo picks its OpenGL backend once, when it is first imported. On a machine without a
# display only EGL (Mesa software rendering) works here; osmesa does not. Setting it on
# package import covers every notebook and CLI, and `setdefault` leaves a user's choice alone.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
