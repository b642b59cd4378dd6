"""Layer 9, what a user types: the CLI and the library functions behind its commands."""
