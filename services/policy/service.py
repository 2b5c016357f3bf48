"""Zenoh wiring of policy-i: entity frames + shore commands in, actions (+ beacon/status) out.

Reads   Keys.entities(i)        EntityFrame  -> one Action per frame
        Keys.shore_command(i)   ShoreCommand -> hold / resume / return-to-start
Serves  Keys.policy_control(i)  queryable, JSON: {"op": "swap", "to": REF} | {"op": "rollback"} | {"op": "status"};
                                REF is a registry bundle (name@N, manifest SHA-256 checked) or baseline:NAME, a
                                file path only when the process was started with --allow-bundle-files
Writes  Keys.action(i)          Action (bundle name@version, latency, Q-values, flags), with Zenoh source info
        Keys.beacon(i), Keys.status(i)  frames from `OnboardReporter` (shield vetoes, mode, bundle)
Token   Keys.alive("policy", i)

Zenoh callbacks only enqueue (they never block); decisions run on their own thread; a swap
loads the new bundle on the control thread and stages it, so the switch happens between two
decisions without delaying either.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol import ProtocolError, decode, encode
from protocol.beacon import stamp_attachment
from protocol.keys import Keys
from protocol.messages import ActionFlag, EntityFrame, ShoreCommand
from services.perception.encoders import FEATURE_MODALITIES, SPEC_MODALITY_SEP, frame_provides
from services.policy.bundle import DEFAULT_ROOT, BundleError, Registry
from services.policy.decide import BaselinePolicy, Decider, DeciderConfig, LearnedPolicy, Policy, advisor_for
from services.policy.onboard import OnboardReporter, mode_from_action_flags
from services.transport import DECISION_QOS, ZenohSettings, heartbeat, open_session

log = logging.getLogger("policy")
BASELINE_PREFIX = "baseline:"
POLL_S = 0.2
"""How often idle worker threads look at the stop flag (bounds shutdown time, not latency)."""


def load_policy(
    ref: str, registry: Registry, expect_feature_spec: str | None = None, scenario=None, runtime: str = "torch", allow_files: bool = False
) -> Policy:
    """A learned bundle (`name@3`, `name@latest`; a .safetensors path only with `allow_files`) or `baseline:NAME`; raises BundleError.

    Baselines plan on the scenario's map (`scenario`: a `ScenarioConfig`; default "complex").
    `runtime="onnx"` (the vessel process's) runs a learned bundle through ONNX Runtime from the
    verified export cached beside it (`Registry.onnx`; fp32: Q-values within 1e-4 of eager PyTorch,
    about half its CPU time at batch 1), so the process imports no torch unless the cache must be
    made. `runtime="torch"` runs it in eager PyTorch (one intra-op thread).
    """
    if ref.startswith(BASELINE_PREFIX):
        name = ref.removeprefix(BASELINE_PREFIX)
        from services.policy import baselines
        from services.sim.config import make_config

        try:
            return BaselinePolicy(name, baselines.make_policy(name, scenario if scenario is not None else make_config("complex")))
        except ValueError as exc:
            raise BundleError(f"baseline {name!r}: {exc}") from exc
    if runtime == "torch":
        import torch

        torch.set_num_threads(1)  # one vessel, one core's share: intra-op threads only contend
        return LearnedPolicy(registry.load(ref, expect_feature_spec, allow_files=allow_files), scenario)
    if runtime == "onnx":
        from services.policy import onnx_runtime

        export = registry.onnx(ref, expect_feature_spec, allow_files=allow_files)
        modalities = export.header.get("config", {}).get("modalities", FEATURE_MODALITIES)
        policy = onnx_runtime.OnnxPolicy(export.ref, export.feature_spec, 0, export.model, modalities=modalities, one_frame=True)
        policy.feature_width = onnx_runtime.feature_width(policy._one)
        policy.advisor = advisor_for(export.header.get("config", {}).get("advice", ""), scenario)
        return policy
    raise BundleError(f"unknown runtime {runtime!r}; expected torch or onnx")


@dataclass
class PolicyServiceConfig:
    usv: int
    bundle: str
    run: str = "default"
    models: Path = DEFAULT_ROOT
    feature_spec: str | None = None
    """Feature-spec id this vessel's perception produces; None = take the bundle's (frames are checked either way)."""
    scenario: object = None
    """`ScenarioConfig` the baselines plan on (map size, fleet size); None = make_config("complex")."""
    decider: DeciderConfig = DeciderConfig()
    runtime: str = "torch"
    """How learned bundles run: "torch" (eager) or "onnx" (ONNX Runtime from the bundle's cached export: no torch in the process)."""
    beacons: bool = True
    """Publish beacon/status frames through `services.policy.onboard.OnboardReporter`."""
    allow_bundle_files: bool = False
    """Let `bundle` and swap requests name a bundle file instead of a registry entry (`--allow-bundle-files`, the
    operator's own command line): off, a swap request from the network can only pick what the registry's manifest vouches for."""


class PolicyService:
    """One vessel's policy process; `start()`, then `stop()` (idempotent)."""

    def __init__(self, cfg: PolicyServiceConfig, zenoh_settings: ZenohSettings) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.registry = Registry(cfg.models)
        policy = load_policy(cfg.bundle, self.registry, cfg.feature_spec, cfg.scenario, cfg.runtime, cfg.allow_bundle_files)
        self.decider = Decider(policy, cfg.decider)
        self.reporter = OnboardReporter(cfg.usv) if cfg.beacons else None
        self.counters = self.decider.counters
        self.counters.update(dict.fromkeys(("bad_frames", "foreign_frames", "bad_commands", "swap_requests", "swaps_refused", "report_errors"), 0))
        self._settings = zenoh_settings
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self._session: zenoh.Session | None = None
        self._sn = 0
        self._frame_spec: str | None = None
        """The feature spec of the last frame decided on (None before the first)."""

    def start(self) -> None:
        s = self._session = open_session(self._settings)
        k, i = self.keys, self.cfg.usv
        self._pub_action = s.declare_publisher(k.action(i), **DECISION_QOS)
        self._pub_beacon = s.declare_publisher(k.beacon(i))
        self._pub_status = s.declare_publisher(k.status(i))
        self._frames: queue.Queue = queue.Queue()
        self._commands: queue.Queue = queue.Queue()
        self._queries: queue.Queue = queue.Queue()
        self._sub_cmd = s.declare_subscriber(k.shore_command(i), lambda sample: self._commands.put(sample.payload.to_bytes()))
        self._sub_frames = s.declare_subscriber(k.entities(i), lambda sample: self._frames.put((sample.payload.to_bytes(), time.perf_counter())))
        self._queryable = s.declare_queryable(k.policy_control(i), self._queries.put)
        self._token = s.liveliness().declare_token(k.alive("policy", i))
        for target, name in ((self._decision_loop, "decide"), (self._control_loop, "control")):
            t = threading.Thread(target=target, name=f"policy{i}-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("policy %d running %s on %s", i, self.decider.policy.name, k.entities(i))

    def stop(self) -> None:
        if self._stopping.is_set() or self._session is None:
            return
        self._stopping.set()
        for t in self._threads:
            t.join(timeout=5.0)
        for ent in (self._sub_frames, self._queryable, self._sub_cmd, self._token):
            ent.undeclare()
        self._session.close()

    # --- decisions -------------------------------------------------------------------
    def _decision_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                payload, t0 = self._frames.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._drain_commands()
            try:
                frame = decode(payload, expect=EntityFrame)
            except ProtocolError as exc:
                self.counters["bad_frames"] += 1
                if _decade(self.counters["bad_frames"]):  # a flood of bad input logs 1, 10, 100, ... times; the counter has all
                    log.warning("policy %d: dropped entity frame #%d: %s", self.cfg.usv, self.counters["bad_frames"], exc)
                continue
            if frame.usv != self.cfg.usv:
                self.counters["foreign_frames"] += 1
                continue
            self._frame_spec = frame.feature_spec  # what this vessel's perception computes: a swap must fit it
            action = self.decider.decide(frame)
            action.latency_ms = (time.perf_counter() - t0) * 1e3
            if action.flags & ActionFlag.FAILSAFE and _decade(self.counters["failsafe"]):
                log.warning(
                    "policy %d: failsafe hold #%d (%s; frame spec %r, policy %s needs %r)",
                    self.cfg.usv, self.counters["failsafe"], self.decider.last_failsafe, frame.feature_spec,
                    self.decider.policy.name, self.decider.policy.feature_spec,
                )
            self._sn += 1
            # Who published it rides with the action (the recorder writes it; the trainer checks it).
            self._pub_action.put(encode(action), source_info=zenoh.SourceInfo(self._pub_action.id, self._sn))
            heartbeat()  # the container is healthy while it decides (services.fleet.health)
            if self.reporter is not None:
                try:
                    self._report(frame, action)
                except Exception as exc:  # noqa: BLE001 - the shore report must never stop decisions
                    self.counters["report_errors"] += 1
                    log.warning("policy %d: beacon/status report failed: %s", self.cfg.usv, exc)

    def _drain_commands(self) -> None:
        while not self._commands.empty():
            try:
                cmd = decode(self._commands.get_nowait(), expect=ShoreCommand)
                if cmd.usv != self.cfg.usv:
                    raise ProtocolError(f"shore command for usv {cmd.usv} on usv {self.cfg.usv}'s key")
                self.decider.command(cmd.command, self.cfg.usv)
            except (ProtocolError, ValueError) as exc:
                self.counters["bad_commands"] += 1
                if _decade(self.counters["bad_commands"]):
                    log.warning("policy %d: dropped shore command #%d: %s", self.cfg.usv, self.counters["bad_commands"], exc)

    def _report(self, frame: EntityFrame, action) -> None:
        vetoes = 1 if action.flags & ActionFlag.SHIELD_VETO else 0
        for out in self.reporter.step(frame, mode=mode_from_action_flags(action.flags), coverage=None, bundle=action.bundle, vetoes=vetoes):
            # The sim time rides in the attachment: the shore's link emulator is clocked by it.
            (self._pub_beacon if out.kind == "beacon" else self._pub_status).put(out.frame, attachment=stamp_attachment(out.stamp_s))

    # --- control (swap / rollback / status) --------------------------------------------
    def _control_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                query = self._queries.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                reply = self.handle_control(json.loads(query.payload.to_bytes() if query.payload is not None else b"{}"))
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                reply = {"ok": False, "error": f"control request is not JSON: {exc}"}
            query.reply(query.key_expr, json.dumps(reply).encode())
            query.drop()

    def handle_control(self, req: dict) -> dict:
        """Swap / rollback / status; every answer says what is active and what will act next."""
        op = req.get("op") if isinstance(req, dict) else None
        try:
            if op == "swap":
                policy = load_policy(
                    str(req.get("to", "")), self.registry, self.cfg.feature_spec or self._active_spec(), self.cfg.scenario,
                    self.cfg.runtime, self.cfg.allow_bundle_files,
                )  # fmt: skip
                frames = self._frame_spec
                same_encoders = frames is not None and frames.partition(SPEC_MODALITY_SEP)[0] == policy.feature_spec
                if same_encoders and not frame_provides(frames, policy.feature_spec, policy.modalities):
                    raise BundleError(
                        f"{policy.name} reads the Self-feature slices {', '.join(policy.modalities)}, and this vessel's frames "
                        f"are {frames!r} (its perception computes only what the running bundle reads): start the fleet "
                        "with `--features all` to swap between bundles that read different slices"
                    )
                self.decider.stage(policy)
                self.counters["swap_requests"] += 1
                return {**self.status(), "ok": True, "next": policy.name}
            if op == "rollback":
                name = self.decider.rollback()
                return {**self.status(), "ok": True, "next": name}
            if op == "status":
                return {**self.status(), "ok": True}
            return {"ok": False, "error": f"unknown op {op!r}; expected swap, rollback or status"}
        except (BundleError, RuntimeError) as exc:
            if op == "swap":
                self.counters["swaps_refused"] += 1
                if _decade(self.counters["swaps_refused"]):
                    log.warning("policy %d: refused swap #%d to %r: %s", self.cfg.usv, self.counters["swaps_refused"], req.get("to"), exc)
            return {**self.status(), "ok": False, "error": str(exc)}

    def _active_spec(self) -> str | None:
        return self.decider.policy.feature_spec

    def status(self) -> dict:
        pending = self.decider.pending
        return {
            "usv": self.cfg.usv,
            "active": self.decider.policy.name,
            "pending": pending.name if pending is not None else None,
            "counters": dict(self.counters),
        }


def _decade(n: int) -> bool:
    """1, 10, 100, ...: log a recurring condition without flooding."""
    return n > 0 and str(n).rstrip("0") == "1"
