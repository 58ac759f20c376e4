"""Exceptions of the cushion stack, in one module; each subclasses a builtin."""

from schemas.codec import SchemaError


class ConfigError(ValueError):
    """Bad configuration or command-line arguments: one clear line, exit code 2."""


class RunError(RuntimeError):
    """A run that could not complete (a service died, a wait ran out): exit code 1."""


__all__ = ["ConfigError", "RunError", "SchemaError"]
