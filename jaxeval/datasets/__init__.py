"""Dataset loaders (YCB-Video, BOP, folder, synthetic) and reconstruction sources (probes, folders)."""
