"""stbtools: dataset tooling and an annotation CLI for robotic strawberry harvesting under occlusion."""

__version__ = "0.1.0"
