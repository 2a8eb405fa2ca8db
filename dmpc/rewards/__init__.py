"""Built-in analytic reward terms."""
