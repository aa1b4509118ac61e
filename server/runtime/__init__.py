"""The control runtime: the station tick, and the executors that run it (DESIGN.md §3)."""
