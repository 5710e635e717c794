"""``calibbev serve``: run the calibration service (the same app as ``make serve``; see docs/SERVICE.md)."""

from __future__ import annotations

import argparse
import sys

from calibbev.cli import command


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="bind address (default $CALIBBEV_HOST or 127.0.0.1); anything beyond loopback "
                                  "needs CALIBBEV_API_KEYS")
    p.add_argument("--port", type=int, help="port (default $CALIBBEV_PORT or 8000)")
    p.add_argument("--data-dir", help="data directory (default $CALIBBEV_DATA_DIR or ./var)")
    p.add_argument("--log-level", default=None, help="uvicorn and service log level (default info)")


@command("serve", "run the calibration service (FastAPI, embedded worker or Celery; docs/SERVICE.md)", _configure)
def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from service.app import create_app
    from service.settings import Settings, is_loopback

    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "data_dir": args.data_dir,
                                   "log_level": args.log_level}.items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        print(f"calibbev serve: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    if not settings.api_keys and not is_loopback(settings.host):
        print(f"calibbev serve: refusing to bind {settings.host} without API keys. Set CALIBBEV_API_KEYS (a JSON list "
              'of {"name", "key" or "sha256", "scopes"}) or bind to 127.0.0.1.', file=sys.stderr)
        return 2
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level.lower(),
                timeout_graceful_shutdown=15, proxy_headers=False)
    return 0
