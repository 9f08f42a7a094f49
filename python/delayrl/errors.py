"""The exceptions delayrl raises (bad arguments are ``ValueError``s naming the argument)."""

from __future__ import annotations


class DelayrlError(Exception):
    """Something delayrl cannot do: a malformed snapshot or policy file, a method this
    package cannot run, a closed session, a failed call."""


class RpcError(DelayrlError):
    """A gRPC call that failed: ``code`` is the status code's name (``"UNAVAILABLE"``,
    ``"UNAUTHENTICATED"``, …), ``details`` the learner's (or gRPC's) message, ``call``
    the method (``"GetPolicy"``, …)."""

    def __init__(self, call: str, code: str, details: str, target: str) -> None:
        super().__init__(f"{call} at {target}: {code}: {details}")
        self.call = call
        self.code = code
        self.details = details
        self.target = target


class UnsupportedPolicyError(DelayrlError, NotImplementedError):
    """A policy this package cannot run with numpy (the sequence methods' GRU and
    attention trunks): the exported ``policy.pt`` (TorchScript) runs every method."""
