"""The one error type of the wire contract."""


class ProtocolError(ValueError):
    """A key, payload or controller line that does not follow the contract."""
