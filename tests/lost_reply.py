"""An in-process follower whose first bind reply never reaches the leader: it judges the
request (and may bind its sender id, with a key) but the answer goes nowhere, as when a reply
is lost or arrives after the leader stopped waiting. Shared by the leader's and the headless
client's tests of that case (tests/test_leader_link.py, tests/test_client.py)."""

from __future__ import annotations

import socket
from contextlib import contextmanager
from typing import Iterator

from ar_puppeteer.core.config import RobotConfig
from ar_puppeteer.follower.node import FollowerNode
from ar_puppeteer.follower.options import FollowerOptions


def tls_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tls/127.0.0.1:{s.getsockname()[1]}"   # mutual TLS, the test run's PKI


class Unanswered:
    """A bind query as the follower's handler sees it, whose reply goes nowhere."""

    def __init__(self, query):
        self.payload = query.payload
        self.replies = 0

    def reply(self, *args, **kwargs) -> None:
        self.replies += 1


@contextmanager
def follower_losing_first_reply(
        robot: RobotConfig) -> Iterator[tuple[FollowerNode, str, list[Unanswered]]]:
    """A started follower node, its endpoint, and the list holding the one lost request (empty
    until the first bind request came). The leader's query ends without an answer at once (the
    query is dropped unanswered), so no test waits out a bind timeout."""
    endpoint = tls_endpoint()
    node = FollowerNode(FollowerOptions(listen=(endpoint,), rt_priority=0), robot=robot)
    lost: list[Unanswered] = []
    serve = node._on_bind          # the follower's own handler, answered except the first time

    def on_bind(query) -> None:
        if lost:
            serve(query)
        else:
            lost.append(Unanswered(query))
            serve(lost[0])
    node._on_bind = on_bind        # before start(): start() declares the queryable with it
    with node:
        yield node, endpoint, lost
