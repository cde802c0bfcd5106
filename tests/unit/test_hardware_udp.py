"""The UDP hardware adapter: packet layout, limits, loss handling, and the sim_target process.

The first group runs the adapter against a tiny in-test target (a thread that records every
packet it gets), so what leaves the agent can be checked byte by byte. The second group starts
`python -m rig_agent.sim_target` as a separate process on loopback and runs the rig contract
(`rtho.rths.contract.check_rig_contract`) and the loss handling through the whole hardware path.
"""

from __future__ import annotations

import socket
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from support.targets import sim_target

from rig_agent.hardware import (
    HARDWARE_TWINS,
    MAGIC,
    AckStatus,
    PacketType,
    ProtocolError,
    TargetLinkError,
    UdpRig,
    make_hardware_rig,
    pack,
    parse_target,
    unpack,
)
from rtho.rths.rig import ActuatorLimits, RigSetup
from rtho.rths.rigs import make_rig

LIMITS = ActuatorLimits(stroke_m=0.05, velocity_m_s=0.2, force_n=1000.0)

# --------------------------------------------------------------------------- packet layout


def test_header_is_16_bytes_little_endian() -> None:
    data = pack(PacketType.COMMAND, sequence=0x01020304, step=7, values=[1.5, -2.0])
    assert len(data) == 16 + 16
    assert data[:4] == MAGIC == b"RTHO"
    assert struct.unpack("<HHII", data[4:16]) == (1, 2, 0x01020304, 7)
    assert struct.unpack("<2d", data[16:]) == (1.5, -2.0)
    pkt = unpack(data)
    assert (pkt.type, pkt.sequence, pkt.step) == (PacketType.COMMAND, 0x01020304, 7)
    np.testing.assert_array_equal(pkt.values, [1.5, -2.0])


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"RTH", "shorter"),
        (b"XXXX" + struct.pack("<HHII", 1, 2, 0, 0), "magic"),
        (MAGIC + struct.pack("<HHII", 9, 2, 0, 0), "version"),
        (MAGIC + struct.pack("<HHII", 1, 77, 0, 0), "type"),
        (MAGIC + struct.pack("<HHII", 1, 2, 0, 0) + b"\x00" * 5, "float64"),
        (MAGIC + struct.pack("<HHII", 1, 2, 0, 0) + b"\x00" * 8 * 257, "maximum"),
    ],
)
def test_malformed_packets_are_refused(data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        unpack(data)


def test_parse_target() -> None:
    assert parse_target("127.0.0.1:25000") == ("127.0.0.1", 25000)
    for bad in ("localhost", ":80", "host:0", "host:99999", "host:x"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_target(bad)


# --------------------------------------------------------------------------- in-test target


class EchoTarget(threading.Thread):
    """Answers COMMAND with MEASUREMENT = [command..., step]; records every packet.

    `drop_steps`: steps whose measurement is withheld; `stale_first`: before each answer send a
    measurement carrying the previous sequence (a late duplicate), which the agent must drop.
    """

    def __init__(
        self, n_meas: int, drop_steps: set[int] | None = None, stale_first: bool = False
    ) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.n_meas = n_meas
        self.drop_steps = drop_steps or set()
        self.stale_first = stale_first
        self.received: list = []
        self._halt = threading.Event()

    def run(self) -> None:
        prev_seq = None
        while not self._halt.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            pkt = unpack(data)
            self.received.append(pkt)
            if pkt.type is PacketType.COMMAND:
                meas = np.zeros(self.n_meas)
                meas[: min(self.n_meas, pkt.values.size)] = pkt.values[: self.n_meas]
                meas[-1] = pkt.step
                if self.stale_first and prev_seq is not None:
                    self.sock.sendto(
                        pack(PacketType.MEASUREMENT, prev_seq, pkt.step - 1, meas), addr
                    )
                prev_seq = pkt.sequence
                if pkt.step not in self.drop_steps:
                    self.sock.sendto(
                        pack(PacketType.MEASUREMENT, pkt.sequence, pkt.step, meas), addr
                    )
            else:
                self.sock.sendto(
                    pack(PacketType.ACK, pkt.sequence, 0, [AckStatus.OK, 3, self.n_meas, 0]), addr
                )

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2)
        self.sock.close()


@contextmanager
def echo_rig(**kwargs: object) -> Iterator[tuple[UdpRig, EchoTarget]]:
    target_kwargs = {k: kwargs.pop(k) for k in ("drop_steps", "stale_first") if k in kwargs}
    target = EchoTarget(n_meas=4, **target_kwargs)  # type: ignore[arg-type]
    target.start()
    rig = UdpRig(
        "shake-table",
        ("127.0.0.1", target.port),
        LIMITS,
        command_names=("target_disp", "force_command", "damper_current"),
        measurement_names=("m0", "m1", "m2", "step"),
        step_timeout_s=kwargs.pop("step_timeout_s", 0.05),
        **kwargs,
    )  # type: ignore[arg-type]
    rig.prepare(RigSetup(case="two-story", rate_hz=100, n_steps=50, seed=3))
    try:
        yield rig, target
    finally:
        rig.close()
        target.stop()


def _sent_commands(target: EchoTarget) -> np.ndarray:
    return np.array([p.values for p in target.received if p.type is PacketType.COMMAND])


def test_prepare_handshake_payload() -> None:
    with echo_rig() as (_, target):
        prep = target.received[0]
        assert prep.type is PacketType.PREPARE
        np.testing.assert_allclose(prep.values[:8], [100, 50, 3, 4, 3, 0.05, 0.2, 1000.0])


def test_limits_are_clamped_before_sending_and_recorded() -> None:
    with echo_rig() as (rig, target):
        # velocity 0.2 m/s at 100 Hz -> at most 2 mm per step; stroke 50 mm; force 1 kN
        requests = [[0.010, 5000.0, 2.0], [0.100, -5000.0, 2.0], [-0.100, 10.0, -3.0]]
        for cmd in requests:
            rig.exchange(np.array(cmd))
        for _ in range(40):
            rig.exchange(np.array([0.5, 0.0, 0.0]))  # far beyond the stroke
    sent = _sent_commands(target)
    np.testing.assert_allclose(sent[:3, 0], [0.002, 0.004, 0.002])
    np.testing.assert_allclose(sent[:3, 1], [1000.0, -1000.0, 10.0])
    np.testing.assert_allclose(sent[:3, 2], [2.0, 2.0, -3.0])  # a current: not a force/stroke
    assert np.all(np.abs(sent[:, 0]) <= LIMITS.stroke_m + 1e-15)
    assert np.all(np.abs(np.diff(sent[:, 0])) <= LIMITS.velocity_m_s / 100 * (1 + 1e-9))
    assert np.all(np.abs(sent[:, 1]) <= LIMITS.force_n)
    assert sent[-1, 0] == pytest.approx(LIMITS.stroke_m)
    kinds = {(e["kind"], e["channel"]) for e in rig.safety_events}
    assert {
        ("velocity_limit", "target_disp"),
        ("force_limit", "force_command"),
        ("stroke_limit", "target_disp"),
    } <= kinds
    vel = next(e for e in rig.safety_events if e["kind"] == "velocity_limit")
    assert vel["count"] > 1 and vel["step"] == 0


def test_bad_commands_never_leave_the_agent() -> None:
    with echo_rig() as (rig, target):
        rig.exchange(np.array([0.001, 1.0, 0.5]))
        with pytest.raises(ValueError, match="NaN or inf"):
            rig.exchange(np.array([np.nan, np.inf, 0.5]))
        with pytest.raises(ValueError, match="3 values"):
            rig.exchange(np.zeros(4))
    sent = _sent_commands(target)
    assert len(sent) == 1
    np.testing.assert_allclose(sent[0], [0.001, 1.0, 0.5])
    assert any(e["kind"] == "non_finite_command" for e in rig.safety_events)


def test_lost_measurement_is_held_once_and_counted() -> None:
    with echo_rig(drop_steps={2}) as (rig, _):
        out = [rig.exchange(np.array([0.001 * k, 0.0, 0.0])) for k in range(5)]
    steps = [o[-1] for o in out]
    assert steps == [0, 1, 1, 3, 4]  # step 2 held step 1's measurement
    assert rig.stats["lost"] == 1
    assert [e["kind"] for e in rig.safety_events] == ["packet_lost"]


def test_too_many_consecutive_losses_abort_with_safe_stop() -> None:
    with echo_rig(drop_steps=set(range(3, 100)), max_consecutive_losses=3) as (rig, target):
        for k in range(6):
            rig.exchange(np.array([0.001 * k, 0.0, 0.0]))  # steps 3, 4, 5 held
        with pytest.raises(TargetLinkError, match="consecutive"):
            rig.exchange(np.array([0.006, 0.0, 0.0]))  # 4th loss in a row
        with pytest.raises(TargetLinkError):
            rig.exchange(np.array([0.0, 0.0, 0.0]))  # refused until the next prepare
    types = [p.type for p in target.received]
    assert PacketType.SAFE_STOP in types
    assert types.count(PacketType.COMMAND) == 7
    assert any(e["kind"] == "link_lost" for e in rig.safety_events)


def test_stale_packets_are_dropped() -> None:
    # nothing is lost here, so the wait may be long: under two busy loops beside the suite the
    # echo thread once missed the 50-ms step timeout and a measurement was held (issue 17)
    with echo_rig(stale_first=True, step_timeout_s=2.0) as (rig, _):
        out = [rig.exchange(np.array([0.0, 0.0, 0.0]))[-1] for _ in range(6)]
    assert out == [0, 1, 2, 3, 4, 5]
    assert rig.stats["stale"] >= 5 and rig.stats["lost"] == 0


def test_no_target_fails_prepare_with_a_clear_message() -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there
    rig = UdpRig(
        "shake-table",
        ("127.0.0.1", port),
        LIMITS,
        ("target_disp",),
        ("m",),
        handshake_timeout_s=0.3,
    )
    with pytest.raises(TargetLinkError, match="no answer from the real-time target"):
        rig.prepare(RigSetup(case="two-story", rate_hz=1024, n_steps=10, seed=1))
    rig.safe_stop(np.zeros(1))  # safe at any time
    rig.close()


def test_hardware_rig_needs_limits() -> None:
    with pytest.raises(ValueError, match="limits"):
        make_hardware_rig("shake-table", "127.0.0.1:1", None)


# --------------------------------------------------------------------------- sim_target process


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["shake-table", "actuator-mr"])
def test_udp_rig_against_sim_target_passes_the_rig_contract(kind: str) -> None:
    from rtho.rths.contract import check_rig_contract

    twin = make_rig(HARDWARE_TWINS[kind])
    limits = twin.limits
    twin.close()
    with sim_target(HARDWARE_TWINS[kind]) as port:
        rig = make_hardware_rig(kind, f"127.0.0.1:{port}", limits, step_timeout_s=0.5)
        try:
            check_rig_contract(rig, "two-story" if kind == "shake-table" else "five-story-mr")
        finally:
            rig.close()
        assert rig.stats["lost"] == 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "options",
    [
        {"sensor_noise": False, "perturb_plant": False},
        # the perturbation and its scale cross the link in one PREPARE slot
        {"sensor_noise": False, "perturb_plant": True, "perturb_scale": 0.5},
        # fault injection crosses in PREPARE slots 10-12
        {
            "sensor_noise": False,
            "transport_delay_s": 0.01,
            "sensor_dropout_s": 0.1,
            "gain_error": -0.2,
        },
    ],
)
def test_sim_target_matches_the_in_process_plant(options: dict) -> None:
    """The same commands give the same measurements through UDP as in-process (no noise)."""
    local = make_rig("sim-shake-table")
    limits = local.limits
    setup = RigSetup(case="two-story", rate_hz=1024, n_steps=200, seed=11, options=options)
    t = np.arange(200) / 1024
    commands = [
        np.full(len(local.command_names), 0.2 * limits.stroke_m * np.sin(2 * np.pi * 2 * x))
        for x in t
    ]
    local.prepare(setup)
    expected = np.array([local.exchange(c) for c in commands])
    local.close()
    with sim_target("sim-shake-table") as port:
        rig = make_hardware_rig("shake-table", f"127.0.0.1:{port}", limits, step_timeout_s=0.5)
        rig.prepare(setup)
        got = np.array([rig.exchange(c) for c in commands])
        rig.safe_stop(commands[-1])
        rig.close()
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.timeout(120)
def test_sim_target_dropping_packets() -> None:
    twin = make_rig("sim-shake-table")
    limits, n_cmd = twin.limits, len(twin.command_names)
    twin.close()
    with sim_target("sim-shake-table", drop="20,40-41,100-") as port:
        rig = make_hardware_rig(
            "shake-table",
            f"127.0.0.1:{port}",
            limits,
            step_timeout_s=0.05,
            max_consecutive_losses=3,
        )
        rig.prepare(RigSetup(case="two-story", rate_hz=1024, n_steps=400, seed=5))
        zero = np.zeros(n_cmd)
        for _ in range(100):
            rig.exchange(zero)
        assert rig.stats["lost"] == 3  # step 20 once, steps 40-41 twice in a row
        for _ in range(3):
            rig.exchange(zero)  # 100, 101, 102 held
        with pytest.raises(TargetLinkError):
            rig.exchange(zero)  # 103: the 4th consecutive loss
        rig.close()
    kinds = [e["kind"] for e in rig.safety_events]
    assert "link_lost" in kinds and "safe_stop_unacknowledged" not in kinds


class _CaptureSocket:
    """Stands in for the target's UDP socket: records what the target sends."""

    def __init__(self) -> None:
        self.sent: list = []

    def sendto(self, data: bytes, addr: object) -> None:
        self.sent.append(unpack(data))


def test_sim_target_rules_hold_missing_steps_cache_repeats_drop_stale() -> None:
    from rig_agent.sim_target import SimTarget, parse_drop_spec

    sock = _CaptureSocket()
    target = SimTarget("sim-shake-table", sock, parse_drop_spec("5"), watchdog_s=1.0)  # type: ignore[arg-type]
    lim = make_rig("sim-shake-table").limits
    prep = [1024, 50, 1, 7, 2, lim.stroke_m, lim.velocity_m_s, lim.force_n, 0.0, 0.0]
    target.handle(pack(PacketType.PREPARE, 1, 0, prep), "agent")
    assert sock.sent[-1].type is PacketType.ACK and sock.sent[-1].values[0] == AckStatus.OK
    assert sock.sent[-1].values[3] == 1024
    n_meas = int(sock.sent[-1].values[2])
    target.handle(pack(PacketType.COMMAND, 2, 0, [0.001]), "agent")
    first = sock.sent[-1]
    assert (first.type, first.sequence, first.step, first.values.size) == (
        PacketType.MEASUREMENT,
        2,
        0,
        n_meas,
    )
    target.handle(pack(PacketType.COMMAND, 3, 0, [0.001]), "agent")  # a repeat: from cache
    np.testing.assert_array_equal(sock.sent[-1].values, first.values)
    assert target.next_step == 1
    target.handle(pack(PacketType.COMMAND, 4, 3, [0.001]), "agent")  # steps 1, 2 never came
    assert target.next_step == 4 and target.rig.step_index == 4  # held over the gap
    n_sent = len(sock.sent)
    target.handle(pack(PacketType.COMMAND, 5, 2, [0.001]), "agent")  # stale: dropped
    target.handle(pack(PacketType.COMMAND, 6, 5, [0.001]), "agent")  # step 5: withheld (--drop)
    assert len(sock.sent) == n_sent and target.next_step == 6
    target.handle(pack(PacketType.SAFE_STOP, 7, 6, [0.001]), "agent")
    assert sock.sent[-1].type is PacketType.ACK and not target.running
    target.handle(pack(PacketType.COMMAND, 8, 6, [0.001]), "agent")  # after the stop: refused
    assert sock.sent[-1].type is PacketType.ACK
    assert sock.sent[-1].values[0] == AckStatus.NOT_PREPARED
    target.handle(b"garbage", "agent")  # ignored
    target.handle(pack(PacketType.PREPARE, 9, 0, [1024, 50, 2, 7, 2, 1, 1, 1, 0, 0]), "agent")
    assert sock.sent[-1].values[0] == AckStatus.COUNTS_MISMATCH
    with pytest.raises(ValueError, match="--drop"):
        parse_drop_spec("1,x-")


@pytest.mark.timeout(60)
def test_sim_target_refuses_a_bad_perturbation_scale_and_stays_up() -> None:
    twin = make_rig("sim-shake-table")
    limits, n_c, n_m = twin.limits, len(twin.command_names), len(twin.measurement_names)
    twin.close()
    head = [1024, 10, n_c, n_m, 1, limits.stroke_m, limits.velocity_m_s, limits.force_n, 0.0]
    with sim_target("sim-shake-table") as port:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(5.0)
        try:
            for seq, perturb in ((1, -2.0), (2, 0.5)):  # a negative scale, then a good one
                sock.sendto(pack(PacketType.PREPARE, seq, 0, [*head, perturb]), ("127.0.0.1", port))
                ack = unpack(sock.recv(4096))
                assert ack.type is PacketType.ACK and ack.sequence == seq
                expected = AckStatus.BAD_PACKET if perturb < 0 else AckStatus.OK
                assert int(ack.values[0]) == expected
        finally:
            sock.close()
