"""Torque-level methods: task-space inverse dynamics (weighted and strict-priority) on Pinocchio."""
