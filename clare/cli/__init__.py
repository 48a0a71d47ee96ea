"""Command groups of the ``clare`` CLI that belong to the library (registered by ``service.cli``)."""
