"""Dataset readers and writers (EuRoC, KITTI, TUM)."""
