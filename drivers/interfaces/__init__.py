"""python-can buses servotune opens itself (python-can's, changed where a run needs it)."""
