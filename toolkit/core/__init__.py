"""Layer 0, the base every other layer stands on.

Errors, parameters, resources, provenance, value checks, files, run files and the
compiled-function cache. Imports nothing from the layers above.
"""
