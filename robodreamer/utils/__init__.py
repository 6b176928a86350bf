"""Small shared helpers (quaternion math, torch thread counts)."""
