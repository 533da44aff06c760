"""Decider: turns each robot's Closest into a speed override or HOLD (pure step in core, Zenoh shell in main)."""
