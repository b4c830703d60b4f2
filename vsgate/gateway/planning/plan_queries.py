"""The gateway's plan queryable: a plan query's body goes to a planner process as it came.

:class:`PlanHandlers` is the half of :class:`vsgate.gateway.service.Gateway` that answers plan queries;
the Gateway's constructor sets what it uses (``profile``, ``options``, ``plans``, ``_planner``,
``_pools``). The query's payload (bytes) is decoded and checked in the planner process
(:func:`vsgate.gateway.planning.plan_wire.parse_plan_payload`: the gateway's own functions, so the same errors with
the same messages), not first in the gateway, where the JSON work would hold the servo process's GIL; the
gateway decodes it again only if the plan is executed (:attr:`PlanRecord.request`).

When a planner worker is idle and no plan waits in the lane, the Zenoh callback itself hands the payload
to that worker (:meth:`PlanHandlers._dispatch_plan`: one small pipe write, no parsing) and queues only the
collecting of the result: the lane thread's wake-up then overlaps the planning instead of preceding it.
Otherwise the lane thread sends the payload when a worker becomes free, as before.
"""
from __future__ import annotations

from typing import Any

import zenoh

from vsgate.gateway.planning.plan_wire import PlanResult, checked_request, parse_plan_payload
from vsgate.gateway.planning.planner_pool import DISPATCH_MAX_BYTES, Dispatched
from vsgate.gateway.store import new_id


class PlanRecord:
    """A plan kept for execute: ``plan_id``, the request (a dict, ``profile`` set) and the planner's result.

    A plan query's request is given as its payload bytes (``payload``, ``encoding``), which the planner
    process parsed and checked; :attr:`request` decodes them on first use, so a plan that is never executed
    is never decoded in the gateway."""

    def __init__(self, plan_id: str, request: dict | None, result: PlanResult, *, payload: bytes | None = None,
                 encoding: str | None = None, profile: str | None = None):
        self.plan_id = plan_id
        self.result = result
        self._request = request
        self._source = (payload, encoding, profile)

    @property
    def request(self) -> dict[str, Any]:
        if self._request is None:  # two threads may both decode: the same dict, no harm
            payload, encoding, profile = self._source
            self._request = parse_plan_payload(payload, encoding, profile, limit=len(payload))[0]
        return self._request


def query_payload(query: zenoh.Query) -> tuple[bytes, str | None]:
    """A query's payload (bytes; empty if none) and its encoding as text (None if none)."""
    payload, encoding = query.payload, query.encoding
    return b"" if payload is None else payload.to_bytes(), None if encoding is None else str(encoding)


class DirectPlan:
    """A plan query already on a planner worker (written there by the Zenoh callback): :meth:`handle` is the
    lane job's handler, which waits for the result and keeps the plan."""

    def __init__(self, gateway: "PlanHandlers", dispatched: Dispatched, payload: bytes, encoding: str | None):
        self._gateway, self._dispatched = gateway, dispatched
        self._payload, self._encoding = payload, encoding
        self.abandon = dispatched.abandon

    def handle(self, query: zenoh.Query) -> bytes:
        plan_id = new_id("plan")  # while the worker plans: nothing left to do between its answer and the reply
        return self._gateway._keep_plan(self._dispatched.result(), self._payload, self._encoding, plan_id)


class PlanHandlers:
    """plan (see the module docstring)."""

    def _checked_request(self, request: Any) -> dict:
        return checked_request(request, self.profile.name)

    def _plan(self, request: dict, samples_json: bool = False) -> PlanRecord:
        """Plan a request the gateway holds as a dict (execute's inline request) and keep it."""
        result = self._planner.plan(request, samples_json=samples_json)
        record = PlanRecord(new_id("plan"), request, result)
        self.plans.put(record.plan_id, record)
        return record

    def _dispatch_plan(self, query: zenoh.Query) -> DirectPlan | None:
        """Zenoh callback: hand the query to an idle planner worker now (:class:`DirectPlan`), or None (the
        lane thread sends it): a plan already queued in the lane goes first, and a large payload is not
        copied in this thread."""
        payload = query.payload
        if payload is None or len(payload) > DISPATCH_MAX_BYTES or self._pools["plan"].pending:
            return None  # no body: the lane answers it (the same error as an empty one gets from the planner)
        data, encoding = payload.to_bytes(), query.encoding
        encoding = None if encoding is None else str(encoding)
        dispatched = self._planner.dispatch(data, encoding, self.profile.name, self.options.max_payload)
        return None if dispatched is None else DirectPlan(self, dispatched, data, encoding)

    def _handle_plan(self, query: zenoh.Query) -> bytes:
        data, encoding = query_payload(query)
        result = self._planner.plan_payload(data, encoding, self.profile.name, self.options.max_payload)
        return self._keep_plan(result, data, encoding)

    def _keep_plan(self, result: PlanResult, payload: bytes, encoding: str | None, plan_id: str | None = None) -> bytes:
        """Store a planned query's result (as ``plan_id``, a new id by default); its reply (JSON bytes)."""
        record = PlanRecord(plan_id or new_id("plan"), None, result, payload=payload, encoding=encoding,
                            profile=self.profile.name)
        self.plans.put(record.plan_id, record)
        # the planner encoded the body (and the samples, if asked for); they are forwarded, not re-encoded here
        reply = result.reply_bytes(record.plan_id)
        result.samples_json = None  # sent once; the store keeps the arrays only
        return reply
