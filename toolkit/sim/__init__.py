"""Layer 6, the closed loop: a method's command applied to a plant, tick by tick, recorded."""
