"""Typed driver errors, so that callers can react to *what* failed, not parse messages."""

from __future__ import annotations


class ArcosError(Exception):
    """Base of every error the ARCOS driver raises."""


class ArcosConnectionError(ArcosError):
    """The byte link could not be opened, was lost, or is closed."""


class ArcosHandshakeError(ArcosError):
    """SYNC0/1/2 did not complete; the message says what the robot sent instead."""


class ArcosTimeoutError(ArcosError, TimeoutError):
    """A reply or a packet did not arrive in time."""


class ArcosProtocolError(ArcosError):
    """The robot sent something that breaks the protocol (reset packet, unusable identity, ...)."""
