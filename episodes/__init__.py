"""LeRobot episodes, torch-free: the v3.0 / v2.1 reader (`dataset`), the recorder (`recorder`), the
data-invariant checker (`check`, n0-check) and replay against a server (`replay`, n0-replay)."""
