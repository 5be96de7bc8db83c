"""Sub-commands of the ``mmkuka`` command line (one module each)."""
