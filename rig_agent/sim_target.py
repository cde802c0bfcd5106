"""A simulated real-time target behind the RTHO UDP protocol, for exercising the hardware path.

    python -m rig_agent.sim_target --port 25000 --kind sim-shake-table

runs the simulated plant of ``rtho.rths.rigs.make_rig(kind)`` and answers the packets of
`rig_agent.hardware` (PREPARE / COMMAND / SAFE_STOP / CLOSE) on a UDP port, as a dSPACE or
Speedgoat model would. An agent started with ``--rig shake-table --target 127.0.0.1:25000`` then
runs its tests through the real UDP adapter. ``--port 0`` picks a free port; the first line on
stdout is always ``RTHO sim target listening on HOST:PORT``.

Target behaviour (the rules a real target model should follow too):

- COMMAND for step k: steps the plant once and answers a MEASUREMENT echoing the sequence and k.
  Steps that never arrived are filled by holding the previous command (the real-time clock of a
  target runs on); a repeat of the last step is answered from cache without stepping again; older
  steps are dropped.
- SAFE_STOP: ramps the plant to rest (``Rig.safe_stop``) and ACKs.
- Watchdog: while a test runs, no packet for ``--watchdog`` seconds ramps the plant to rest.

Fault injection for tests: ``--drop 100-103,500,900-`` withholds the measurements of those steps
(``900-`` means every step from 900 on) so the agent's loss handling can be checked.
"""

from __future__ import annotations

import logging
import socket
import sys
from typing import Any

import click
import numpy as np

from rig_agent.hardware import (
    HEADER,
    MAX_VALUES,
    AckStatus,
    PacketType,
    ProtocolError,
    pack,
    unpack,
)
from rtho.cases import case_for_rig_kind
from rtho.rths.rig import ActuatorLimits, RigSetup

# the simulated rig kinds a target can stand for, and the case each one's tests belong to
KIND_CASE = {kind: case_for_rig_kind(kind) for kind in ("sim-shake-table", "sim-actuator-mr")}

log = logging.getLogger("rig_agent.sim_target")


def parse_drop_spec(spec: str) -> list[tuple[int, int | None]]:
    """'100-103,500,900-' -> [(100, 103), (500, 500), (900, None)] (inclusive step ranges)."""
    out: list[tuple[int, int | None]] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                lo, hi = part.split("-", 1)
                out.append((int(lo), int(hi) if hi.strip() else None))
            else:
                out.append((int(part), int(part)))
        except ValueError as exc:
            raise ValueError(f"--drop: cannot read {part!r} (use e.g. 100-103,500,900-)") from exc
    return out


class SimTarget:
    """The target state machine: one simulated rig, one test at a time."""

    def __init__(
        self,
        kind: str,
        sock: socket.socket,
        drop: list[tuple[int, int | None]],
        watchdog_s: float,
        rig_config: dict[str, Any] | None = None,
    ) -> None:
        if kind not in KIND_CASE:
            raise ValueError(f"--kind must be one of {sorted(KIND_CASE)}, got {kind!r}")
        self.kind = kind
        self.sock = sock
        self.drop = drop
        self.watchdog_s = watchdog_s
        self.rig_config = rig_config or {}
        self.rig: Any = None
        self._rig_limits: ActuatorLimits | None = None
        self.running = False
        self.prepared = False
        self.next_step = 0
        self.last_cmd = np.zeros(0)
        self.cached: tuple[int, np.ndarray] | None = None
        self.rate_hz = 0
        self.steps_done = 0
        self.tests = 0

    def warm_up(self) -> None:
        """Build the default plant and run a few steps, so compiled kernels are ready."""
        from rtho.rths.rigs import RIG_KINDS

        self._ensure_rig(RIG_KINDS[self.kind].limits)
        self.rig.prepare(RigSetup(case=KIND_CASE[self.kind], rate_hz=1024, n_steps=16, seed=0))
        zero = np.zeros(len(self.rig.command_names))
        for _ in range(16):
            self.rig.exchange(zero)
        self.rig.safe_stop(zero)

    def _dropped(self, step: int) -> bool:
        return any(lo <= step and (hi is None or step <= hi) for lo, hi in self.drop)

    def _reply(self, addr: Any, ptype: PacketType, seq: int, step: int, values: Any) -> None:
        try:
            self.sock.sendto(pack(ptype, seq, step, values), addr)
        except OSError as exc:  # no route back (link down, blackholed): the target runs on
            log.warning("reply to %s for step %d not sent: %s", addr, step, exc)

    def _ack(self, addr: Any, seq: int, status: int) -> None:
        n_c = len(self.rig.command_names) if self.rig is not None else 0
        n_m = len(self.rig.measurement_names) if self.rig is not None else 0
        self._reply(addr, PacketType.ACK, seq, 0, [status, n_c, n_m, float(self.rate_hz)])

    def _ensure_rig(self, limits: ActuatorLimits) -> None:
        from rtho.rths.rigs import make_rig

        if self.rig is None or self._rig_limits != limits:
            if self.rig is not None:
                self.rig.close()
            self.rig = make_rig(self.kind, limits=limits, **self.rig_config)
            self._rig_limits = limits

    def handle(self, data: bytes, addr: Any) -> None:
        """Process one datagram."""
        try:
            pkt = unpack(data)
        except ProtocolError as exc:
            log.warning("dropped malformed datagram from %s: %s", addr, exc)
            return
        v = pkt.values
        if pkt.type is PacketType.PREPARE:
            if v.size < 10:
                self._ack(addr, pkt.sequence, AckStatus.BAD_PACKET)
                return
            rate, n_steps, n_c, n_m, seed = (int(x) for x in v[:5])
            limits = ActuatorLimits(float(v[5]), float(v[6]), float(v[7]))
            self._ensure_rig(limits)
            if (n_c, n_m) != (len(self.rig.command_names), len(self.rig.measurement_names)):
                self._ack(addr, pkt.sequence, AckStatus.COUNTS_MISMATCH)
                return
            options: dict[str, Any] = {
                "sensor_noise": bool(v[8]),
                "perturb_plant": bool(v[9]),
                "perturb_scale": float(v[9]) or 1.0,  # the slot carries the scale, 0 = off
            }
            if v.size >= 13:  # fault injection (rig_agent.hardware PREPARE slots 10-12)
                # 0 (dropout -1) = none asked for this test: the target's own config stands
                for slot, name in ((10, "transport_delay_s"), (12, "gain_error")):
                    if v[slot] != 0.0:
                        options[name] = float(v[slot])
                if v[11] >= 0.0:
                    options["sensor_dropout_s"] = float(v[11])
            try:
                self.rig.prepare(
                    RigSetup(
                        case=KIND_CASE[self.kind],
                        rate_hz=rate,
                        n_steps=n_steps,
                        seed=seed,
                        options=options,
                    )
                )
            except ValueError as exc:  # e.g. a negative perturbation scale: refuse, stay up
                log.warning("refused PREPARE from %s: %s", addr, exc)
                self._ack(addr, pkt.sequence, AckStatus.BAD_PACKET)
                return
            self.prepared, self.running, self.next_step, self.cached = True, True, 0, None
            self.last_cmd = np.zeros(n_c)
            self.rate_hz = rate
            self.tests += 1
            log.info("prepared test %d: %d Hz, %d steps, seed %d", self.tests, rate, n_steps, seed)
            self._ack(addr, pkt.sequence, AckStatus.OK)
        elif pkt.type is PacketType.COMMAND:
            if not self.prepared or not self.running:
                self._ack(addr, pkt.sequence, AckStatus.NOT_PREPARED)
                return
            if v.size != len(self.rig.command_names):
                self._ack(addr, pkt.sequence, AckStatus.BAD_PACKET)
                return
            step = pkt.step
            if self.cached is not None and step == self.cached[0]:
                meas = self.cached[1]  # a repeat: answer from cache, do not step twice
            elif step < self.next_step:
                return  # stale
            else:
                while self.next_step < step:  # hold the previous command over missing steps
                    self.rig.exchange(self.last_cmd)
                    self.next_step += 1
                meas = np.asarray(self.rig.exchange(v.copy()), dtype=np.float64)
                self.last_cmd = v.copy()
                self.next_step = step + 1
                self.steps_done += 1
                self.cached = (step, meas)
            if not self._dropped(step):
                self._reply(addr, PacketType.MEASUREMENT, pkt.sequence, step, meas)
        elif pkt.type is PacketType.SAFE_STOP:
            if self.running and self.rig is not None:
                last = v if v.size == len(self.rig.command_names) else self.last_cmd
                self.rig.safe_stop(last)
                self.running = False
                log.info("safe stop at step %d", self.next_step)
            self._ack(addr, pkt.sequence, AckStatus.OK)
        elif pkt.type is PacketType.CLOSE:
            self.running = False
            self.prepared = False
            self._ack(addr, pkt.sequence, AckStatus.OK)
        else:
            self._ack(addr, pkt.sequence, AckStatus.BAD_PACKET)

    def watchdog(self) -> None:
        """No packet for `watchdog_s` during a test: ramp to rest on our own."""
        if self.running and self.rig is not None:
            log.warning("watchdog: no command for %.2f s, ramping to rest", self.watchdog_s)
            self.rig.safe_stop(self.last_cmd)
            self.running = False

    def serve_forever(self) -> None:
        """Receive and answer packets until the process is stopped."""
        self.sock.settimeout(self.watchdog_s)
        while True:
            try:
                data, addr = self.sock.recvfrom(HEADER.size + 8 * MAX_VALUES + 8)
            except TimeoutError:
                self.watchdog()
                continue
            except ConnectionResetError:
                continue
            self.handle(data, addr)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option(
    "--port",
    type=int,
    default=25000,
    show_default=True,
    help="UDP port to listen on (0 picks a free one and prints it).",
)
@click.option(
    "--kind",
    type=click.Choice(sorted(KIND_CASE)),
    default="sim-shake-table",
    show_default=True,
    help="Simulated plant to run behind the protocol.",
)
@click.option(
    "--drop",
    default="",
    help="Withhold the measurements of these steps, e.g. "
    "'100-103,500,900-' (fault injection for tests).",
)
@click.option(
    "--watchdog",
    type=float,
    default=1.0,
    show_default=True,
    help="Seconds without a command before the target ramps to rest by itself.",
)
@click.option("-v", "--verbose", is_flag=True, help="Log every test to stderr.")
def main(host: str, port: int, kind: str, drop: str, watchdog: float, verbose: bool) -> None:
    """Run a simulated real-time target (RTHO UDP protocol) on HOST:PORT."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s sim-target %(levelname)s %(message)s",
    )
    try:
        spec = parse_drop_spec(drop)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--drop") from exc
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, port))
    bound_host, bound_port = sock.getsockname()[:2]
    target = SimTarget(kind, sock, spec, watchdog)
    target.warm_up()
    click.echo(f"RTHO sim target listening on {bound_host}:{bound_port}")
    sys.stdout.flush()
    try:
        target.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()


if __name__ == "__main__":
    main()
