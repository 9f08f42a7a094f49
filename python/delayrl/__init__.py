"""delayrl for Python: the client of a delayrl learner, Gymnasium wrappers with
delayrl's delay model, external actors, and exported policies run with numpy."""

from .actor import Actor, ActorStats
from .client import ActSession, Client, PolicyWatch, Status
from .errors import DelayrlError, RpcError, UnsupportedPolicyError
from .policy import Policy
from .snapshot import PolicySnapshot
from .spec import PolicySpec
from .types import Packet

__all__ = [
    "ActSession",
    "Actor",
    "ActorStats",
    "Client",
    "DelayrlError",
    "Packet",
    "Policy",
    "PolicySnapshot",
    "PolicySpec",
    "PolicyWatch",
    "RpcError",
    "Status",
    "UnsupportedPolicyError",
]
__version__ = "0.1.0"
