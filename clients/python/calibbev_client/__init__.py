"""Client for the CalibBEV calibration service: :class:`Client` (sync), :class:`AsyncClient`, the response models
and :class:`CalibBEVClientError` (raised for every problem+json answer)."""

from calibbev_client import models
from calibbev_client.async_client import AsyncClient
from calibbev_client.client import Client
from calibbev_client.errors import CalibBEVClientError, JobTimeoutError

__version__ = "0.1.0"
__all__ = ["AsyncClient", "CalibBEVClientError", "Client", "JobTimeoutError", "__version__", "models"]
