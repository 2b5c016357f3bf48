from pathlib import Path

from protocol.catalogue import CATALOGUE, markdown_table
from protocol.keys import Keys

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def test_protocol_doc_embeds_the_current_key_catalogue():
    text = DOC.read_text()
    block = text.split("<!-- catalogue:begin -->")[1].split("<!-- catalogue:end -->")[0].strip()
    assert block == markdown_table(), "docs/protocol.md is stale: paste `python -m protocol.catalogue` into it"


def test_catalogue_keys_are_the_ones_keys_builds():
    k = Keys("r")
    built = {
        k.sensor(7, "nav"), k.sensor(7, "camera"), k.sensor(7, "sonar"), k.sensor(7, "radar"), k.truth(), k.sim_clock(), k.sim_control(), k.fault_events(),
        k.entities(7), k.action(7), k.beacon(7), k.status(7), k.policy_control(7), k.shore_command(7), k.alive("policy", 7),
    }
    documented = {e.key.replace("<run>", "r").replace("<i>", "7").replace("<service>", "policy") for e in CATALOGUE}
    assert documented == built
