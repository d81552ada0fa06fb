"""Controllers that solve the force-and-motion task on the twin: receding-horizon CMA-ES,
gradient MPC and classical baselines, and the closed-loop harness they share.

Not built yet: this package is the subject of the project's oracle issue.
"""
