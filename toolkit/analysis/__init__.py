"""Layer 7, what runs mean: optimality gaps, error floors, claim verdicts."""
