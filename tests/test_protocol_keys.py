import pytest

from protocol.keys import SENSOR_STREAMS, Keys, parse_usv


def test_keys_follow_the_design_layout():
    k = Keys("demo")
    assert k.sensor(3, "nav") == "fleet/demo/sim/usv/3/nav"
    assert k.entities(3) == "fleet/demo/usv/3/entities"
    assert k.action(3) == "fleet/demo/usv/3/action"
    assert k.beacon(3) == "fleet/demo/usv/3/beacon"
    assert k.status(3) == "fleet/demo/usv/3/status"
    assert k.shore_command(3) == "fleet/demo/shore/cmd/3"
    assert k.truth() == "fleet/demo/sim/truth"
    assert k.alive("perception", 3) == "fleet/demo/alive/perception/3"


def test_own_keys_never_name_another_vessel():
    k = Keys("demo")
    for key in k.own_keys(3):
        assert parse_usv(key) == 3


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "$y"])
def test_bad_run_names_are_refused(bad):
    with pytest.raises(ValueError, match="run name"):
        Keys(bad)


def test_unknown_stream_and_bad_usv_are_refused():
    with pytest.raises(ValueError, match="unknown sensor stream"):
        Keys().sensor(0, "lidar")
    with pytest.raises(ValueError, match="usv index"):
        Keys().action(-1)
    assert set(SENSOR_STREAMS) == {"nav", "camera", "sonar", "radar"}


def test_parse_usv_refuses_keys_without_a_vessel():
    with pytest.raises(ValueError, match="names no vessel"):
        parse_usv("fleet/demo/sim/truth")
