"""Aggregator: per robot and cycle, the closest link over all shards, with witness-point kinematics."""
