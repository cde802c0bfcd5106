"""Delivering the durable outbox: results and interrupted reports, oldest first, with retries.

`OutboxDelivery` is the part of `rig_agent.agent.Agent` that talks to the server about finished
tests. The upload of the outbox's last result also asks for the next test (`claim_next`), so one
round trip delivers a result and claims the next job; it never asks while another result is
still undelivered, nor when the agent is shutting down or done. Every claim carries a claim key
(`claim_key`) that is repeated until a claim is answered, so an answer lost on the wire brings
the same job on the retry instead of leaving it held until its lease runs out. A transient answer (server
unreachable, 5xx, 408/425/429, a 401/403 up to MAX_AUTH_RETRIES times) keeps the entry for later;
any other refusal moves it to outbox/rejected/ (a validity verdict's 422 is logged with its checks).
"""

from __future__ import annotations

import logging
import random
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import httpx

from rig_agent.outbox import Outbox, OutboxEntry
from rig_agent.stop import Shutdown
from rtho_client import ApiError, ClaimedTest, RthoClient, new_claim_key

#: HTTP answers after which a delivery is retried later (server busy, auth being fixed, ...);
#: any other 4xx is final (stale lease, test gone) and the entry goes to outbox/rejected/.
RETRY_STATUSES = frozenset({401, 403, 408, 425, 429})
#: A 401/403 is retried (a token being fixed), but only this many times: after that the entry
#: goes to outbox/rejected/ so the agent goes back to claiming work instead of waiting forever.
MAX_AUTH_RETRIES = 10


def invalid_checks(exc: ApiError) -> list[str]:
    """The failed checks' messages of a 422 from the server's validity verdict ([] otherwise)."""
    if exc.status != 422 or not isinstance(exc.detail, list):
        return []
    return [
        str(d.get("msg"))
        for d in exc.detail
        if isinstance(d, dict) and d.get("type") == "invalid_test"
    ]


@dataclass
class Backoff:
    """Exponential backoff with jitter ("equal jitter": half fixed, half random), in seconds."""

    base_s: float = 0.5
    max_s: float = 10.0
    attempts: int = 0
    rng: random.Random | None = None

    def next(self) -> float:
        """The next delay; grows ×2 per call up to `max_s`."""
        rng = self.rng or random
        cap = min(self.max_s, self.base_s * (2.0**self.attempts))
        self.attempts += 1
        return cap / 2.0 + rng.uniform(0.0, cap / 2.0)

    def reset(self) -> None:
        """Back to the shortest delay (after a success)."""
        self.attempts = 0


class OutboxDelivery(ABC):
    """Outbox delivery for the agent (a mixin: the agent sets the attributes below)."""

    client: RthoClient
    outbox: Outbox
    log: logging.Logger
    agent_id: int | None
    shutdown: Shutdown
    _next_job: ClaimedTest | None  # claimed with the last upload, not started yet
    _claim_key: str | None  # the key of a claim not answered yet (repeated until it is)

    def claim_key(self) -> str:
        """The key of the next claim: the unanswered claim's again, or a fresh one."""
        if self._claim_key is None:
            self._claim_key = new_claim_key()
        return self._claim_key

    @abstractmethod
    def _done(self) -> bool:
        """Whether the agent has run all the tests it was asked to (no next job then)."""

    def _may_claim_with_upload(self) -> bool:
        """Whether an upload may also claim the next job (the agent would claim right after)."""
        return (
            self.agent_id is not None
            and self._next_job is None
            and not self.shutdown.is_set()
            and not self._done()
        )

    def _deliver(self, entry: OutboxEntry, last: bool = False) -> None:
        """Deliver one outbox entry; the `last` pending result also claims the next job."""
        if entry.kind == "result":
            test_id, meta, npz = int(entry.test_id), entry.meta(), entry.channels_bytes()
            if last and self._may_claim_with_upload():
                assert self.agent_id is not None
                answer, self._next_job = self.client.upload_and_claim(
                    test_id, meta, npz, self.agent_id, self.claim_key()
                )
                self._claim_key = None  # answered
                if answer.get("claim_error"):
                    self.log.warning("next test not claimed: %s", answer["claim_error"])
            else:
                answer = self.client.upload_result(test_id, meta, npz)
            dup = " (already there: duplicate)" if answer.get("duplicate") else ""
            nxt = f"; next test {self._next_job.test_id}" if self._next_job is not None else ""
            self.log.info("result of test %s delivered%s%s", entry.test_id, dup, nxt)
        else:
            self.client.report_interrupted(int(entry.test_id), entry.lease_token, entry.reason)
            self.log.info("test %s reported interrupted (%s)", entry.test_id, entry.reason)

    def flush_outbox(self) -> bool:
        """Deliver every pending entry, oldest first; True when the outbox is empty."""
        entries = self.outbox.pending()
        for entry in entries:
            try:
                self._deliver(entry, last=entry is entries[-1])
            except httpx.TransportError as exc:
                self.outbox.record_attempt(entry, f"{type(exc).__name__}: {exc}")
                self.log.warning(
                    "server unreachable; %d result(s) kept in the outbox (%s)",
                    len(self.outbox.pending()),
                    type(exc).__name__,
                )
                return False
            except ApiError as exc:
                auth_exhausted = exc.status in (401, 403) and entry.attempts >= MAX_AUTH_RETRIES
                if (exc.status >= 500 or exc.status in RETRY_STATUSES) and not auth_exhausted:
                    self.outbox.record_attempt(entry, str(exc))
                    self.log.warning("delivery of test %s deferred: %s", entry.test_id, exc)
                    return False
                if entry.kind == "interrupted":
                    # the lease is already gone: the server re-queued the test on its own
                    self.log.info(
                        "interrupted report for test %s not needed (%s)", entry.test_id, exc
                    )
                    self.outbox.acknowledge(entry)
                    continue
                dest = self.outbox.reject(entry, str(exc))
                checks = invalid_checks(exc)
                if checks:  # the validity verdict: the server kept it and re-queued the test
                    self.log.error(
                        "the server judged test %s not valid and re-queued it: %s; kept in %s",
                        entry.test_id,
                        "; ".join(checks),
                        dest,
                    )
                    continue
                self.log.error(
                    "server refused the result of test %s (%s); kept in %s",
                    entry.test_id,
                    exc,
                    dest,
                )
                continue
            self.outbox.acknowledge(entry)
        return True

    def _upload_phase(self, deadline: float) -> bool:
        """Before exit: flush with backoff until empty or `deadline` (monotonic s).

        Waits for an abort only (the agent is already leaving), so a second Ctrl-C cuts the
        wait short.
        """
        backoff = Backoff(base_s=0.5, max_s=5.0)
        while True:
            if self.flush_outbox():
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0.0 or self.shutdown.aborted:
                return False
            self.shutdown.wait_abort(min(backoff.next(), remaining))
