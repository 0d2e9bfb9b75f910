"""Snapshots built by hand for the observer tests (the trend, metrics, progress bar).

Two loops as in the Wood-Berry configs: ``top`` (PV y1, SP r1, OUT u1) and ``bottom``
(PV y2, SP r2, OUT u2), one disturbance ``d``, one driver ``plant``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from drivers.base import DriverHealth, Quality
from edge.snapshot import Alarm, Health, LoopSnapshot, NetworkSnapshot, Snapshot, TagState

G = Quality.GOOD


def make_snapshot(
    k: int,
    *,
    period: float = 60.0,
    sp: Sequence[float] = (1.0, 0.0),
    pv: Sequence[float] = (0.5, -0.25),
    out: Sequence[float] = (0.1, -0.2),
    pv_quality: Sequence[Quality] = (G, G),
    sp_quality: Sequence[Quality] = (G, G),
    mode: Sequence[str] = ("AUTO", "AUTO"),
    failsafe_reason: Sequence[str] = ("", ""),
    status: Sequence[str] = ("", ""),
    d: float = 0.1,
    d_quality: Quality = G,
    network: str = "LEARNING",
    drivers: Mapping[str, DriverHealth] | None = None,
    alarms: Sequence[Alarm] = (),
    lateness: float = 0.001,
    cycle_time: float = 0.0002,
    overruns: int = 0,
    guard_active: bool = False,
    guard_ratio: Sequence[float] = (),
    guard_level: Sequence[float] = (),
    recommission_phase: str = "",
    recommission_adoptions: int = 0,
    recommission_last: str = "",
) -> Snapshot:
    t = k * period
    tags = {
        "y1": TagState(pv[0], pv_quality[0], status[0], t),
        "y2": TagState(pv[1], pv_quality[1], status[1], t),
        "r1": TagState(sp[0], sp_quality[0], "", t),
        "r2": TagState(sp[1], sp_quality[1], "", t),
        "d": TagState(d, d_quality, "", t),
    }
    loops = tuple(
        LoopSnapshot(
            name=name,
            mode=mode[i],
            failsafe_reason=failsafe_reason[i],
            requested_mode="AUTO",
            sp=sp[i],
            pv=pv[i],
            out=out[i],
            up=0.5 * out[i],
            ui=0.25 * out[i],
            ud=0.0,
            un=0.25 * out[i],
            pv_tag=f"y{i + 1}",
            sp_tag=f"r{i + 1}",
            out_tag=f"u{i + 1}",
            pv_quality=pv_quality[i],
            sp_quality=sp_quality[i],
            out_limits=(-1.0, 1.0),
            kc=0.2,
            ti=266.0,
            td=0.0,
            write_failures=0,
        )
        for i, name in enumerate(("top", "bottom"))
    )
    net = NetworkSnapshot(
        state=network,
        reason="",
        share=(0.25 * out[0], 0.25 * out[1]),
        updates=k,
        rollbacks=0,
        last_checkpoint=None,
        guard_active=guard_active,
        guard_ratio=tuple(guard_ratio),
        guard_level=tuple(guard_level),
        recommission_phase=recommission_phase,
        recommission_adoptions=recommission_adoptions,
        recommission_last=recommission_last,
    )
    health = Health(
        sample=k,
        cycle_time=cycle_time,
        lateness=lateness,
        overruns=overruns,
        skipped=0,
        drivers=drivers if drivers is not None else {"plant": DriverHealth("connected", None, {"connects": 1})},
        alarms=tuple(alarms),
    )
    return Snapshot(k=k, t=t, period=period, tags=tags, loops=loops, disturbances=("d",), network=net, health=health)
