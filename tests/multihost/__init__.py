"""Multi-host tests: several machines emulated with Linux network namespaces (root only)."""
