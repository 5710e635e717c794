"""Database layer: SQLAlchemy 2 models (:mod:`service.db.models`), the engine/session wrapper and migrations
(:mod:`service.db.database`)."""
