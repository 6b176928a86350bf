"""Small shared helpers (quaternion math)."""
