"""Built-in constraint sets: box limits (closed form) and convex sets (cvxpy + batched fast path)."""
