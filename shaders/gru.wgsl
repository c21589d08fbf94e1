// gru kernels: not written yet.
