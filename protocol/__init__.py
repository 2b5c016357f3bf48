"""The bottom floor: the fleet's wire protocol and the ideas every room shares.

Key expressions (`keys`), message types (`messages`), codecs (`codec`), beacon bit layout
(`beacon`), and the one definition each of the action space (`actions`), the coverage grid
(`coverage`) and the fault-scenario format (`faults`). It imports nothing of `services/`.
"""

from protocol.codec import decode, encode, from_json, json_schema, peek, to_json
from protocol.errors import ProtocolError
from protocol.keys import Keys

__all__ = ["Keys", "ProtocolError", "decode", "encode", "from_json", "json_schema", "peek", "to_json"]
