"""The one error type every decoder in the fleet raises."""


class ProtocolError(ValueError):
    """A frame could not be decoded: malformed, truncated, corrupt, wrong type or wrong version.

    The message always says what was wrong (`nav v1 frame is 17 bytes, need 60`), so a
    service can log it once per kind, count it and drop the frame.
    """
