"""The HTTP layer: middleware, dependencies and one route module per resource."""
