"""Offline tools of the cellguard command (no Zenoh): check, distance."""
