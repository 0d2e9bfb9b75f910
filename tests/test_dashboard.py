"""The Grafana dashboard (config/grafana/edge-controller.json) queries only metrics that
edge/metrics.py exports: the names are parsed out of its PromQL and checked against the
names a real ``Metrics`` registry exposes after a sample (not against a list kept by hand)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from snapshots import make_snapshot

from drivers.base import DriverHealth
from edge.metrics import Metrics

ROOT = Path(__file__).resolve().parents[1]
DASHBOARD = ROOT / "config" / "grafana" / "edge-controller.json"

#: PromQL words that are not metric names (aggregations, keywords, operators)
_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and", "or", "unless", "offset"}
_IDENT = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")


def exposed_names() -> set[str]:
    """Every sample name the registry exposes, from its families' names and types (a
    counter family ``edge_samples`` is scraped as ``edge_samples_total``; a histogram as
    ``_bucket``, ``_sum``, ``_count``), after one Snapshot so every family is there."""
    metrics = Metrics()
    health = DriverHealth("connected", "", {"connects": 1, "timeouts": 0, "reconnect_waits": 2})
    metrics.on_snapshot(make_snapshot(0, drivers={"plant": health}, guard_level=(0.5, 0.2), guard_ratio=(1.0, 1.0)))
    names: set[str] = set()
    for family in metrics.registry.collect():
        names |= {s.name for s in family.samples}
        if family.type == "counter":
            names.add(family.name + "_total")
        elif family.type == "histogram":
            names |= {family.name + suffix for suffix in ("_bucket", "_sum", "_count")}
        else:
            names.add(family.name)
    return names


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression selects: what is left of its identifiers once
    strings, label matchers, grouping labels, ranges, dashboard variables, function calls,
    keywords and numbers are taken out."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # string literals
    text = re.sub(r"\{[^}]*\}", " ", text)  # label matchers
    text = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", text)  # grouping labels
    text = re.sub(r"\[[^\]]*\]", " ", text)  # range and subquery selectors
    text = re.sub(r"\$\{?\w+\}?", " ", text)  # $var, ${var}, $__rate_interval
    names = set()
    for match in _IDENT.finditer(text):
        word, rest = match.group(), text[match.end() :].lstrip()
        if rest.startswith("(") or word in _KEYWORDS or re.fullmatch(r"[eE]\d*|Inf|NaN", word):
            continue  # a function or aggregation, a keyword, part of a number
        if match.start() > 0 and (text[match.start() - 1].isdigit() or text[match.start() - 1] == "."):
            continue  # the exponent or unit of a number
        names.add(word)
    return names


def _panels(panels: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for panel in panels:
        yield panel
        yield from _panels(panel.get("panels", []))


def dashboard() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(DASHBOARD.read_text(encoding="utf-8"))
    return data


def expressions() -> list[tuple[str, str]]:
    """(where, PromQL) for every panel target and every query variable."""
    data = dashboard()
    found = [(p["title"], t["expr"]) for p in _panels(data["panels"]) for t in p.get("targets", [])]
    for var in data["templating"]["list"]:
        if var["type"] == "query":
            query = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
            match = re.fullmatch(r"label_values\((.+),\s*(\w+)\)", query)
            assert match, f"variable {var['name']}: {query}"
            found.append((f"variable {var['name']}", match.group(1)))
    return found


def test_the_parser_finds_the_names_and_only_them() -> None:
    expr = (
        'histogram_quantile(0.99, sum by (le, instance) (rate(edge_cycle_time_seconds_bucket{instance=~"$i", '
        'loop="a b"}[$__rate_interval]))) / 1e3 + 2 * count(edge_driver_connected == 0) or vector(0)'
    )
    assert metric_names(expr) == {"edge_cycle_time_seconds_bucket", "edge_driver_connected"}
    assert metric_names('edge_loop_pv{instance=~"$instance"}') == {"edge_loop_pv"}
    assert metric_names('edge_loop_pv{loop="top"} > bool 0.5 unless on (loop) edge_x offset 5m') == {
        "edge_loop_pv",
        "edge_x",
    }


def test_every_metric_the_dashboard_queries_is_exported() -> None:
    exported = exposed_names()
    assert {"edge_samples_total", "edge_loop_pv", "edge_sample_lateness_seconds_bucket"} <= exported
    queried: dict[str, list[str]] = {}
    for where, expr in expressions():
        names = metric_names(expr)
        assert names, f"{where}: no metric found in {expr!r}"
        for name in names:
            queried.setdefault(name, []).append(where)
    missing = {name: where for name, where in queried.items() if name not in exported}
    assert not missing, f"queried but not exported by edge/metrics.py: {missing}"
    # what an operator reads first is on it: PV, SP, OUT, mode, share, guard, alarms, drivers, lateness
    for name in ("edge_loop_pv", "edge_loop_setpoint", "edge_loop_output", "edge_loop_state",
                 "edge_loop_network_share", "edge_network_guard_level", "edge_alarms_active",
                 "edge_driver_connected", "edge_sample_lateness_seconds_bucket", "edge_overruns"):  # fmt: skip
        assert name in queried, name


def test_the_dashboard_is_importable_as_it_ships() -> None:
    """One datasource variable that every panel uses, a loop variable from label values, the
    variables the queries name all defined, unique panel ids, a fixed uid."""
    data = dashboard()
    variables = {v["name"]: v for v in data["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource" and variables["datasource"]["query"] == "prometheus"
    assert variables["loop"]["query"]["query"].startswith("label_values(edge_loop_pv")
    ids = [p["id"] for p in _panels(data["panels"])]
    assert len(ids) == len(set(ids)) and data["uid"] == "edge-controller"
    for panel in _panels(data["panels"]):
        if panel["type"] != "row":
            assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}, panel["title"]
            assert all(t["datasource"] == panel["datasource"] for t in panel["targets"]), panel["title"]
    used = {m for _, expr in expressions() for m in re.findall(r"\$\{?(\w+)", expr)} - {"__rate_interval", "__range"}
    assert used <= set(variables), used - set(variables)


PROMTOOL = shutil.which("promtool")


@pytest.mark.skipif(PROMTOOL is None, reason="promtool is not installed (Debian: apt-get install prometheus)")
def test_prometheus_parses_every_expression(tmp_path: Path) -> None:
    """Prometheus's own parser (promtool check rules) accepts every query, the dashboard's
    variables replaced by what Grafana puts there."""
    assert PROMTOOL is not None
    values = {"$__rate_interval": "1m", "$__range": "1h", "$instance": ".*", "$loop": ".*"}
    rules = []
    for i, (_, expr) in enumerate(expressions()):
        for var, value in values.items():
            expr = expr.replace(var, value)
        rules.append({"record": f"edge:dashboard:{i}", "expr": expr})
    path = tmp_path / "rules.yml"
    path.write_text(json.dumps({"groups": [{"name": "dashboard", "rules": rules}]}), encoding="utf-8")
    proc = subprocess.run([PROMTOOL, "check", "rules", str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
