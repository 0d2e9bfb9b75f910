"""How often each monitored node of the face needs a new value: the fastest interval of the
monitored items on it, learnt from asyncua's own server callbacks.

A client's monitored item is notified each time the face writes its node, and asyncua
delivers the notifications at the item's interval (with a queue of one, only the newest):
a DCS faceplate at 1 s watching a controller that samples every 100 ms needs one write of
ten. asyncua tells a server about monitored items through ``CallbackType.
ItemSubscriptionCreated`` / ``Modified`` / ``Deleted`` (the request and its results:
node, subscription, item id, revised sampling interval); this module keeps, per node, the
fastest interval of the items alive on it. Items of a subscription that ended without an
item Delete (the subscription deleted whole, its session closed) are dropped at the next
sample (``refresh``: asyncua's subscription service no longer holds it); a node nobody monitors is not written at all
(edge.face.server), whatever this map holds. A node whose item is unknown here (none
learnt yet) has interval 0: written at every change. Intervals are counted on the run's
clock (the wall clock in a deployment; simulated time on a SimClock, so a simulated run
writes as a deployment at that period would).
"""

from __future__ import annotations

from typing import Any

from asyncua import Server, ua
from asyncua.common.callback import CallbackType

#: (subscription id, monitored item id) -> (node, revised sampling interval in seconds)
_Items = dict[tuple[int, int], tuple[ua.NodeId, float]]


class MonitoredIntervals:
    """Per node, the fastest sampling interval (seconds) of the monitored items on it."""

    def __init__(self) -> None:
        self._items: _Items = {}
        self._fastest: dict[ua.NodeId, float] = {}
        self._live: Any = None  # asyncua's subscription service (its ``subscriptions`` dict)
        self.version = 0  # changes whenever an interval may have changed
        self._subscriptions = 0  # how many subscriptions asyncua held at the last prune

    def attach(self, server: Server) -> None:
        """Listen to the server's monitored-item callbacks (before it starts)."""
        self._live = server.iserver.subscription_service
        server.subscribe_server_callback(CallbackType.ItemSubscriptionCreated, self._created)
        server.subscribe_server_callback(CallbackType.ItemSubscriptionModified, self._modified)
        server.subscribe_server_callback(CallbackType.ItemSubscriptionDeleted, self._deleted)

    def interval(self, nodeid: ua.NodeId) -> float:
        """Seconds between the writes a node needs (0: every change)."""
        return self._fastest.get(nodeid, 0.0)

    def _created(self, event: Any, dispatcher: Any) -> None:
        params: ua.CreateMonitoredItemsParameters = event.request_params
        for item, result in zip(params.ItemsToCreate, event.response_params or [], strict=False):
            if result.StatusCode.is_good() and item.ItemToMonitor.AttributeId == ua.AttributeIds.Value:
                key = (params.SubscriptionId, result.MonitoredItemId)
                self._items[key] = (item.ItemToMonitor.NodeId, max(0.0, result.RevisedSamplingInterval) / 1000.0)
        self._prune()
        self._recompute()

    def refresh(self) -> None:
        """Forget the items of subscriptions that ended (deleted whole, or with their
        session: asyncua sends no item Delete then). Cheap when nothing ended: the face
        calls it every sample."""
        if self._live is not None and len(self._live.subscriptions) != self._subscriptions:
            self._prune()
            self._recompute()

    def _prune(self) -> None:
        if self._live is None:
            return
        alive = self._live.subscriptions
        for key in [k for k in self._items if k[0] not in alive]:
            del self._items[key]
        self._subscriptions = len(alive)

    def _modified(self, event: Any, dispatcher: Any) -> None:
        params: ua.ModifyMonitoredItemsParameters = event.request_params
        for item, result in zip(params.ItemsToModify, event.response_params or [], strict=False):
            key = (params.SubscriptionId, item.MonitoredItemId)
            if key in self._items and result.StatusCode.is_good():
                self._items[key] = (self._items[key][0], max(0.0, result.RevisedSamplingInterval) / 1000.0)
        self._recompute()

    def _deleted(self, event: Any, dispatcher: Any) -> None:
        params: ua.DeleteMonitoredItemsParameters = event.request_params
        for mid in params.MonitoredItemIds:
            self._items.pop((params.SubscriptionId, mid), None)
        self._recompute()

    def _recompute(self) -> None:
        fastest: dict[ua.NodeId, float] = {}
        for nodeid, seconds in self._items.values():
            fastest[nodeid] = min(seconds, fastest.get(nodeid, seconds))
        self._fastest = fastest
        self.version += 1
