"""Integrations with other simulators (optional extras): :mod:`.highway_env`."""
