// loss kernels: not written yet.
