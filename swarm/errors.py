"""The package's exceptions. Each subclasses a built-in so callers can catch either.

```
SwarmError(Exception)
├── ConfigError(SwarmError, ValueError)        a scenario or CLI value is wrong; names the field path
│   ├── ExpressionError(ConfigError)           a formula of t cannot be parsed or is not allowed
│   └── AssumptionError(ConfigError)           limits cannot satisfy Assumption 3.5 / 4.5
├── MessageError(SwarmError, ValueError)       a received message failed validation (counted, dropped)
└── GatewayError(SwarmError, RuntimeError)     the vehicle link refused or failed an operation
```
"""

from __future__ import annotations


class SwarmError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(SwarmError, ValueError):
    """A configuration value is invalid. ``field`` is the path of the offending value, e.g. ``$.limits.v_max_m_s``."""

    def __init__(self, message: str, field: str | None = None) -> None:
        self.field = field
        super().__init__(f"{message} (at {field})" if field else message)


class ExpressionError(ConfigError):
    """A formula could not be parsed, or uses something other than numbers, t, known variables and functions."""


class AssumptionError(ConfigError):
    """The saturation limits cannot satisfy Assumption 3.5 (or 4.5); the message says which inequality and by how much."""


class MessageError(SwarmError, ValueError):
    """A received message failed validation. ``reason`` is a short counter key such as ``"decode"``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class GatewayError(SwarmError, RuntimeError):
    """The vehicle link refused or failed an operation (``operation`` names it, e.g. ``"arm()"``)."""

    def __init__(self, message: str, operation: str | None = None) -> None:
        self.operation = operation
        super().__init__(f"{operation}: {message}" if operation else message)
