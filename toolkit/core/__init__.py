"""Layer 0, the base every other layer stands on: errors, parameters, resources, provenance,
run files and the compiled-function cache. Imports nothing from the layers above."""
