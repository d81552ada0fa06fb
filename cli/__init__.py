"""The ``grasp`` command line: ``common`` (shared options and checks) → ``main``, ``learn``
(command modules) → ``app`` (the assembled command, the entry point)."""

import os

# The controllers' matrices are 10×10: BLAS threads only add latency (OpenBLAS's thread
# wake-ups gave the MPC a p99 of 8 ms instead of 0.4 ms) and fight the episode-level
# parallelism. Worker processes inherit the variables; ``import grasp_twin`` has loaded NumPy
# before this runs, so this process's own pools are resized with threadpoolctl.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
if os.environ["OPENBLAS_NUM_THREADS"] == "1":
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
