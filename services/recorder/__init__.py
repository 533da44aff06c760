"""Recorder: every sample of a cell into one MCAP file, with the cell it ran with; and the reader for such files."""
