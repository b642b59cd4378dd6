"""Layer 1, the arm and its task.

The serial chain from a URDF, exact CasADi kinematics, desired tip paths, the rigid-body
model, and what a configuration scores (per-state metrics and the run summary).
"""
