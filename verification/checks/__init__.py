"""One module per check, each with one entry point of the same name (listed in :mod:`verification.registry`)."""
