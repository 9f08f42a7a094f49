"""The gRPC stubs of ``delayrl.v1`` (``pb``: the messages, ``rpc``: the service),
generated from ``proto/delayrl/v1/delayrl.proto`` when the package is built (see
``python/setup.py``); private to ``delayrl``."""

try:
    from .delayrl.v1 import delayrl_pb2 as pb
    from .delayrl.v1 import delayrl_pb2_grpc as rpc
except ModuleNotFoundError as e:  # a source tree that was never built
    raise ImportError(
        "delayrl's gRPC stubs are missing (they are generated when the package is "
        "built): install it with `pip install ./python` or `pip install -e ./python`"
    ) from e

__all__ = ["pb", "rpc"]
