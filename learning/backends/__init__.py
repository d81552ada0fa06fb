"""The library backends of the online trainer (:mod:`learning.trainer`): each turns a library's
learner into a :class:`learning.trainer.Learner` — its exploratory action, its replay (the offline
data first, then the online transitions), one update, and its checkpoint (weights, optimiser
moments, update count, the online transitions and every random state, weights-only and atomic).

``d3rlpy`` (:mod:`.d3rlpy`): d3rlpy's TD3 and IQL on d3rlpy's episode buffer or a flat NumPy
replay; ``sb3`` (:mod:`.sb3`): stable-baselines3's TD3 on its own replay buffer, updated by SB3's
``TD3.train`` or by our step with an arm's changes (:func:`.sb3.td3_update`).
"""
