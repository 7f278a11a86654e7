"""Tests of service.rl: the PPO configuration, library training, PPO cohorts, online fine-tuning."""
