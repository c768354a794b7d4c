"""Subcommands of ``dsafe``: one module each (see :mod:`dsafe_agents.cli`)."""
