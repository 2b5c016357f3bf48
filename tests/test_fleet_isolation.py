"""The isolation checker reads real router tables and catches a vessel that listens to another."""

from __future__ import annotations

import json
import time

import zenoh

from protocol.keys import Keys
from services.fleet.isolation import isolation_violations, router_declarations
from services.transport import ZenohSettings, client_settings, open_session, process_zid


def _as(endpoint: str, name: str) -> zenoh.Session:
    return open_session(ZenohSettings(connect=(endpoint,), extra={"id": json.dumps(process_zid(name))}))


def test_router_tables_name_the_declaring_process_and_flag_eavesdropping(zenoh_router, run_name):
    keys = Keys(run_name)
    good = _as(zenoh_router, "perception-3")
    spy = _as(zenoh_router, "policy-5")
    probe = open_session(client_settings(zenoh_router))
    try:
        subs = [  # kept alive: a dropped subscriber is undeclared
            good.declare_subscriber(keys.sensors_of(3), zenoh.handlers.RingChannel(1)),
            good.declare_subscriber(keys.sim_clock(), zenoh.handlers.RingChannel(1)),
            spy.declare_subscriber(keys.entities(5), zenoh.handlers.RingChannel(1)),
            spy.declare_subscriber(keys.action(3), zenoh.handlers.RingChannel(1)),
        ]
        time.sleep(0.5)
        decls = router_declarations(probe)
        procs = {(d.process, d.key_expr) for d in decls}
        assert ("perception-3", keys.sensors_of(3)) in procs
        assert ("policy-5", keys.entities(5)) in procs
        assert len(subs) == 4
        assert isolation_violations(decls, run_name) == [f"policy-5 declared a subscriber on {keys.action(3)}, outside its own keys"]
    finally:
        for s in (good, spy, probe):
            s.close()
