"""The MCAP modules' layering: low-level reading (mcap_log) knows nothing of rig drafting (mcap_rig) or frames
(mcap_frames), not even through a lazy import; mcap_rig and mcap_frames build on it."""

from __future__ import annotations

import ast
from pathlib import Path

import calibbev.data

DATA = Path(calibbev.data.__file__).parent


def _imported(module: str) -> set[str]:
    """Every calibbev module a file names in an import statement, at any depth (lazy and TYPE_CHECKING included)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse((DATA / f"{module}.py").read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("calibbev.")}


def test_mcap_log_imports_neither_rig_drafting_nor_frames():
    got = _imported("mcap_log")
    assert "calibbev.data.mcap_rig" not in got and "calibbev.data.mcap_frames" not in got, got


def test_rig_drafting_and_frames_build_on_the_log_module():
    assert "calibbev.data.mcap_log" in _imported("mcap_rig")
    assert "calibbev.data.mcap_frames" not in _imported("mcap_rig")
    assert {"calibbev.data.mcap_log", "calibbev.data.mcap_sync", "calibbev.data.mcap_rig"} <= _imported("mcap_frames")
    for low in ("mcap_decode", "mcap_sync", "mcap_write"):
        assert not {"calibbev.data.mcap_log", "calibbev.data.mcap_rig", "calibbev.data.mcap_frames"} & _imported(low)
