"""The calibration engine: per-LiDAR extrinsics from a log, with per-camera diagnostics, uncertainty and overlays.

One module per stage of the data path (docs/ARCHITECTURE.md, "Engine"):

==========================  ==========================================================================================
``options``                 :class:`CalibrationOptions` (what to compute), :class:`InferenceSettings` (how to run)
``sources``                 frame-source specs (:class:`McapSource`, :class:`FolderSource`) and :func:`open_source`,
                            the one place that opens a source and applies its time window (log time)
``selection``               frame selection: skip unusable frames, keep ``max_frames`` spread evenly
``inference``               :func:`load_model`, preprocessing, :func:`run_network` (the one batched network pass,
                            also used by :mod:`calibbev.evaluate`)
``aggregation``             one pose from the per-frame estimates, its spread and bootstrap interval
``edges``, ``evidence``      the decision: candidates scored on held-out frames, the verdict, each camera alone
``cameras``                 per-camera diagnostics and status
``calibrate``               :func:`calibrate`, the stages in order; :class:`CalibBEVEngine`
``contract``                the :class:`Engine` protocol the service's job runner receives by injection
==========================  ==========================================================================================

    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model
    result = calibrate(None, McapSource(path="drive.mcap"), CalibrationOptions(max_frames=20), model=load_model())
"""

from __future__ import annotations

from calibbev.engine.calibrate import CalibBEVEngine, Timings, apply_result, calibrate
from calibbev.engine.contract import Engine, ModelHandle
from calibbev.engine.inference import LoadedModel, NetworkEstimates, load_model, resolve_precision, run_network
from calibbev.engine.options import CalibrationOptions, InferenceSettings
from calibbev.engine.selection import select_frames
from calibbev.engine.sources import FolderSource, FrameSourceSpec, McapSource, TimeWindow, open_source

__all__ = ["CalibBEVEngine", "CalibrationOptions", "Engine", "FolderSource", "FrameSourceSpec", "InferenceSettings",
           "LoadedModel", "McapSource", "ModelHandle", "NetworkEstimates", "TimeWindow", "Timings", "apply_result",
           "calibrate", "load_model", "open_source", "resolve_precision", "run_network", "select_frames"]
