"""`cellguard run`: every service of a cell as separate processes on this host, with a live view and a summary."""
