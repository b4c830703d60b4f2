"""Re-timing a running motion along its own path: stop along the path, override, resume, stop tables."""
