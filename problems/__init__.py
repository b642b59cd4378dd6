"""The problem files shipped with rcmkit (``<name>.toml``), installed as ``toolkit.problems``."""
