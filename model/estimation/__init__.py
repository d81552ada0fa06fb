"""Estimation: estimators of the state from the measurement (the EKF and the stiffness-adaptive EKF)
and identification of parameters from logs.
"""
