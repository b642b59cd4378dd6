"""The study programs (``<name>.py`` with ``main(argv)``), installed as ``toolkit.studies``."""
