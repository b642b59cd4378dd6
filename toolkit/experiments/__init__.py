"""Layer 8, many runs: resumable sweeps, the studies' shared helpers, report writing."""
