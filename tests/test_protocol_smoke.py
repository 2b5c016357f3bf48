import numpy as np
import pytest

from protocol import ProtocolError, decode, encode
from protocol.messages import Camera


def test_camera_round_trips():
    m = Camera(usv=1, seq=2, stamp_s=3.0, image=np.arange(64 * 64 * 3, dtype=np.uint8).reshape(64, 64, 3))
    assert decode(encode(m)) == m


def test_truncated_camera_frame_is_refused():
    b = encode(Camera(usv=1, seq=2, stamp_s=3.0, image=np.zeros((64, 64, 3), np.uint8)))
    with pytest.raises(ProtocolError, match="bytes"):
        decode(b[:-5])
