"""Example dmpc plugin package: one reward and one constraint, found through entry points."""
