"""Service logic behind the routes: the rig registry, uploads and the worker registry."""
