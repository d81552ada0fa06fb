"""Learned controllers: the oracle dataset (Minari), offline IQL, online TD3, the exported policy.

Not built yet: this package is the subject of the project's learning issue.
"""
