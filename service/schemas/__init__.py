"""Pydantic models of the HTTP edge: what requests carry and responses return, with OpenAPI examples."""
