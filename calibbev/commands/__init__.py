"""Sub-commands of the ``calibbev`` CLI, one module per group. Importing this package imports every module in it,
which registers their sub-commands (so adding a command is adding a module, with no central list to edit)."""

import importlib
import pkgutil

for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    importlib.import_module(f"{__name__}.{_mod}")
