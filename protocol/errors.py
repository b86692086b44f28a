"""The exception types for bad input.

Every rejection of outside input (a wire message, a config file, a CLI flag) raises one
:class:`InputError` subclass whose message starts with the offending field. Running processes
catch :class:`ProtocolError`, count it under :attr:`InputError.reason` and carry on; the CLI
catches :class:`InputError` and prints one line.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input. ``field`` names what was wrong (dotted path), ``problem`` says how."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    @property
    def reason(self) -> str:
        """A short, stable key for counting rejections (class and top-level field)."""
        return f"{type(self).__name__}:{self.field.split('.')[0].split('[')[0]}"


class ConfigError(InputError):
    """A configuration file or CLI value is malformed."""


class ProtocolError(InputError):
    """A wire message or key expression is malformed. Base of all codec failures."""


class KeyExprError(ProtocolError):
    """A swarm name, agent id or key expression is not valid."""


class DecodeError(ProtocolError):
    """The bytes are not a well-formed covis envelope (msgpack, header, array encoding)."""


class SchemaError(ProtocolError):
    """Unknown message type or schema version, a missing or unexpected field."""


class ValidationError(ProtocolError):
    """A field has the wrong type, dtype or shape, or a value that is not finite or valid."""


class LimitError(ProtocolError):
    """A message exceeds a configured size limit."""
