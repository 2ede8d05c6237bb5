"""The Python client a team AI imports, and the admin command-line tools.

    from ffcomp.clients import CompensationClient
    client = CompensationClient("tcp/127.0.0.1:7447")
    r = client.robot("ssl-3").predict([0.5, 0.0, 0.0])
"""
from ffcomp.clients.client import (
    DEFAULT_TIMEOUT,
    CompensationClient,
    Fallback,
    PendingPredict,
    PredictResult,
    RobotClient,
    RobotStats,
)
from ffcomp.clients.errors import AdminError, ClientConfigError, ServerUnavailable

__all__ = [
    "CompensationClient", "RobotClient", "PendingPredict", "PredictResult", "RobotStats", "Fallback",
    "DEFAULT_TIMEOUT", "AdminError", "ClientConfigError", "ServerUnavailable",
]
