"""A metrics endpoint on a non-loopback address is served only when allowed, with a warning
at start (tests bind loopback only: the remote case uses a TEST-NET address this machine
does not have, so the bind fails after the warning and nothing is served)."""

from __future__ import annotations

import logging

import pytest

from edge.errors import EdgeError


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.1", "plc-gateway.example"])
def test_non_loopback_hosts_get_a_warning(host: str) -> None:
    from edge.observers import remote_metrics_warning

    text = remote_metrics_warning(host)
    assert text is not None and host in text and "no authentication" in text and "reverse proxy" in text


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_hosts_get_none(host: str) -> None:
    from edge.observers import remote_metrics_warning

    assert remote_metrics_warning(host) is None


def test_serving_remote_metrics_warns_before_binding(caplog: pytest.LogCaptureFixture) -> None:
    from edge.observers import serve_metrics

    with caplog.at_level(logging.WARNING, logger="edge.observers"), pytest.raises(EdgeError, match="cannot serve"):
        serve_metrics("192.0.2.1", 0)  # TEST-NET-1: not an address of this machine
    assert "192.0.2.1" in caplog.text and "no authentication" in caplog.text


def test_loopback_metrics_do_not_warn(caplog: pytest.LogCaptureFixture) -> None:
    from edge.observers import serve_metrics

    with caplog.at_level(logging.WARNING, logger="edge.observers"):
        metrics, port = serve_metrics("127.0.0.1", 0)
    metrics.close()
    assert port > 0
    assert "authentication" not in caplog.text
