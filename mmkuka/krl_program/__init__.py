"""Run a KRL program (``.src`` and its ``.dat``) against the emulator or a real server."""
