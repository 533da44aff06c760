"""Distance worker: exact minimum distances of one robot's links (or a shard of them) per cycle."""
