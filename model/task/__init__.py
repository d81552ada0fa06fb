"""The control task: one control step of the closed loop, the Gymnasium environment, its wrappers and
history windows, and the episode metrics.
"""
