"""Secret query values never reach uvicorn's access log (`server.access_log`)."""

from __future__ import annotations

import logging

from server.access_log import ACCESS_LOGGER, RedactSecrets, install, redact


def test_secret_query_values_are_redacted() -> None:
    assert redact("/api/events?study_id=1&token=rtho_abc&after_id=2") == (
        "/api/events?study_id=1&token=***&after_id=2"
    )
    assert redact("/x?TICKET=t1;lease_token=l2") == "/x?TICKET=***;lease_token=***"
    assert redact("/api/me?tokens=ok&mytoken=ok") == "/api/me?tokens=ok&mytoken=ok"


def test_the_filter_rewrites_uvicorns_access_record() -> None:
    install()
    install()  # once per process, however often an app is made
    logger = logging.getLogger(ACCESS_LOGGER)
    assert sum(isinstance(f, RedactSecrets) for f in logger.filters) == 1
    record = logging.LogRecord(
        ACCESS_LOGGER,
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/api/me?token=rtho_secret", "1.1", 401),
        None,
    )
    assert logger.filters[0].filter(record)
    assert "rtho_secret" not in record.getMessage()
    assert "/api/me?token=***" in record.getMessage()
