"""Replay: a recorded trace back onto Zenoh with its original timing, minus the services being re-run live."""
