"""Who may command the robot: principals and the authority rules, in one place.

Every request that reaches the service names a `Principal`: the front-end it came through and an
identity that a live session backs (a Zenoh client's liveliness token `p3dx/<id>/clients/<owner>/<tag>`,
a ROS 2 entity's rmw_zenoh liveliness token whose GID is in the sample's attachment). A request
whose identity no live token backs is *anonymous*: it may stop the robot (stopping is always
allowed), never move it, arm it or clear an e-stop.

`Authority` keeps what the rules need beyond the safety state machine: who latched the e-stop, who
reset it, the reset policy, and the refusals per rule. It is pure: it decides from what it is
given (the principal, the current motion owner) and never looks at a clock or a socket.

Rules (each has a row in tests/test_contract.py):

- motion (teleop, trajectory) needs a live principal; while a motion runs, only its owner may feed it
  (a motion the in-process caller started without an owner name is the local principal's);
- arm needs a live principal;
- stop and e-stop are accepted from anyone; the e-stop remembers who latched it;
- reset needs a live principal, the robot at rest (the safety supervisor checks that) and, under the
  default policy `latcher`, the principal that latched the e-stop (by identity); an e-stop that no
  live principal latched (a bare put, the fleet e-stop, the STOP button) may be reset by any live
  principal. Under the policy `operator`, any live principal may reset any e-stop.

Identity is the name, not the session. A Zenoh principal's `ident` is its owner name (the token's
tag is only in `detail`); a ROS 2 principal's is its node (session zid / node id), unique per run.
Two live Zenoh sessions never share a name: the front refuses the second one's arm, reset and
motion from rest (`name_taken`), because only the front sees the tokens. A second session of a
name is therefore the same operator coming back (the CLI opens one session per command: `client
estop` and then `client reset` are two tags), and it may reset the e-stop its name latched. It
cannot feed a motion the first session runs: the stream's lease is the capability, and the safety
supervisor refuses any other (`lease_mismatch`) whatever these rules decided.
tests/test_commands_part.py holds both.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Front",
    "Principal",
    "ResetPolicy",
    "Refusal",
    "Authority",
    "AuthorityRefused",
    "LOCAL",
    "anonymous",
    "holder_name",
]


class Front(enum.StrEnum):
    """The front-end a request came through."""

    LOCAL = "local"  # in-process caller (tests, the service itself, a calibration run it hosts)
    ZENOH = "zenoh"
    ROS2 = "ros2"
    FLEET = "fleet"


class ResetPolicy(enum.StrEnum):
    LATCHER = "latcher"
    OPERATOR = "operator"


class Refusal(enum.StrEnum):
    """Why a command was refused, for programs: the reason's text is for people and may change.

    A refusal whose cause is someone (who drives the robot, holds its lease, latched the e-stop,
    holds the owner name) also names them in its `owner`.
    """

    ANONYMOUS = "anonymous"  # no live session token backs the sender: declare it, send from that session
    NOT_OWNER = "not_owner"  # another principal drives the robot (`owner`): wait, or ask them to stop
    NOT_LATCHER = "not_latcher"  # only who latched the e-stop (`owner`) may reset it (policy `latcher`)
    BUSY = "busy"  # a motion runs (`owner` holds it): stop it first
    LEASE_MISMATCH = "lease_mismatch"  # the lease is not the running motion's (`owner` holds that one)
    NAME_TAKEN = "name_taken"  # another live session holds this owner name (`owner`): pick another
    ESTOP_LATCHED = "estop_latched"  # reset first
    STOP_LATCHED = "stop_latched"  # re-arm first
    BLOCKED = "blocked"  # a safety rule holds the robot (bumper, stall, collision guard, battery, ...)
    STATE = "state"  # not allowed in the present state (arm first, not connected, not at rest, ...)
    INVALID = "invalid"  # the request itself is wrong (payload, spec, infeasible, too far away)
    RATE_LIMITED = "rate_limited"  # faster than allowed, or the planner is busy: try again later


@dataclass(frozen=True, slots=True)
class Principal:
    """A request's sender. `ident` is what the rules compare; `live` says a live token backs it.

    `claimed` keeps a name the sender gave without proof (shown in logs, never trusted).
    """

    front: Front
    ident: str | None
    live: bool
    detail: str = ""
    claimed: str | None = None

    @property
    def anonymous(self) -> bool:
        return self.ident is None or not self.live

    @property
    def key(self) -> str | None:
        """What two requests must share to be "the same principal" (front and identity)."""
        return None if self.anonymous else f"{self.front.value}:{self.ident}"

    def describe(self) -> str:
        if self.front is Front.LOCAL and self.live:
            return "the local (in-process) caller"
        if self.anonymous:
            who = f" claiming {self.claimed!r}" if self.claimed else ""
            return f"anonymous {self.front.value} sender{who}"
        extra = f" ({self.detail})" if self.detail else ""
        return f"{self.front.value} {self.ident!r}{extra}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "front": self.front.value,
            "ident": self.ident,
            "live": self.live,
            "anonymous": self.anonymous,
            "detail": self.detail,
            "claimed": self.claimed,
        }


#: the in-process caller: the service's own code and tests that hold the object
LOCAL = Principal(Front.LOCAL, "local", True, "in-process")


def anonymous(front: Front, claimed: str | None = None, detail: str = "") -> Principal:
    return Principal(front, None, False, detail, claimed)


def holder_name(p: Principal) -> str | None:
    """How a refusal names the principal that holds the robot: the owner name of a Zenoh client
    (what status shows as the lease's owner), else the principal's key (`ros2:<node>`, `local:local`)."""
    return p.ident if p.front is Front.ZENOH and not p.anonymous else p.key


class AuthorityRefused(Exception):
    """A rule of the authority model refused a request; `rule` names it, `reason` says what to do,
    `code` is the kind of refusal for programs and `owner` who holds the robot when that is why."""

    def __init__(self, rule: str, reason: str, *, code: Refusal, owner: str | None = None) -> None:
        super().__init__(reason)
        self.rule = rule
        self.reason = reason
        self.code = code
        self.owner = owner


@dataclass(slots=True)
class _Latch:
    by: Principal
    source: str
    t: float


@dataclass(slots=True)
class Authority:
    """The authority rules' memory (see the module docstring). Methods raise `AuthorityRefused`."""

    reset_by: ResetPolicy = ResetPolicy.LATCHER
    latch: _Latch | None = None
    last_reset: dict[str, Any] | None = None
    refusals: dict[str, int] = field(default_factory=dict)

    def _refuse(self, rule: str, reason: str, code: Refusal, owner: str | None = None) -> AuthorityRefused:
        self.refusals[rule] = self.refusals.get(rule, 0) + 1
        return AuthorityRefused(rule, reason, code=code, owner=owner)

    # ------------------------------------------------------------------ checks
    def check_live(self, command: str, p: Principal) -> None:
        """Arm, motion and reset need a live principal."""
        if p.anonymous:
            raise self._refuse(
                f"{command}_anonymous",
                f"{command} refused: it came from an {p.describe()} (no live session token backs it); "
                "send it from a client that holds its liveliness token (for ROS 2: a node whose publisher or "
                "client token is live)",
                Refusal.ANONYMOUS,
            )

    def check_motion(
        self, command: str, p: Principal, owner_key: str | None, *, holder: Principal | None = None
    ) -> None:
        """A motion request: live, and the running motion's owner if one runs (`holder`, whose key
        is `owner_key`, names it in the refusal)."""
        self.check_live(command, p)
        if owner_key is not None and p.key != owner_key:
            raise self._refuse(
                "not_owner",
                f"{command} refused: the robot is driven by {owner_key}, not by {p.describe()}; "
                "wait until it stops or ask its operator to stop it",
                Refusal.NOT_OWNER,
                holder_name(holder) if holder is not None else owner_key,
            )

    def check_reset(self, p: Principal, estop_latched: bool) -> None:
        self.check_live("reset", p)
        latch = self.latch
        if not estop_latched or latch is None or self.reset_by is ResetPolicy.OPERATOR or p.front is Front.LOCAL:
            return  # the in-process caller is the service's own host: trusted
        if latch.by.anonymous:
            return  # nobody to wait for: any live operator may reset (the ACL says who can send it)
        if latch.by.front is not p.front or latch.by.ident != p.ident:
            raise self._refuse(
                "reset_not_latcher",
                f"reset refused: the e-stop was latched by {latch.by.describe()} and only that principal may "
                f"reset it (safety.reset_by = 'latcher'); {p.describe()} may not. Ask them, or set "
                "safety.reset_by = 'operator'",
                Refusal.NOT_LATCHER,
                holder_name(latch.by),
            )

    # ------------------------------------------------------------------ records
    def on_estop(self, p: Principal, source: str, t: float) -> None:
        if self.latch is None:
            self.latch = _Latch(p, source, t)

    def on_reset(self, p: Principal, t: float) -> dict[str, Any]:
        latch = self.latch
        self.latch = None
        self.last_reset = {
            "by": p.describe(),
            "t": t,
            "latched_by": None if latch is None else latch.by.describe(),
            "latch_source": None if latch is None else latch.source,
        }
        return self.last_reset

    def status(self) -> dict[str, Any]:
        latch = self.latch
        return {
            "reset_by": self.reset_by.value,
            "latched_by": None if latch is None else {**latch.by.as_dict(), "source": latch.source, "t": latch.t},
            "last_reset": self.last_reset,
            "refusals": dict(self.refusals),
        }
