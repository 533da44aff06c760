"""Robot controller simulator: programs under a speed override, HOLD braking, the ASCII protocol over TCP."""
