"""Pure, jittable geometry kernels over padded arrays (no I/O, no configs)."""
