"""persense planner: the paper's city model, visibility, prediction and guidance.

A pure library: numpy and scipy only, no files, sockets, clocks or global randomness.
"""
