"""Layer 5, the online methods.

One interface (:mod:`toolkit.methods.base`), the registry (:mod:`toolkit.methods.registry`),
and one sub-package or module per family.
"""
