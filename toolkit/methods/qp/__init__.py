"""Conventional QP solvers on the reduced tick QP with its explicit joint-limit box."""
