"""The gateway tests' fixtures (defined in gateway_helpers.py, with the helpers the tests import)."""

from gateway_helpers import client_factory, observer_factory, standin_factory  # noqa: F401
