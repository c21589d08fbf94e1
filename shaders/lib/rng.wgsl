// Counter-based RNG helpers shared by several shaders: not written yet.
