// activation kernels: not written yet.
