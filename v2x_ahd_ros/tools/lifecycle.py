"""Client side of ROS 2 managed (lifecycle) nodes: query and drive their transitions.

A lifecycle node ``/<ns>/<name>`` serves ``~/get_state`` (lifecycle_msgs/srv/GetState) and
``~/change_state`` (ChangeState). :class:`LifecycleClient` calls them from any rclpy node; give
the executor that node is in (a node belongs to one executor: ``rclpy.spin_until_future_complete``
would move it to a temporary one). Every wait has a deadline.
:func:`drive` takes several nodes through a sequence of transitions, all nodes of one step in
parallel (configure loads each node's model: in parallel, N nodes take the time of one).

States: ``unconfigured`` -> configure -> ``inactive`` -> activate -> ``active``;
deactivate -> ``inactive``; cleanup -> ``unconfigured``; shutdown -> ``finalized``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

__all__ = ["TRANSITIONS", "GOAL_STATE", "LifecycleClient", "LifecycleError", "drive"]

# Transition label -> lifecycle_msgs/msg/Transition id (rcl_lifecycle's numbering).
TRANSITIONS = {"configure": 1, "cleanup": 2, "activate": 3, "deactivate": 4, "shutdown": 5}
GOAL_STATE = {"configure": "inactive", "cleanup": "unconfigured", "activate": "active",
              "deactivate": "inactive", "shutdown": "finalized"}


class LifecycleError(RuntimeError):
    """A transition was refused or failed, or the node's services did not answer."""


class LifecycleClient:
    """``get_state`` / ``change_state`` of one lifecycle node, by its full name."""

    def __init__(self, node: Any, target: str, executor: Any = None) -> None:
        from lifecycle_msgs.srv import ChangeState, GetState

        self.node, self.executor = node, executor
        self.target = "/" + target.strip("/")
        self._get = node.create_client(GetState, f"{self.target}/get_state")
        self._change = node.create_client(ChangeState, f"{self.target}/change_state")

    def spin(self, future: Any, timeout: float) -> None:
        if self.executor is not None:
            self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        else:
            import rclpy

            rclpy.spin_until_future_complete(self.node, future, timeout_sec=timeout)

    def _spin_until(self, future: Any, deadline: float, what: str) -> Any:
        while not future.done():
            left = deadline - time.monotonic()
            if left <= 0:
                raise LifecycleError(f"{self.target}: no answer to {what} in time")
            self.spin(future, min(left, 0.1))
        return future.result()

    def wait_for_services(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        for cli in (self._get, self._change):
            while not cli.wait_for_service(timeout_sec=0.1):
                if time.monotonic() > deadline:
                    raise LifecycleError(f"{self.target}: lifecycle services not available "
                                         f"after {timeout:.0f} s (is it a lifecycle node?)")

    def get_state(self, timeout: float = 10.0) -> str:
        from lifecycle_msgs.srv import GetState

        self.wait_for_services(timeout)
        res = self._spin_until(self._get.call_async(GetState.Request()),
                               time.monotonic() + timeout, "get_state")
        return str(res.current_state.label)

    def change_async(self, transition: str) -> Any:
        """Send one transition request; returns the future (result ``.success``)."""
        from lifecycle_msgs.srv import ChangeState

        if transition not in TRANSITIONS:
            raise ValueError(f"unknown transition '{transition}' "
                             f"(one of {', '.join(TRANSITIONS)})")
        req = ChangeState.Request()
        req.transition.id = TRANSITIONS[transition]
        req.transition.label = transition
        return self._change.call_async(req)

    def change(self, transition: str, timeout: float = 60.0) -> None:
        """Run one transition; raises :class:`LifecycleError` when refused or failed."""
        self.wait_for_services(timeout)
        res = self._spin_until(self.change_async(transition), time.monotonic() + timeout,
                               transition)
        if not res.success:
            raise LifecycleError(f"{self.target}: transition '{transition}' failed (now "
                                 f"'{self.get_state()}'; the node's log says why)")

    def destroy(self) -> None:
        self.node.destroy_client(self._get)
        self.node.destroy_client(self._change)


def drive(node: Any, targets: Sequence[str], transitions: Sequence[str], *,
          timeout: float = 120.0, alive: Any = None, executor: Any = None) -> None:
    """Take every node in ``targets`` through ``transitions`` in order, one step for all nodes
    at a time. ``alive()`` (optional) is called while waiting, e.g. to raise when a node process
    died. Raises :class:`LifecycleError` naming every node whose step failed."""
    clients = [LifecycleClient(node, t, executor) for t in targets]
    try:
        deadline = time.monotonic() + timeout
        for c in clients:
            for cli in (c._get, c._change):
                while not cli.wait_for_service(timeout_sec=0.05):
                    if alive is not None:
                        alive()
                    if time.monotonic() > deadline:
                        raise LifecycleError(f"{c.target}: lifecycle services not available "
                                             f"after {timeout:.0f} s")
        for step in transitions:
            futures = [(c, c.change_async(step)) for c in clients]
            for c, fut in futures:
                while not fut.done():
                    if alive is not None:
                        alive()
                    if time.monotonic() > deadline:
                        raise LifecycleError(f"transition '{step}' not answered after "
                                             f"{timeout:.0f} s")
                    c.spin(fut, 0.1)
            failed = [c.target for c, fut in futures if not fut.result().success]
            if failed:
                raise LifecycleError(f"transition '{step}' failed on {', '.join(failed)} (see "
                                     "their logs)")
    finally:
        for c in clients:
            c.destroy()
