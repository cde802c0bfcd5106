"""The rig agent daemon: register, then pull one test, run it in real time, report; repeat.

One `Agent` drives one rig (simulated plant, numerical model or a hardware target over UDP):

1. register with the server (name, rig kind, capabilities incl. limits);
2. deliver whatever is still in the durable outbox (results of earlier tests, also from before a
   restart), before claiming anything new (`rig_agent.delivery`);
3. claim one test (backing off with jitter when there is no work or the server is unreachable;
   a claim whose answer was lost is repeated with its claim key and brings the same job);
4. prepare it: the record is in the job; the plant identification is the server's latest for the
   rig kind with the job's specimen (case id and definition fingerprint), or is measured on the
   rig (`rtho.rths.identification.identify`) and uploaded;
5. run it with `rtho.rths.loop.run_test` in the main thread (the stability gate runs inside);
   with `--realtime` a paced test's loop runs in `rig_agent.realtime.realtime_thread`
   (SCHED_FIFO, pinned, memory locked) on this thread only, and the agent refuses to start
   where that is not permitted (unless best-effort);
6. put the result in the outbox, upload it, delete it once the server acknowledged it. The
   upload of the outbox's last result also asks for the next test (`claim_next`); when its answer
   holds no job the agent claims normally at step 3.

The steps are the states of `rig_agent.state` and a literal table, `HANDLERS`, maps each state to
the method that does its work and returns the next state (and why); `Agent.run` only looks the
current state up and moves to the state its handler returns, through `AgentStateMachine.set`,
which refuses anything the transition table does not allow.

While a test runs, a heartbeat thread (`rig_agent.heartbeat`) extends the lease. It shares
nothing with the loop but the test's `StopRequest` (`rig_agent.stop`): a heartbeat reply "stop"
(immediate pause/stop on the server) or a lost lease requests a stop with its `StopReason`; the
loop then ramps the rig to rest (`Rig.safe_stop`), and the agent reports the test as interrupted
(POST /interrupted) instead of uploading it (not after a lost lease: the server has it back).

Signals: SIGTERM or a first SIGINT finish the current test, upload it and exit 0; a second SIGINT
stops the running test now, safely (`StopReason.OPERATOR` -> safe_stop), reports it interrupted
and exits 130 (`rig_agent.stop.Shutdown`).

A test that cannot run on this rig (the target does not answer, the link is lost mid-test, the
preparation fails) is reported interrupted, so the server re-queues it whole, and the agent backs
off before its next claim. Hardware kinds run paced by default, and compile the loop's per-step
controller on the simulated twin at start-up (`rig_agent.warmup`), so no JIT pause ever hits a
live rig.

Exit status: 0 normal (SIGTERM, --once/--max-tests, --exit-when-idle), 1 fatal (rig setup failed,
token refused), 130 after a second SIGINT.
"""

from __future__ import annotations

import hashlib
import logging
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any, Literal

import httpx
import numpy as np

from rig_agent.config import AgentConfig
from rig_agent.delivery import Backoff, OutboxDelivery
from rig_agent.heartbeat import HeartbeatThread
from rig_agent.logs import ContextFilter, format_params, progress_line
from rig_agent.outbox import Outbox
from rig_agent.preparation import IdentKey, Preparation
from rig_agent.progress import LiveTest, progress_payload
from rig_agent.realtime import RealtimeRefused, check, pacing_for
from rig_agent.state import AgentState, AgentStateMachine
from rig_agent.stop import Shutdown, ShutdownMode, StopReason, StopRequest
from rig_agent.warmup import warm_up_hardware_path, warm_up_simulated_path
from rtho.provenance import software
from rtho.rths.loop import RthsTestSpec, run_test
from rtho_client import ApiError, ClaimedTest, RthoClient

S = AgentState
EXIT_OK = 0
EXIT_FATAL = 1
EXIT_INTERRUPTED = 130  # conventional exit status after SIGINT

#: how long a claim may wait on the server for the next test (s; our choice: short enough that
#: SIGTERM while idle still exits within about a second)
CLAIM_WAIT_S = 1.0

#: what a handler returns: the next state and why (the reason is logged with the transition)
Step = tuple[AgentState, str]


@dataclass
class _Cycle:
    """One claimed test on its way through preparing -> running -> uploading | safing."""

    job: ClaimedTest
    request: RthsTestSpec | None = None
    result: Any = None  # the loop's RthsTestResult, once it completed
    heartbeat: HeartbeatThread | None = None
    live: LiveTest | None = None  # what the heartbeats report of the running test
    interrupt: str = ""  # the reason the interrupted report gives (safing)
    failed: bool = False  # the rig could not run it: back off before the next claim
    ended: bool = False  # heartbeat finished, result stored or reported


@dataclass(frozen=True)
class _Pause:
    """What the paused state waits for: `delay_s`, and when to check the idle timeout."""

    delay_s: float
    idle_check: Literal["before", "after"] | None = None
    restart_idle: bool = False  # the idle clock restarts after the wait


class Agent(OutboxDelivery, Preparation):
    """The pull–run–report daemon for one rig (see the module docstring)."""

    def __init__(
        self,
        config: AgentConfig,
        *,
        max_tests: int | None = None,
        exit_when_idle_s: float | None = None,
        idle_backoff: Backoff | None = None,
        error_backoff: Backoff | None = None,
        shutdown_upload_s: float = 15.0,
        log_context: ContextFilter | None = None,
        rig_factory: Callable[[AgentConfig], Any] | None = None,
        claim_wait_s: float = CLAIM_WAIT_S,
    ) -> None:
        self.config = config
        self.claim_wait_s = claim_wait_s
        self.max_tests = max_tests
        self.exit_when_idle_s = exit_when_idle_s
        self.idle_backoff = idle_backoff or Backoff(base_s=0.1, max_s=1.0)
        self.error_backoff = error_backoff or Backoff(base_s=0.5, max_s=10.0)
        self.shutdown_upload_s = shutdown_upload_s
        self.log = logging.getLogger("rig_agent.agent")
        self._ctx = log_context
        self._rig_factory = rig_factory
        self.machine = AgentStateMachine(logging.getLogger("rig_agent.state"))
        self.pacing = pacing_for(config.realtime)  # the paced loop's (real-time) environment
        self.outbox = Outbox(config.data_dir / "outbox")
        self.client = self._new_client()
        self.agent_id: int | None = None
        self._next_job: ClaimedTest | None = None  # claimed with the last upload, not started yet
        self._claim_key: str | None = None  # an unanswered claim's key (OutboxDelivery.claim_key)
        self.rig: Any = None
        self.tests_run = 0
        self.failures = 0  # tests that could not run here (rig fault, preparation error)
        self.identifications: dict[IdentKey, dict[str, Any]] = {}
        self.identification_ids: dict[IdentKey, int | None] = {}  # server ids, if stored
        # shared with the heartbeat thread and the signal handlers
        self.shutdown = Shutdown()  # the agent's exit request (finish the test, or abort it)
        self.stop = StopRequest()  # the running test's stop request (the loop's should_stop)
        self._sigint_count = 0
        # what the handlers pass each other
        self._cycle: _Cycle | None = None
        self._pause: _Pause | None = None
        self._exit_status: int | None = None  # set when the agent decided to leave
        self._leaving = False
        self._idle_since = time.monotonic()
        self._closed = False

    # -- setup ----------------------------------------------------------------------------------

    def _new_client(self) -> RthoClient:
        return RthoClient(self.config.server, token=self.config.token, timeout=15.0)

    def _set_test(self, test_id: int | str | None) -> None:
        if self._ctx is not None:
            self._ctx.test_id = test_id

    def install_signal_handlers(self) -> None:
        """SIGTERM / first SIGINT: graceful; second SIGINT: stop the test now (main thread only)."""
        signal.signal(signal.SIGTERM, self._on_sigterm)
        signal.signal(signal.SIGINT, self._on_sigint)

    def _on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        self.log.warning("SIGTERM: finishing the current test, uploading it, then exiting")
        self.shutdown.set()

    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        self._sigint_count += 1
        if self._sigint_count == 1:
            self.log.warning(
                "Ctrl-C: finishing the current test, uploading it, then exiting "
                "(press Ctrl-C again to stop the test now, safely)"
            )
            self.shutdown.set()
        else:
            self.log.warning("second Ctrl-C: stopping the test now (rig ramps to rest)")
            self.shutdown.set(ShutdownMode.ABORT)
            self.stop.request(StopReason.OPERATOR)

    def build_rig(self) -> Any:
        """The rig for this agent's kind: None for numerical, a plant, or the UDP adapter."""
        if self._rig_factory is not None:
            return self._rig_factory(self.config)
        kind = self.config.rig_kind
        if kind == "numerical":
            return None
        if self.config.hardware:
            from rig_agent.hardware import make_hardware_rig

            assert self.config.target is not None and self.config.limits is not None
            return make_hardware_rig(
                kind, self.config.target, self.config.limits, **self.config.udp
            )
        from rtho.rths.rigs import make_rig

        return make_rig(kind, limits=self.config.limits, **self.config.rig_config)

    def register(self) -> bool:
        """Register (retrying while the server is unreachable); False on shutdown or auth error."""
        caps = {**self.config.capabilities(), "software": software()}
        if self.rig is not None:
            caps["limits"] = {
                "stroke_m": self.rig.limits.stroke_m,
                "velocity_m_s": self.rig.limits.velocity_m_s,
                "force_n": self.rig.limits.force_n,
            }
            caps["command_names"] = list(self.rig.command_names)
            caps["measurement_names"] = list(self.rig.measurement_names)
        backoff = Backoff(base_s=0.5, max_s=10.0)
        while not self.shutdown.is_set():
            try:
                self.agent_id = self.client.register_agent(
                    self.config.name, self.config.rig_kind, caps
                )
                self.log.info(
                    "registered as agent %s (rig kind %s) with %s",
                    self.agent_id,
                    self.config.rig_kind,
                    self.config.server,
                )
                return True
            except ApiError as exc:
                if exc.status in (401, 403, 422):
                    self.log.error("registration refused: %s", exc)
                    return False
                delay = backoff.next()
                self.log.warning("registration failed (%s); retrying in %.1f s", exc, delay)
            except httpx.TransportError as exc:
                delay = backoff.next()
                self.log.warning(
                    "server %s unreachable (%s); retrying in %.1f s",
                    self.config.server,
                    type(exc).__name__,
                    delay,
                )
            self.shutdown.wait(delay)
        return False

    def _start(self) -> str | None:
        """Check the real-time settings, build and warm up the rig; why it failed, or None."""
        if self.config.realtime is not None:
            try:
                for problem in check(self.config.realtime):
                    self.log.warning("realtime best-effort, not applied: %s", problem)
            except RealtimeRefused as exc:
                self.log.error("%s", exc)
                return "realtime refused"
            self.log.info("paced tests run real-time: %s", self.config.realtime.to_dict())
        try:
            self.rig = self.build_rig()
        except Exception as exc:
            self.log.error("cannot set up rig %s: %s", self.config.rig_kind, exc)
            return "rig setup failed"
        if self.config.hardware and self._rig_factory is None:
            try:
                took = warm_up_hardware_path(self.config.rig_kind)
                self.log.info(
                    "real-time loop compiled for %s in %.1f s (off the rig)",
                    self.config.rig_kind,
                    took,
                )
            except Exception:
                self.log.exception("warm-up of the real-time loop failed")
        elif self._rig_factory is None:
            try:
                took = warm_up_simulated_path(self.config.rig_kind)
                self.log.info("test kernels ready for %s in %.1f s", self.config.rig_kind, took)
            except Exception:
                self.log.exception("warm-up of the test kernels failed")
        if self.rig is not None:
            lim = self.rig.limits
            self.log.info(
                "rig %s ready: limits stroke %.4g m, velocity %.4g m/s, force %.4g N",
                self.config.rig_kind,
                lim.stroke_m,
                lim.velocity_m_s,
                lim.force_n,
            )
        return None

    # -- one test -------------------------------------------------------------------------------

    def _heartbeat_interval(self, job: ClaimedTest) -> float:
        if self.config.heartbeat_s:
            return float(self.config.heartbeat_s)
        return float(min(10.0, max(0.2, job.lease_seconds / 3.0)))

    def _safe_stop_rig(self) -> None:
        if self.rig is not None:
            try:
                self.rig.safe_stop(np.zeros(len(self.rig.command_names)))
            except Exception:
                self.log.exception("safe_stop raised")

    def _interrupt(self, job: ClaimedTest, reason: str) -> None:
        """The rig to rest, then report the test interrupted (durably; not after a lost lease)."""
        self._safe_stop_rig()
        stopped_for = self.stop.reason
        if stopped_for is not None and not stopped_for.reported:
            self.log.warning(
                "test %s not reported: its lease is gone (the server re-queued it)", job.test_id
            )
            return
        self.outbox.put_interrupted(job.test_id, job.lease_token, reason)
        self.flush_outbox()

    def _stop_text(self, loop_reason: str | None = None) -> str:
        """Why the test stopped, as the interrupted report says it."""
        reason = self.stop.reason
        why = "interrupted" if reason is None else reason.describe(self.config.name)
        return f"{why}: {loop_reason}" if loop_reason and loop_reason not in why else why

    def _store_result(self, job: ClaimedTest, result: Any, request: Any) -> None:
        """Write the result to the outbox (durable), then try to deliver it."""
        npz = result.channels.to_npz_bytes(compact=True)  # byte-shuffled: smaller to send and keep
        meta = dict(result.to_meta())
        meta["lease_token"] = job.lease_token
        meta["channels_sha256"] = hashlib.sha256(npz).hexdigest()
        rig_events = list(getattr(self.rig, "safety_events", None) or [])
        if rig_events:  # the hardware adapter's own events (limit clamps, lost packets)
            meta["safety_events"] = [*(meta.get("safety_events") or []), *rig_events]
        stats = getattr(self.rig, "stats", None)
        if isinstance(stats, dict):
            meta["timing"] = {**(meta.get("timing") or {}), "link": dict(stats)}
        meta["agent"] = self.provenance(job, request)
        self.outbox.put_result(job.test_id, job.lease_token, meta, npz)
        self.flush_outbox()

    # -- the state handlers (HANDLERS below maps each state to one) ------------------------------

    def _done(self) -> bool:
        return self.max_tests is not None and self.tests_run >= self.max_tests

    def _idle_expired(self) -> bool:
        return (
            self.exit_when_idle_s is not None
            and not self.outbox.pending()
            and time.monotonic() - self._idle_since >= self.exit_when_idle_s
        )

    def _on_idle(self) -> Step:
        """Between tests: back off after a failed one, then leave, deliver or claim."""
        cycle, self._cycle = self._cycle, None
        if cycle is not None:  # a test just ended
            if cycle.failed and not self.shutdown.is_set():
                delay = self.error_backoff.next()
                self.log.warning("the rig could not run the test; next claim in %.1f s", delay)
                self.shutdown.wait(delay)
            self._idle_since = time.monotonic()
        if self._exit_status is not None or self.shutdown.is_set():
            return self._leave()
        if self.outbox.pending():
            return S.UPLOADING, f"{len(self.outbox.pending())} in the outbox"
        if self._done():
            self.log.info("ran %d test(s): done", self.tests_run)
            return self._leave()
        return S.CLAIMING, ""

    def _leave(self) -> Step:
        """Leaving: give back a job claimed with the last upload but not started (so it is
        re-queued now, not at its lease expiry), then deliver what is left, then stop."""
        if self._exit_status is None:
            self._exit_status = EXIT_OK
        if self._next_job is not None:
            unstarted, self._next_job = self._next_job, None
            self.outbox.put_interrupted(
                unstarted.test_id, unstarted.lease_token, "agent stopping: test not started"
            )
        self._leaving = True
        if self.outbox.pending():
            return S.UPLOADING, "before exit"
        return self._stopping()

    def _stopping(self) -> Step:
        if self.shutdown.aborted:
            self._exit_status = EXIT_INTERRUPTED
        return S.STOPPING, "shutdown" if self.shutdown.is_set() else "finished"

    def _on_claiming(self) -> Step:
        """Ask for one test (unless the last upload brought one); pause when there is none."""
        job, self._next_job = self._next_job, None  # set if it came with the last upload
        waited = 0.0
        try:
            assert self.agent_id is not None
            if job is None:
                asked = time.monotonic()
                job = self.client.claim(
                    self.agent_id, wait_s=self.claim_wait_s, claim_key=self.claim_key()
                )
                self._claim_key = None  # answered
                waited = time.monotonic() - asked
        except (httpx.TransportError, ApiError) as exc:
            if isinstance(exc, ApiError) and exc.status in (401, 403):
                self.log.error("claim refused: %s", exc)
                self._exit_status = EXIT_FATAL
                return S.IDLE, ""
            delay = self.error_backoff.next()
            self._pause = _Pause(delay, idle_check="after")
            return S.PAUSED, f"claim failed ({type(exc).__name__}); retry in {delay:.1f} s"
        self.error_backoff.reset()
        if job is None:
            if self.idle_backoff.attempts == 0:
                self.log.info("no test for rig kind %s: waiting", self.config.rig_kind)
            delay = self.idle_backoff.next()
            if self.claim_wait_s > 0 and waited >= 0.8 * self.claim_wait_s:
                delay = 0.0  # the server already waited for work (long poll)
            self._pause = _Pause(delay, idle_check="before")
            return S.PAUSED, "no test available"
        self.idle_backoff.reset()
        self._cycle = _Cycle(job)
        return S.PREPARING, f"test {job.test_id}"

    def _on_paused(self) -> Step:
        """Back off (waking early on shutdown); leave when the idle timeout has passed."""
        pause, self._pause = self._pause or _Pause(0.0), None
        if pause.idle_check == "before" and self._idle_expired():
            self.log.info(
                "no test for %.0f s: exiting (--exit-when-idle)", self.exit_when_idle_s or 0.0
            )
            self._exit_status = EXIT_OK
            return S.IDLE, "idle timeout"
        self.shutdown.wait(pause.delay_s)
        if pause.restart_idle:
            self._idle_since = time.monotonic()
        if pause.idle_check == "after" and self._idle_expired():
            self._exit_status = EXIT_OK
        return S.IDLE, ""

    def _on_preparing(self) -> Step:
        """Start the heartbeat, check the job fits this rig, fetch or measure the
        identification and build the loop's request."""
        assert self._cycle is not None
        cycle = self._cycle
        job = cycle.job
        self._set_test(job.test_id)
        self.stop.clear()
        if self.shutdown.aborted:
            self.stop.request(StopReason.OPERATOR)
        n_record = len(job.record.acceleration) or (job.record.n_samples or 0)
        live = cycle.live = LiveTest(job.test_id, n_record * float(job.record.dt), job.rate_hz)
        cycle.heartbeat = HeartbeatThread(
            self._new_client,
            job.test_id,
            job.lease_token,
            self._heartbeat_interval(job),
            self.stop,
            logging.getLogger("rig_agent.heartbeat"),
            lambda: progress_payload(live, self.machine.state.value),
        )
        cycle.heartbeat.start()
        self.log.info(
            "claimed test %s of study %s: %s, record %s ×%g, %d Hz, attempt %s",
            job.test_id,
            job.study_id,
            format_params(job.params),
            job.record.name,
            job.scale,
            job.rate_hz,
            job.attempt,
        )
        if job.rig_kind != self.config.rig_kind:
            cycle.interrupt = (
                f"agent {self.config.name} drives {self.config.rig_kind}, "
                f"the test needs {job.rig_kind}"
            )
            return S.SAFING, "rig kind mismatch"
        try:
            cycle.request = self._request(job, self._identification(job))
        except Exception as exc:
            self.log.exception("preparing test %s failed", job.test_id)
            self.failures += 1
            cycle.failed = True
            cycle.interrupt = f"preparation failed on {self.config.name}: {exc}"
            return S.SAFING, "preparation failed"
        if self.stop.is_set():
            cycle.interrupt = self._stop_text()
            return S.SAFING, cycle.interrupt
        return S.RUNNING, f"test {job.test_id}"

    def _on_running(self) -> Step:
        """The fixed-step loop, in this thread; a completed test goes to uploading."""
        cycle = self._cycle
        assert cycle is not None and cycle.request is not None
        job = cycle.job
        started = time.monotonic()
        try:
            result = run_test(
                cycle.request,
                rig=self.rig,
                should_stop=self.stop.is_set,
                pacing=self.pacing,
                progress=cycle.live.on_progress if cycle.live else None,
                watch=cycle.live.watch if cycle.live else None,
            )
        except Exception as exc:
            self.log.error(
                "test %s failed in the loop: %s: %s", job.test_id, type(exc).__name__, exc
            )
            for ev in getattr(self.rig, "safety_events", None) or []:
                self.log.warning("rig safety event: %s", ev)
            self.failures += 1
            cycle.failed = True
            cycle.interrupt = f"rig fault on {self.config.name}: {type(exc).__name__}: {exc}"
            return S.SAFING, "loop error"
        wall = time.monotonic() - started
        self.tests_run += 1
        self.log.info(progress_line(job, result, wall))
        if result.status == "interrupted" or self.stop.is_set():
            cycle.interrupt = self._stop_text(getattr(result, "reason", None))
            return S.SAFING, self._stop_text()
        cycle.result = result
        return S.UPLOADING, f"result of test {job.test_id}"

    def _on_safing(self) -> Step:
        """The rig to rest and the test reported interrupted, so the server re-queues it."""
        assert self._cycle is not None
        try:
            self._interrupt(self._cycle.job, self._cycle.interrupt)
        finally:
            self._end_test()
        return S.IDLE, ""

    def _on_uploading(self) -> Step:
        """Deliver: a finished test's result, the outbox between tests, or what is left before
        exit (with backoff, up to `shutdown_upload_s`)."""
        if self._leaving:
            if not self._upload_phase(time.monotonic() + self.shutdown_upload_s):
                self.log.warning(
                    "%d result(s) left in the outbox %s; they are delivered on the next start",
                    len(self.outbox.pending()),
                    self.outbox.root,
                )
            return self._stopping()
        cycle = self._cycle
        if cycle is not None and cycle.result is not None and not cycle.ended:
            try:
                self._store_result(cycle.job, cycle.result, cycle.request)
            finally:
                self._end_test()
            return S.IDLE, ""
        if not self.flush_outbox():
            self._pause = _Pause(self.error_backoff.next(), restart_idle=True)
            return S.PAUSED, "server unreachable, results kept in the outbox"
        return S.IDLE, ""

    def _on_stopping(self) -> Step:
        """Close the rig and the client."""
        self._close()
        return S.STOPPED, ""

    def _end_test(self) -> None:
        """The test is over: stop its heartbeat, drop it from the log context."""
        cycle = self._cycle
        if cycle is not None and not cycle.ended:
            cycle.ended = True
            if cycle.heartbeat is not None:
                cycle.heartbeat.finish()
        self._set_test(None)

    # -- the daemon loop ------------------------------------------------------------------------

    def run(self) -> int:
        """Run until shutdown / max tests / idle timeout; returns the process exit status."""
        m = self.machine
        self._exit_status = None
        self._leaving = False
        try:
            failed = self._start()
            if failed is not None:
                self._exit_status = EXIT_FATAL
                m.set(S.STOPPING, failed)
            elif not self.register():
                self._exit_status = EXIT_OK if self.shutdown.is_set() else EXIT_FATAL
                m.set(S.STOPPING, "not registered")
            self._idle_since = time.monotonic()
            while not m.terminal:
                state, why = HANDLERS[m.state](self)
                m.set(state, why)
            return EXIT_OK if self._exit_status is None else self._exit_status
        finally:
            self._end_test()
            if not m.terminal:
                if m.state is not S.STOPPING and m.can(S.STOPPING):
                    m.set(S.STOPPING, "error")
                self._close()
                if m.can(S.STOPPED):
                    m.set(S.STOPPED)

    def _close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.rig is not None:
            try:
                self.rig.close()
            except Exception:
                self.log.exception("closing the rig failed")
        self.client.close()


#: The literal state -> handler table that drives the agent: each handler does the work of its
#: state and returns the next one (the machine checks it against `rig_agent.state.TRANSITIONS`).
#: `stopped` is terminal and has none.
HANDLERS: dict[AgentState, Callable[[Agent], Step]] = {
    S.IDLE: Agent._on_idle,
    S.CLAIMING: Agent._on_claiming,
    S.PREPARING: Agent._on_preparing,
    S.RUNNING: Agent._on_running,
    S.SAFING: Agent._on_safing,
    S.UPLOADING: Agent._on_uploading,
    S.PAUSED: Agent._on_paused,
    S.STOPPING: Agent._on_stopping,
}
