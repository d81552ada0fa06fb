"""Simulation: the compiled kernels and their verified builds, the simulator backends, open-loop
episodes and streamed trajectories.
"""
