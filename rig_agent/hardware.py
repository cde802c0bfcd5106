"""Rig adapter for an external real-time target (dSPACE, Speedgoat, LabVIEW) over UDP.

The agent's fixed-step loop calls `UdpRig.exchange(command)` once per step; the adapter sends one
command packet to the target and waits for that step's measurement packet. The message set is a
small cousin of OpenFresco's site-shadow protocol (``SRC/FrescoGlobals.h``: setup / setTrialResponse
/ getDaqResponse / shutdown), reimplemented from its description, with fixed-size binary packets so
a Simulink or LabVIEW model can decode them with a byte-unpack block.

Packet layout (all little-endian)::

    offset size type     field
    0      4    bytes    magic     b"RTHO"
    4      2    u16      version   1
    6      2    u16      type      1 PREPARE, 2 COMMAND, 3 MEASUREMENT, 4 SAFE_STOP, 5 ACK, 6 CLOSE
    8      4    u32      sequence  sender's packet counter; a reply echoes the request's sequence
    12     4    u32      step      loop step index k (0-based) of COMMAND / MEASUREMENT
    16     8*N  f64[N]   values    payload, N <= 256 (OpenFresco's default data size)

Payloads:

    PREPARE     agent -> target  [rate_hz, n_steps, n_commands, n_measurements, seed,
                                  stroke_m, velocity_m_s, force_n, sensor_noise, perturb,
                                  transport_delay_s, sensor_dropout_s, gain_error]
                                 (perturb: 0 = nominal plant, else the perturbation scale;
                                 the last three inject faults in a simulated target,
                                 dropout -1 = none; a real target ignores them)
    ACK         target -> agent  [status, n_commands, n_measurements, rate_hz]
                                 status 0 ok, -1 counts mismatch, -2 not prepared, -3 bad packet
    COMMAND     agent -> target  the n_commands command values of step k (already limited)
    MEASUREMENT target -> agent  the n_measurements measured values after step k's command
    SAFE_STOP   agent -> target  the last command; the target ramps to rest, then ACKs
    CLOSE       agent -> target  end of test, release the rig; ACKed

Timing and loss rules (agent side):

- A measurement must arrive within ``step_timeout_s`` (default 2 × the step period, our choice: one
  period of slack for the network and the target's own step). A packet whose sequence is not the
  one just sent (a late answer to an earlier step, a duplicate) is dropped and counted as stale.
- A lost measurement is replaced by the last one (zero-order hold) and counted; more than
  ``max_consecutive_losses`` (default 3, our choice) losses in a row abort the test: a safety event
  ``link_lost`` is recorded, the target is ramped to rest (SAFE_STOP) and `exchange` raises
  `TargetLinkError`.
- Limits are enforced before anything is sent, like UI-SimCor's per-step ``CheckLimit`` (stroke cap,
  displacement increment, force cap): displacement commands are clamped to ±stroke and their
  increment to velocity/rate, force commands to ±force; every clamp is a safety event. A command
  of the wrong length or with NaN/inf raises ValueError and is not sent. Nothing beyond stroke /
  velocity / force leaves the agent.

Handshakes: PREPARE, SAFE_STOP and CLOSE are re-sent until their ACK (with the same sequence)
arrives: PREPARE for up to ``handshake_timeout_s`` (default 5 s), SAFE_STOP for up to
``safe_stop_timeout_s`` (default 10 s; an unacknowledged SAFE_STOP is a safety event). COMMAND is
never re-sent: a real-time step that missed its slot is gone. The socket is connected to the
target, so datagrams from any other address are ignored by the kernel.

Target side expectations (see `rig_agent.sim_target` for a working one): answer each COMMAND with
one MEASUREMENT echoing its sequence and step; on a missing step hold the previous command; ramp
to rest by itself when no command arrived for a watchdog time while a test runs.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from rtho.rths.rig import ActuatorLimits, RigSetup
from rtho.spec import check_params

MAGIC = b"RTHO"
VERSION = 1
HEADER = struct.Struct("<4sHHII")
MAX_VALUES = 256  # OpenFresco's OF_Network_dataSize default (SRC/FrescoGlobals.h)
DEFAULT_MAX_CONSECUTIVE_LOSSES = 3  # our choice: 3 held steps are ~3 ms at 1024 Hz
DEFAULT_SAFE_STOP_TIMEOUT_S = 10.0  # our choice: bound on waiting for the target's ramp-down
DEFAULT_HANDSHAKE_TIMEOUT_S = 5.0  # our choice: a target may (re)build its model on PREPARE

log = logging.getLogger("rig_agent.hardware")


class PacketType(IntEnum):
    """The `type` field of the header."""

    PREPARE = 1
    COMMAND = 2
    MEASUREMENT = 3
    SAFE_STOP = 4
    ACK = 5
    CLOSE = 6


class AckStatus(IntEnum):
    """The first payload value of an ACK."""

    OK = 0
    COUNTS_MISMATCH = -1
    NOT_PREPARED = -2
    BAD_PACKET = -3


class ProtocolError(ValueError):
    """A datagram that is not an RTHO packet (bad magic, version, type or length)."""


class TargetLinkError(RuntimeError):
    """The real-time target stopped answering (or refused); the rig was ramped to rest."""


@dataclass(frozen=True)
class Packet:
    """One decoded packet."""

    type: PacketType
    sequence: int
    step: int
    values: np.ndarray


def pack(ptype: PacketType | int, sequence: int, step: int, values: Any = ()) -> bytes:
    """Encode one packet (header + float64 payload, little-endian)."""
    arr = np.asarray(values, dtype="<f8").ravel()
    if arr.size > MAX_VALUES:
        raise ProtocolError(f"payload of {arr.size} values exceeds the maximum {MAX_VALUES}")
    header = HEADER.pack(MAGIC, VERSION, int(ptype), sequence & 0xFFFFFFFF, step & 0xFFFFFFFF)
    return header + arr.tobytes()


def unpack(data: bytes) -> Packet:
    """Decode one packet; raise ProtocolError on anything malformed."""
    if len(data) < HEADER.size:
        raise ProtocolError(f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, ptype, seq, step = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}")
    if version != VERSION:
        raise ProtocolError(f"unsupported protocol version {version}")
    body = len(data) - HEADER.size
    if body % 8:
        raise ProtocolError(f"payload of {body} bytes is not a whole number of float64")
    if body // 8 > MAX_VALUES:
        raise ProtocolError(f"payload of {body // 8} values exceeds the maximum {MAX_VALUES}")
    try:
        kind = PacketType(ptype)
    except ValueError as exc:
        raise ProtocolError(f"unknown packet type {ptype}") from exc
    values = np.frombuffer(data, dtype="<f8", offset=HEADER.size).astype(np.float64)
    return Packet(kind, seq, step, values)


def parse_target(text: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port) with a clear error."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"target must be HOST:PORT (e.g. 192.168.1.20:25000), got {text!r}")
    return host, int(port)


def classify_command(name: str) -> str:
    """Which limit applies to a command channel: 'disp' (m), 'force' (N) or 'none'.

    Displacement-like channels (names containing 'disp' or 'pos') get the stroke and velocity
    limits, force channels ('force') the force limit; others (e.g. a damper current in A) pass
    unchanged apart from the finiteness check.
    """
    lname = name.lower()
    if "force" in lname:
        return "force"
    if "disp" in lname or "pos" in lname:
        return "disp"
    return "none"


class UdpRig:
    """A `rtho.rths.rig.Rig` whose plant is an external real-time target reached over UDP.

    Parameters
    ----------
    kind : the hardware rig kind, e.g. ``"shake-table"``.
    target : (host, port) of the target.
    limits : the rig's hard limits (required: hardware never runs without them).
    command_names, measurement_names : the channel layout agreed with the target model.
    step_timeout_s : per-step measurement timeout; default 2 × the step period.
    max_consecutive_losses : more lost measurements in a row than this abort the test.
    """

    def __init__(
        self,
        kind: str,
        target: tuple[str, int],
        limits: ActuatorLimits,
        command_names: tuple[str, ...],
        measurement_names: tuple[str, ...],
        step_timeout_s: float | None = None,
        max_consecutive_losses: int = DEFAULT_MAX_CONSECUTIVE_LOSSES,
        safe_stop_timeout_s: float = DEFAULT_SAFE_STOP_TIMEOUT_S,
        handshake_timeout_s: float = DEFAULT_HANDSHAKE_TIMEOUT_S,
    ) -> None:
        if not isinstance(limits, ActuatorLimits):
            raise ValueError("hardware rigs need limits (stroke_m, velocity_m_s, force_n)")
        if max_consecutive_losses < 0:
            raise ValueError("max_consecutive_losses must be >= 0")
        self.kind = kind
        self.target = target
        self.limits = limits
        self.command_names = tuple(command_names)
        self.measurement_names = tuple(measurement_names)
        self._limit_kind = [classify_command(n) for n in self.command_names]
        self._step_timeout_cfg = step_timeout_s
        self.max_consecutive_losses = int(max_consecutive_losses)
        self.safe_stop_timeout_s = float(safe_stop_timeout_s)
        self.handshake_timeout_s = float(handshake_timeout_s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.connect(target)
        self._seq = 0
        self._step = 0
        self._rate_hz = 0
        self._n_steps = 0
        self.step_timeout_s = 0.0
        self._prepared = False
        self._faulted = False
        self._stopped = False
        self._last_meas = np.zeros(len(self.measurement_names))
        self._last_sent = np.zeros(len(self.command_names))
        self._consecutive = 0
        self._events: dict[tuple[str, str], dict[str, Any]] = {}
        self.safety_events: list[dict[str, Any]] = []
        self.stats: dict[str, int] = {
            "sent": 0,
            "received": 0,
            "lost": 0,
            "stale": 0,
            "malformed": 0,
            "clamped": 0,
        }

    # -- plumbing -------------------------------------------------------------------------------

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _send(self, ptype: PacketType, step: int, values: Any = ()) -> int:
        seq = self._next_seq()
        try:
            self._sock.send(pack(ptype, seq, step, values))
        except OSError as exc:  # e.g. ICMP port unreachable surfaced on a connected socket
            log.debug("send failed: %s", exc)
        self.stats["sent"] += 1
        return seq

    def _receive(self, seq: int, ptype: PacketType, deadline: float) -> Packet | None:
        """Wait until `deadline` (monotonic s) for packet `ptype` answering `seq`."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            self._sock.settimeout(remaining)
            try:
                data = self._sock.recv(HEADER.size + 8 * MAX_VALUES + 8)
            except TimeoutError:
                return None
            except OSError as exc:  # connection refused (no target listening)
                log.debug("receive failed: %s", exc)
                time.sleep(min(remaining, 0.001))
                continue
            try:
                packet = unpack(data)
            except ProtocolError as exc:
                self.stats["malformed"] += 1
                log.debug("dropped malformed packet: %s", exc)
                continue
            if packet.sequence != seq or packet.type != ptype:
                self.stats["stale"] += 1
                continue
            return packet

    def _event(self, kind: str, channel: str, step: int, **detail: Any) -> None:
        """Record a safety event; repeats of the same (kind, channel) only bump its count."""
        key = (kind, channel)
        if key in self._events:
            ev = self._events[key]
            ev["count"] += 1
            ev["last_step"] = step
            return
        ev = {
            "kind": kind,
            "source": "rig",
            "channel": channel,
            "step": step,
            "t": step / self._rate_hz if self._rate_hz else 0.0,
            "count": 1,
            "last_step": step,
            **detail,
        }
        self._events[key] = ev
        self.safety_events.append(ev)
        log.warning("safety event %s on %s at step %d %s", kind, channel, step, detail or "")

    # -- limits ---------------------------------------------------------------------------------

    def enforce_limits(self, command: np.ndarray) -> np.ndarray:
        """Clamp a command to stroke / velocity / force; record a safety event per clamp."""
        cmd = np.array(command, dtype=np.float64).ravel()
        if cmd.shape != (len(self.command_names),):
            raise ValueError(
                f"{self.kind}: command must have {len(self.command_names)} values "
                f"({', '.join(self.command_names)}), got {cmd.size}"
            )
        if not np.all(np.isfinite(cmd)):
            bad = [n for n, v in zip(self.command_names, cmd, strict=True) if not np.isfinite(v)]
            for name in bad:
                self._event("non_finite_command", name, self._step)
            raise ValueError(f"{self.kind}: command contains NaN or inf ({', '.join(bad)})")
        out = cmd.copy()
        dt = 1.0 / self._rate_hz if self._rate_hz else 0.0
        for i, kind in enumerate(self._limit_kind):
            name = self.command_names[i]
            value = out[i]
            if kind == "disp":
                cap = self.limits.stroke_m
                if abs(value) > cap:
                    self._event("stroke_limit", name, self._step, requested=float(value), limit=cap)
                    value = math.copysign(cap, value)
                if dt > 0.0:
                    dmax = self.limits.velocity_m_s * dt
                    delta = value - self._last_sent[i]
                    if abs(delta) > dmax * (1.0 + 1e-12):
                        self._event(
                            "velocity_limit",
                            name,
                            self._step,
                            requested=float(delta / dt),
                            limit=self.limits.velocity_m_s,
                        )
                        value = self._last_sent[i] + math.copysign(dmax, delta)
            elif kind == "force":
                cap = self.limits.force_n
                if abs(value) > cap:
                    self._event("force_limit", name, self._step, requested=float(value), limit=cap)
                    value = math.copysign(cap, value)
            if value != cmd[i]:
                self.stats["clamped"] += 1
            out[i] = value
        return out

    # -- Rig protocol ---------------------------------------------------------------------------

    def prepare(self, setup: RigSetup) -> None:
        """Handshake: send PREPARE (rate, n_steps, counts, seed, limits) and wait for the ACK."""
        if setup.rate_hz <= 0 or setup.n_steps <= 0:
            raise ValueError("setup.rate_hz and setup.n_steps must be > 0")
        check_params(setup.case, setup.params, require_all=False)
        self._rate_hz = int(setup.rate_hz)
        self._n_steps = int(setup.n_steps)
        period = 1.0 / self._rate_hz
        self.step_timeout_s = (
            float(self._step_timeout_cfg) if self._step_timeout_cfg else 2.0 * period
        )
        self._step = 0
        self._consecutive = 0
        self._faulted = False
        self._stopped = False
        self._events = {}
        self.safety_events = []
        self.stats = {k: 0 for k in self.stats}
        self._last_meas = np.zeros(len(self.measurement_names))
        self._last_sent = np.zeros(len(self.command_names))
        options = setup.options or {}
        payload = [
            self._rate_hz,
            self._n_steps,
            len(self.command_names),
            len(self.measurement_names),
            float(setup.seed % 2**32),
            self.limits.stroke_m,
            self.limits.velocity_m_s,
            self.limits.force_n,
            1.0 if options.get("sensor_noise", True) else 0.0,
            # the perturbation scale, 0 without perturbation (one slot: the protocol is unchanged)
            float(options.get("perturb_scale", 1.0)) if options.get("perturb_plant") else 0.0,
            # fault injection of a simulated target (rtho.rths.rigs.FAULT_OPTIONS); a real
            # target ignores slots 10-12. Dropout -1: none.
            float(options.get("transport_delay_s") or 0.0),
            -1.0 if options.get("sensor_dropout_s") is None else float(options["sensor_dropout_s"]),
            float(options.get("gain_error") or 0.0),
        ]
        deadline = time.monotonic() + self.handshake_timeout_s
        ack = None
        while ack is None and time.monotonic() < deadline:
            seq = self._send(PacketType.PREPARE, 0, payload)
            ack = self._receive(seq, PacketType.ACK, min(deadline, time.monotonic() + 0.25))
        if ack is None:
            raise TargetLinkError(
                f"{self.kind}: no answer from the real-time target at "
                f"{self.target[0]}:{self.target[1]} within {self.handshake_timeout_s:g} s "
                "(is the target model running and listening on that port?)"
            )
        status = int(ack.values[0]) if ack.values.size else int(AckStatus.BAD_PACKET)
        if status != AckStatus.OK:
            counts = ack.values[1:3].astype(int).tolist() if ack.values.size >= 3 else "?"
            raise TargetLinkError(
                f"{self.kind}: target refused PREPARE (status {status}); it expects "
                f"[n_commands, n_measurements] = {counts}, the agent sends "
                f"[{len(self.command_names)}, {len(self.measurement_names)}]"
            )
        self._prepared = True
        log.info(
            "target %s:%d prepared: %d Hz, %d steps, step timeout %.2f ms",
            self.target[0],
            self.target[1],
            self._rate_hz,
            self._n_steps,
            1e3 * self.step_timeout_s,
        )

    def exchange(self, command: np.ndarray) -> np.ndarray:
        """Send step k's (limited) command; return step k's measurement (held if lost)."""
        if not self._prepared:
            raise TargetLinkError(f"{self.kind}: exchange before prepare")
        if self._faulted or self._stopped:
            raise TargetLinkError(f"{self.kind}: the rig was stopped; prepare a new test first")
        step = self._step
        cmd = self.enforce_limits(command)
        seq = self._send(PacketType.COMMAND, step, cmd)
        self._last_sent = cmd
        self._step += 1
        packet = self._receive(seq, PacketType.MEASUREMENT, time.monotonic() + self.step_timeout_s)
        if packet is not None and packet.values.size == len(self.measurement_names):
            self.stats["received"] += 1
            self._consecutive = 0
            self._last_meas = packet.values.copy()
            return packet.values.copy()
        if packet is not None:
            self.stats["malformed"] += 1
        self.stats["lost"] += 1
        self._consecutive += 1
        self._event("packet_lost", "measurement", step, timeout_s=self.step_timeout_s)
        if self._consecutive > self.max_consecutive_losses:
            self._faulted = True
            self._event(
                "link_lost",
                "measurement",
                step,
                consecutive_losses=self._consecutive,
                max_consecutive_losses=self.max_consecutive_losses,
            )
            self.safe_stop(cmd)
            raise TargetLinkError(
                f"{self.kind}: {self._consecutive} consecutive measurements lost at step {step} "
                f"(more than {self.max_consecutive_losses}); the rig was ramped to rest"
            )
        return self._last_meas.copy()

    def safe_stop(self, last_command: np.ndarray) -> None:
        """Ask the target to ramp to rest from `last_command`; wait for its ACK (bounded).

        Safe to call at any time and more than once; never raises.
        """
        if not self._prepared:
            return
        try:
            last = np.asarray(last_command, dtype=np.float64).ravel()
            if last.shape != self._last_sent.shape or not np.all(np.isfinite(last)):
                last = self._last_sent
            # never ask for more than the limits, even to ramp down from
            last = np.array(
                [
                    np.clip(v, -self.limits.stroke_m, self.limits.stroke_m)
                    if k == "disp"
                    else np.clip(v, -self.limits.force_n, self.limits.force_n)
                    if k == "force"
                    else v
                    for v, k in zip(last, self._limit_kind, strict=True)
                ],
                dtype=np.float64,
            )
            deadline = time.monotonic() + self.safe_stop_timeout_s
            ack = None
            while ack is None and time.monotonic() < deadline:
                seq = self._send(PacketType.SAFE_STOP, self._step, last)
                ack = self._receive(seq, PacketType.ACK, min(deadline, time.monotonic() + 0.5))
            self._stopped = True
            if ack is None:
                self._event(
                    "safe_stop_unacknowledged",
                    "target",
                    self._step,
                    timeout_s=self.safe_stop_timeout_s,
                )
                log.error(
                    "target did not acknowledge SAFE_STOP within %.1f s: check the rig "
                    "(the target's own watchdog must bring it to rest)",
                    self.safe_stop_timeout_s,
                )
            else:
                log.info("target acknowledged SAFE_STOP at step %d", self._step)
        except Exception:  # safe_stop must never raise
            log.exception("safe_stop failed")

    def close(self) -> None:
        """Tell the target the test is over (best effort) and release the socket."""
        try:
            if self._prepared:
                seq = self._send(PacketType.CLOSE, self._step)
                self._receive(seq, PacketType.ACK, time.monotonic() + 0.2)
        finally:
            self._prepared = False
            self._sock.close()


def make_hardware_rig(
    kind: str, target: str | tuple[str, int], limits: ActuatorLimits | None, **config: Any
) -> UdpRig:
    """Build the UDP adapter for a hardware kind, with its simulated twin's channel layout.

    The hardware kinds use the channel names of their simulated twins (``shake-table`` ->
    ``sim-shake-table``, ``actuator-mr`` -> ``sim-actuator-mr``) so the real-time loop treats both
    alike; the target model must send and expect the values in that order.
    """
    if limits is None:
        raise ValueError(
            f"rig kind {kind!r} is hardware: limits (stroke_m, velocity_m_s, force_n) are required"
        )
    twin_kind = HARDWARE_TWINS.get(kind)
    if twin_kind is None:
        raise ValueError(f"{kind!r} is not a hardware rig kind (known: {sorted(HARDWARE_TWINS)})")
    from rtho.rths.rigs import make_rig  # lazy: the plants are only needed for the layout

    twin = make_rig(twin_kind, limits=limits)
    try:
        command_names = tuple(twin.command_names)
        measurement_names = tuple(twin.measurement_names)
    finally:
        twin.close()
    host_port = parse_target(target) if isinstance(target, str) else target
    return UdpRig(kind, host_port, limits, command_names, measurement_names, **config)


#: hardware kind -> simulated twin whose plant `rig_agent.sim_target` runs and whose layout it uses
HARDWARE_TWINS: dict[str, str] = {
    "shake-table": "sim-shake-table",
    "actuator-mr": "sim-actuator-mr",
}
