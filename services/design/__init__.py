"""The design engine: initial filters, the iterative convex optimizer, metrics and certificates."""
