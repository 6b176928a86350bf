"""Small shared helpers (quaternion math, torch thread counts, building and loading the C++ kernels)."""
