"""Subcommand implementations of the ``needlerig`` command (see needlerig.cli)."""
