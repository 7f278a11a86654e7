"""Reinforcement learning: the one PPO configuration, library training, PPO cohorts, online fine-tuning.

Below :mod:`service.reuse` and :mod:`service.control`: nothing here imports them.
"""
