"""Monitor: a live terminal view of a cell, fed only by Zenoh."""
