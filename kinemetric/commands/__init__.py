"""Library subcommands of the ``kinemetric`` CLI."""
