"""Sub-commands of the ``calibbev`` CLI, one module per group. Importing this package registers them all."""

from calibbev.commands import rig_cmds  # noqa: F401
