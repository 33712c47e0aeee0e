"""The ``kneesim`` command line: one module per sub-command, dispatched by :mod:`kneesim.cli.main`."""
