"""The engine's public contract: what a front end (the CLI, the service's job runner, a benchmark) may rely on.

An :class:`Engine` loads a model once and calibrates with it. The service's job runner receives one by injection
(``service.app.create_app(engine_factory=...)``); :class:`calibbev.engine.CalibBEVEngine` is the real one, and the
service's tests inject a stand-in with the same contract. Everything crossing this seam is typed: a
:class:`~calibbev.rig.Rig`, a frame-source spec (:mod:`calibbev.engine.sources`), :class:`CalibrationOptions` and
:class:`InferenceSettings` in; a :class:`~calibbev.results.CalibrationResult` out; progress as ``(stage, fraction)``
calls; cancellation as a ``should_cancel()`` the engine polls between units of work (raising
:class:`~calibbev.errors.CancelledError`). Failures are :class:`~calibbev.errors.CalibBEVError` subclasses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from calibbev.engine.inference import Progress, ShouldCancel
from calibbev.engine.options import CalibrationOptions, InferenceSettings
from calibbev.engine.sources import FolderSource, McapSource
from calibbev.results import CalibrationResult, ModelInfo
from calibbev.rig import Rig


@runtime_checkable
class ModelHandle(Protocol):
    """A loaded model as front ends see it: what it is (``info``) and how it scored (``card``)."""

    info: ModelInfo
    card: dict[str, Any]


@runtime_checkable
class Engine(Protocol):
    """Load a model, then calibrate rigs from frame sources with it."""

    def load_model(self, checkpoint: str | Path | None, runtime: InferenceSettings) -> ModelHandle:
        """Load ``checkpoint`` (None: the shipped one) to run as ``runtime`` says."""
        ...

    def calibrate(self, rig: Rig | None, source: McapSource | FolderSource, options: CalibrationOptions, *,
                  model: ModelHandle, progress: Progress | None = None, should_cancel: ShouldCancel | None = None,
                  artifacts_dir: str | Path | None = None) -> CalibrationResult:
        """Every LiDAR's extrinsic (``options.lidar_ids``) from the frames of ``source`` (opened with
        :func:`calibbev.engine.sources.open_source`, which alone applies its time window); overlays go to
        ``artifacts_dir`` and are listed in ``result.artifacts``."""
        ...
