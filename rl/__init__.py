"""Dual-agent reinforcement learning: the batched simulator, the PettingZoo environment, rewards and PPO."""
