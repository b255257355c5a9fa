"""Typed errors shared by every service; they travel as ``ErrorReply`` messages."""

from __future__ import annotations

import enum


class ErrorCode(str, enum.Enum):
    """Why a request failed. Each code names a class of remedy for the caller."""

    MALFORMED = "malformed"  # the payload is not valid msgpack / not a message
    WRONG_TYPE = "wrong_type"  # a valid message of another type was sent to this key
    WRONG_VERSION = "wrong_version"  # schema version mismatch: upgrade the older side
    INVALID_FIELD = "invalid_field"  # a field is missing, of the wrong type or shape
    NOT_FINITE = "not_finite"  # NaN or inf in a numeric field
    OVERSIZE = "oversize"  # payload or array above its limit
    OUT_OF_LIMITS = "out_of_limits"  # a robot command outside joint/velocity/torque limits
    UNKNOWN_WORLD = "unknown_world"  # no world with that id: reset one first
    UNSTABLE = "unstable"  # the physics diverged; the world must be reset
    UNREACHABLE = "unreachable"  # IK or planning found no solution
    CONFLICT = "conflict"  # the world is not in the state the request assumed (nothing was done)
    BUSY = "busy"  # the resource is executing another command
    TIMEOUT = "timeout"  # no reply in time: is the service up? (`kpam spy 'kpam/alive/**'`)
    INTERNAL = "internal"  # a bug: the message says where


INFRASTRUCTURE = frozenset({ErrorCode.TIMEOUT, ErrorCode.UNKNOWN_WORLD})  # the stack failed (a service down or
# restarted, its world gone), not the robot: an episode stops and its runner retries it (`kpam eval`)


class KpamError(Exception):
    """An error with a code; raised locally, and re-raised from an ``ErrorReply`` by bus clients."""

    def __init__(self, code: ErrorCode, message: str):
        super().__init__(f"[{code.value}] {message}")
        self.code = ErrorCode(code)
        self.message = message
