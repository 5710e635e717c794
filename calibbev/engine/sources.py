"""Frame sources: what to read (a typed spec) and the one place that opens it.

A calibration reads frames from an MCAP log (:class:`McapSource`: the log, its synchronisation options and decode
limits) or from a frame folder (:class:`FolderSource`: files named ``<sensor_id>__<frame_index>[__<stamp_ns>].<ext>``,
or any names listed in the folder's ``manifest.json``, which is how the service stores uploaded frames). Both carry a
:class:`TimeWindow`. :func:`open_source` is the only code that applies it, once, for every front end (CLI, service,
benchmarks):

* MCAP: on the log time of each reference sweep (the time the recorder wrote it, which is what a user sees in a log
  viewer and what ``calibbev inspect`` prints), never on header stamps, which may lag or lead log time;
* a frame folder: on each frame's stamp (its LiDAR file's, else its first image's), the only clock a folder has.

Frames outside the window are never yielded (a folder's opened source counts them as ``before_start`` /
``after_end`` in ``skipped``; the MCAP synchroniser reads the sweeps just outside the window only as context for the
images at its edges).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Field, model_validator

from calibbev.config_model import ConfigModel
from calibbev.data.files import DecodeLimits
from calibbev.data.frame import Frame
from calibbev.data.mcap_decode import McapLimits
from calibbev.data.mcap_sync import SyncOptions
from calibbev.errors import BadInputError
from calibbev.rig import Rig

_FROZEN = ConfigDict(**ConfigModel.model_config, frozen=True)


class TimeWindow(ConfigModel):
    """``[start_ns, end_ns)`` in log time (ns since the epoch); either end may be open."""

    model_config = _FROZEN

    start_ns: int | None = Field(None, ge=0, le=2**63 - 1, description="window start, inclusive (ns, log time)")
    end_ns: int | None = Field(None, ge=0, le=2**63 - 1, description="window end, exclusive (ns, log time)")

    @model_validator(mode="after")
    def _ordered(self) -> TimeWindow:
        if self.start_ns is not None and self.end_ns is not None and self.end_ns <= self.start_ns:
            raise ValueError(f"end_ns ({self.end_ns}) must be after start_ns ({self.start_ns})")
        return self

    @property
    def is_open(self) -> bool:
        return self.start_ns is None and self.end_ns is None


class McapSource(ConfigModel):
    """An MCAP log, synchronised on the rig's reference LiDAR (:mod:`calibbev.data.mcap_sync`)."""

    model_config = _FROZEN

    kind: Literal["mcap"] = "mcap"
    path: Path  # the log
    window: TimeWindow = Field(default_factory=TimeWindow)  # on log time
    sync: SyncOptions = Field(default_factory=SyncOptions)  # tolerance, reference LiDAR, ... (not the window)
    limits: McapLimits = Field(default_factory=McapLimits)  # decode limits (record, image and cloud sizes)

    @model_validator(mode="after")
    def _one_window(self) -> McapSource:
        if self.sync.start_ns is not None or self.sync.end_ns is not None:
            raise ValueError("give the time window as McapSource.window, not in the sync options")
        return self


class FolderSource(ConfigModel):
    """A folder of frame files (:class:`calibbev.data.files.FolderFrameSource`)."""

    model_config = _FROZEN

    kind: Literal["folder"] = "folder"
    path: Path  # the folder
    window: TimeWindow = Field(default_factory=TimeWindow)  # on the frames' own stamps
    point_fields: Literal[4, 5] = 4  # float32 values per point in .bin clouds (4 KITTI, 5 nuScenes)
    on_nonfinite: Literal["drop", "error"] = "error"  # NaN/inf points in a cloud: dropped (counted) or an error
    limits: DecodeLimits = Field(default_factory=DecodeLimits)


FrameSourceSpec = Annotated[McapSource | FolderSource, Field(discriminator="kind")]


class OpenedSource:
    """An opened spec: the rig the frames are checked against, and the frames (each :meth:`__iter__` is a fresh pass
    over the files). ``skipped`` counts the frames a folder's window left out of the last pass; ``sync_report`` is
    the MCAP synchronisation report of the last pass (None for a folder)."""

    def __init__(self, spec: McapSource | FolderSource, rig: Rig, frames: Any) -> None:
        self.spec = spec
        self.rig = rig
        self._frames = frames
        self.skipped: dict[str, int] = {}

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = {}
        if isinstance(self.spec, McapSource):  # the synchroniser ignores reference sweeps logged outside the window
            yield from self._frames
            return
        w = self.spec.window
        for frame in self._frames:
            if w.start_ns is not None and frame.timestamp_ns < w.start_ns:
                self.skipped["before_start"] = self.skipped.get("before_start", 0) + 1
                continue
            if w.end_ns is not None and frame.timestamp_ns >= w.end_ns:
                self.skipped["after_end"] = self.skipped.get("after_end", 0) + 1
                continue
            yield frame

    @property
    def sync_report(self) -> Any:
        return getattr(self._frames, "sync_report", None)

    def decode_reduced(self, reductions: dict[str, int]) -> None:
        """Decode each camera's images at its reduction from now on (:mod:`calibbev.data.image_scale`)."""
        self._frames.image_reduce = dict(reductions)

    @contextlib.contextmanager
    def deferred_pictures(self) -> Iterator[None]:
        """Within the block, the pictures of an MCAP log or a frame folder are decoded when first used, not as the
        frames are read (:meth:`calibbev.data.frame.CameraImage.deferred`). For a reader that keeps few of the
        frames and decodes what it keeps (:func:`calibbev.engine.selection.select_frames`)."""
        if not hasattr(self._frames, "defer_images"):
            yield
            return
        before, self._frames.defer_images = self._frames.defer_images, True
        try:
            yield
        finally:
            self._frames.defer_images = before


def open_source(spec: McapSource | FolderSource, rig: Rig | None = None) -> OpenedSource:
    """Open ``spec`` for ``rig`` (the prior; for an MCAP log it defaults to the rig embedded in or drafted from the
    log, a frame folder needs one). Naming errors, missing files and unreadable headers raise here, before any frame
    is read."""
    if isinstance(spec, McapSource):
        from calibbev.data.mcap_frames import McapFrameSource

        w = spec.window
        src = McapFrameSource(spec.path, rig, spec.sync.replace(start_ns=w.start_ns, end_ns=w.end_ns), spec.limits)
        return OpenedSource(spec, src.rig, src)
    if isinstance(spec, FolderSource):
        from calibbev.data.files import FolderFrameSource

        if rig is None:
            raise BadInputError(f"the frame folder {spec.path} needs a rig (a folder does not carry one)")
        src = FolderFrameSource(spec.path, rig, point_fields=spec.point_fields, on_nonfinite=spec.on_nonfinite,
                                limits=spec.limits)
        return OpenedSource(spec, rig, src)
    raise BadInputError(f"not a frame source spec: {type(spec).__name__}")


def at_working_resolution(rig: Rig, frames: Iterable[Frame], opened: OpenedSource | None, max_width: int | None
                          ) -> tuple[Rig, Iterable[Frame]]:
    """The rig and frames at the working resolution: cameras wider than ``max_width`` reduced by a power of two
    (:func:`calibbev.data.image_scale.reduction_for`). An opened source decodes at that size (JPEG reduces while
    decoding); frames given in memory are block-averaged. The extrinsics are untouched, so a result at the working
    resolution is the result."""
    from calibbev.data.image_scale import reduce_image, reductions_for, working_rig

    red = reductions_for(rig, max_width)
    if all(r == 1 for r in red.values()):
        return rig, frames
    if opened is not None:
        opened.decode_reduced(red)
        return working_rig(rig, red), frames

    def reduced() -> Iterator[Frame]:
        for f in frames:
            imgs = {c: type(im)(reduce_image(im.image, red.get(c, 1)), im.stamp_ns) for c, im in f.images.items()}
            yield Frame(f.timestamp_ns, imgs, f.clouds, gt_rig=f.gt_rig, index=f.index, meta=f.meta)

    return working_rig(rig, red), reduced()


def frames_of(source: McapSource | FolderSource | OpenedSource | Iterable[Frame], rig: Rig | None
              ) -> tuple[Rig, Iterable[Frame], OpenedSource | None]:
    """``(rig, frames, opened)`` for anything :func:`calibbev.engine.calibrate` takes: a spec is opened here, an
    opened source or a plain iterable of frames (in-memory frames: simulator, tests) is used as it is."""
    if isinstance(source, (McapSource, FolderSource)):
        opened = open_source(source, rig)
        return rig or opened.rig, opened, opened
    if isinstance(source, OpenedSource):
        return rig or source.rig, source, source
    if rig is None:
        raise BadInputError("calibrate needs a rig for frames given directly")
    return rig, source, None
