"""`cellguard foxglove`: the cell live in Foxglove, over Foxglove's WebSocket protocol."""
