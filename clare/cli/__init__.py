"""Command groups of the ``clare`` CLI that belong to the library (registered by ``clare_cli``)."""
