"""A stateful property test of the authority rules: any interleaving of e-stops, resets and motion
requests from live, anonymous and local principals, under either reset policy, against a model
written from the rules' text (p3dx_rt/authority.py's docstring)."""

from __future__ import annotations

from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from p3dx_rt.authority import LOCAL, Authority, AuthorityRefused, Front, Principal, ResetPolicy, anonymous

PRINCIPALS = [
    Principal(Front.ZENOH, "alice", True),
    Principal(Front.ZENOH, "bob", True),
    Principal(Front.ROS2, "node1", True),
    Principal(Front.ZENOH, "alice", False),  # her name, no live token: anonymous
    anonymous(Front.ROS2, claimed="ros2"),
    anonymous(Front.FLEET),
    LOCAL,
]
who = st.sampled_from(PRINCIPALS)


class AuthorityMachine(RuleBasedStateMachine):
    @initialize(policy=st.sampled_from(list(ResetPolicy)))
    def start(self, policy: ResetPolicy) -> None:
        self.auth = Authority(reset_by=policy)
        self.latched_by: Principal | None = None  # the model: who latched the e-stop in force
        self.t = 0.0

    @rule(p=who)
    def estop(self, p: Principal) -> None:
        self.t += 1
        self.auth.on_estop(p, "test", self.t)  # anyone may e-stop; the first latcher is remembered
        if self.latched_by is None:
            self.latched_by = p

    @rule(p=who)
    def reset(self, p: Principal) -> None:
        latched = self.latched_by is not None
        may = not p.anonymous and (
            not latched
            or self.auth.reset_by is ResetPolicy.OPERATOR
            or p.front is Front.LOCAL
            or self.latched_by is None
            or self.latched_by.anonymous
            or (self.latched_by.front is p.front and self.latched_by.ident == p.ident)
        )
        try:
            self.auth.check_reset(p, latched)
        except AuthorityRefused:
            assert not may, f"{p} refused a reset it may do (latched by {self.latched_by})"
            return
        assert may, f"{p} reset an e-stop latched by {self.latched_by}"
        self.auth.on_reset(p, self.t)
        self.latched_by = None

    @rule(p=who, owner=st.one_of(st.none(), who))
    def motion(self, p: Principal, owner: Principal | None) -> None:
        owner_key = None if owner is None else owner.key
        may = not p.anonymous and (owner_key is None or p.key == owner_key)
        try:
            self.auth.check_motion("teleop", p, owner_key)
        except AuthorityRefused:
            assert not may, f"{p} refused motion with owner {owner_key}"
            return
        assert may, f"{p} moved the robot though {owner_key} owns it (or it is anonymous)"

    @invariant()
    def remembers_the_first_latcher(self) -> None:
        if not hasattr(self, "auth"):
            return
        latch = self.auth.latch
        assert (latch is None) == (self.latched_by is None)
        if latch is not None and self.latched_by is not None:
            assert latch.by == self.latched_by


TestAuthorityMachine = AuthorityMachine.TestCase
