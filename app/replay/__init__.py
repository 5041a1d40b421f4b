"""Replay of a mission recording in the console: the MCAP index and state at a time (reader), the
recordings a console may open (library), and the 3D view of a replayed state (view)."""
