"""The fleet's wire protocol: key expressions, message types, codecs, beacon bit layout."""

from protocol.codec import decode, encode, from_json, json_schema, peek, to_json
from protocol.errors import ProtocolError
from protocol.keys import Keys

__all__ = ["Keys", "ProtocolError", "decode", "encode", "from_json", "json_schema", "peek", "to_json"]
