"""The wait loop every ``edge sim serve`` protocol shares: until a signal, until the
configured duration has been served (then, in lockstep, ``linger`` seconds after the last
sample; in real time, once the client has been quiet for ``linger`` seconds), or until
nothing arrived for ``idle_exit`` seconds — never unbounded.

Why lockstep counts the linger from the end of the scenario and not from the last
request: a lockstep plant that has served its scenario never advances again, so a second
controller that connects then would read a frozen plant; its requests used to keep the
server alive (quiet never came), and that controller ran on until its watchdog failed it
safe 7 samples in and then printed an ISE over a plant that never moved. The controller
that ran the scenario writes its last outputs and its safe outputs within milliseconds of
the last sample, so the default 2 s answers those and then the server exits: a later
controller finds no server (connection refused, or lost within the linger) at once."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def stop_on_signals() -> Iterator[asyncio.Event]:
    """An event set by SIGINT or SIGTERM while the block runs (a server then closes cleanly)."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        yield stop
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


async def wait_until_done(
    stop: asyncio.Event,
    last_activity: Callable[[], float],
    finished: Callable[[], bool],
    linger: float,
    idle_exit: float,
    what: str = "request",
    *,
    lockstep: bool = False,
) -> str:
    """Returns why serving ended. ``last_activity``: monotonic time of the client's last
    request or frame. ``lockstep``: the linger runs from the end of the scenario, whatever
    the clients do (see the module docstring)."""
    finished_at: float | None = None
    while True:  # bounded: every pass waits at most 0.2 s, and the linger and idle limits end it
        try:
            await asyncio.wait_for(stop.wait(), timeout=0.2)
            return "signal"
        except TimeoutError:
            pass
        now = time.monotonic()
        quiet = now - last_activity()
        if finished():
            if finished_at is None:
                finished_at = now
                if lockstep:
                    print(f"scenario served; the plant advances no more: exit in {linger:g} s", flush=True)
            if (now - finished_at if lockstep else quiet) >= linger:
                return "duration served"
        if quiet >= idle_exit:
            return f"no {what} for {idle_exit:g} s"
