"""The CalibBEV calibration service: a FastAPI app over the calibration engine (docs/SERVICE.md).

``service.app.create_app(settings)`` builds the app; ``calibbev serve`` runs it. Nothing in ``calibbev/`` imports
this package.
"""
