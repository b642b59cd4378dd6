"""The frameworks users already pick, wrapped as methods that call the real libraries (pink, Crocoddyl)."""
