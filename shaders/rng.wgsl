// rng kernels: not written yet.
