"""Video camera topics: ``foxglove.CompressedVideo`` (and ROS 2 ``foxglove_msgs/msg/CompressedVideo``) packets decoded
to frames, and the encoder the MCAP writer uses to record them.

A video topic is a stream, not a set of images: a packet (one message, one picture) decodes only after every packet
since the last keyframe. So each video channel gets one :class:`VideoDecoder` that is fed **every** packet in file
order as the reader meets it (the decoding is FFmpeg's, through PyAV; writing an H.264/H.265/VP9/AV1 decoder is not
an option), and each :class:`~calibbev.data.mcap_decode.ImageMessage` keeps its own decoded picture (a YUV
``av.VideoFrame``, 1.5 bytes a pixel for 4:2:0) until the synchroniser keeps or drops it. RGB conversion stays lazy
(``ImageMessage.to_rgb``), as for still images.

Pictures are matched to their packets by a sequence number passed through the decoder as the packet's ``pts``, so a
stream with B-frames (pictures returned in presentation order, after a delay) still gives each message its own
picture. A picture asked for before the decoder has returned it (a B-frame stream read to its end, or a consumer
ahead of the reader) drains the decoder; decoding then resumes at the next keyframe.

What cannot be decoded is a :class:`~calibbev.data.mcap_decode.MessageDecodeError` naming the topic: a packet FFmpeg
refuses, a picture decoded before the stream's first keyframe (a log cut mid-GOP, or read from a window's start:
FFmpeg conceals the missing references, which would be a wrong image, not a noisy one), a packet that gave no
picture. A picture larger than :class:`McapLimits` allows is a ``LimitExceededError``.
"""

from __future__ import annotations

import weakref
from fractions import Fraction
from typing import Any, Protocol

import numpy as np

from calibbev.errors import BadInputError, LimitExceededError, MessageDecodeError, UnsupportedFormatError


class McapLimits(Protocol):
    """The image-size part of :class:`calibbev.data.mcap_decode.McapLimits` (this module sits below that one)."""

    max_image_width: int
    max_image_height: int


class ImageMessage(Protocol):
    """What a decoder needs of :class:`calibbev.data.mcap_decode.ImageMessage`: the packet, and where its picture
    (or why there is none) and size go."""

    data: bytes | bytearray | memoryview
    width: int
    height: int
    video: Any
    frame: Any
    video_error: str | None

#: ``CompressedVideo.format`` -> FFmpeg decoders to try, in order (the first one PyAV's FFmpeg build has is used).
#: Each must flag its keyframes on the pictures it returns (libvpx's VP9 wrapper does not, FFmpeg's own does) and
#: return a picture per packet (dav1d with a frame delay of 1). FFmpeg's native ``av1`` decodes only on hardware.
VIDEO_DECODERS: dict[str, tuple[str, ...]] = {
    "h264": ("h264",),
    "h265": ("hevc",),
    "hevc": ("hevc",),
    "vp9": ("vp9",),
    "av1": ("libdav1d",),
}
_DECODER_OPTIONS: dict[str, dict[str, str]] = {"libdav1d": {"max_frame_delay": "1"}}
#: A packet this many packets older than the latest picture out will give none (a packet of parameter sets alone,
#: which some recorders write as a message of its own): H.264/H.265 reorder by at most 16 pictures.
_MAX_DELAY = 16
#: Video formats the writer can record -> (FFmpeg encoder, its options): each returns every picture at once as one
#: packet, with no B-frames (SVT-AV1 holds pictures back, so AV1 is read but not written).
VIDEO_ENCODERS: dict[str, tuple[str, dict[str, str]]] = {
    "h264": ("libx264", {"tune": "zerolatency", "preset": "veryfast"}),
    "h265": ("libx265", {"tune": "zerolatency", "preset": "veryfast", "x265-params": "bframes=0:log-level=error"}),
    "vp9": ("libvpx-vp9", {"deadline": "realtime", "lag-in-frames": "0", "cpu-used": "8"}),
}
_CRF = {"h264": 18, "h265": 20, "vp9": 24}  # visually near-lossless for each codec's scale


def _av() -> Any:
    try:
        import av
    except ImportError:  # pragma: no cover - av is a dependency; a trimmed install refuses with the fix
        raise UnsupportedFormatError("video topics need PyAV (pip install av)") from None
    return av


def carries_picture(fmt: str, data: bytes) -> bool:
    """Whether an H.264 / H.265 packet (Annex B) holds a coded slice, not only parameter sets, SEI, delimiters or
    end-of-sequence units; True for other formats and for data without start codes (nothing to tell by)."""
    if fmt not in ("h264", "h265", "hevc"):
        return True
    types = [data[i + 3] for i in range(len(data) - 3) if data[i:i + 3] == b"\x00\x00\x01"]
    if not types:
        return True
    if fmt == "h264":
        return any(1 <= (t & 0x1F) <= 5 for t in types)  # non-IDR and IDR slices (and their partitions)
    return any(((t >> 1) & 0x3F) < 32 for t in types)  # H.265 VCL units are types 0-31


def video_format(fmt: str) -> str | None:
    """The normalised video format of a ``CompressedVideo.format`` string (``"H.264"`` -> ``"h264"``), or None."""
    f = fmt.strip().lower().replace(".", "").replace("-", "")
    return {"avc": "h264", "x264": "h264", "x265": "h265"}.get(f, f) if f else None


class VideoDecoder:
    """One video channel's decoder: fed every packet in file order (:meth:`push`), it hands each message its picture.

    ``topic`` names the channel in errors; ``fmt`` is a key of :data:`VIDEO_DECODERS`.
    """

    def __init__(self, topic: str, fmt: str, limits: McapLimits) -> None:
        av = _av()
        names = [n for n in VIDEO_DECODERS.get(fmt, ()) if n in av.codecs_available]
        if fmt not in VIDEO_DECODERS:
            raise UnsupportedFormatError(f"video on {topic}: format {fmt!r} is not supported "
                                         f"({', '.join(sorted(VIDEO_DECODERS))})")
        if not names:
            raise UnsupportedFormatError(f"video on {topic}: PyAV's FFmpeg has no {fmt} decoder "
                                         f"(looked for {', '.join(VIDEO_DECODERS[fmt])})")
        self.topic, self.fmt, self.limits, self._codec = topic, fmt, limits, names[0]
        self._ctx: Any = None
        self._seq = 0
        self._latest = 0  # the highest sequence number the decoder has returned a picture for
        self._keyed = False  # a keyframe has come out since the decoder (re)started or a packet was damaged
        self._unkeyed_why = ""
        self._waiting: dict[int, weakref.ref[ImageMessage]] = {}
        self._restart("before the stream's first keyframe (the log starts mid-GOP, or was read from a window's "
                      "start)")

    def _restart(self, why: str) -> None:
        av = _av()
        self._ctx = av.CodecContext.create(self._codec, "r")
        self._ctx.options = dict(_DECODER_OPTIONS.get(self._codec, {}))
        # one picture out per packet in: frame threading would hold pictures back by its thread count
        self._ctx.thread_type = "SLICE"
        self._damaged(why)

    def push(self, msg: ImageMessage) -> None:
        """Decode ``msg.data`` (one packet); pictures that come out go to the messages they belong to. Raises
        :class:`MessageDecodeError` when FFmpeg refuses the packet or when the picture is known to be unusable now."""
        av = _av()
        self._seq += 1
        msg.video = self
        pkt = av.Packet(bytes(msg.data))
        pkt.pts = pkt.dts = self._seq
        pkt.time_base = Fraction(1, 1)
        self._waiting[self._seq] = weakref.ref(msg)
        try:
            frames = self._ctx.decode(pkt)
        except av.error.FFmpegError as exc:
            self._waiting.pop(self._seq, None)
            hint = "" if self._keyed else "; no keyframe decoded yet: a stream decodes from its keyframes"
            if carries_picture(self.fmt, bytes(msg.data)):  # (a unit without a slice loses no picture)
                self._damaged("after a packet the decoder refused")
            raise MessageDecodeError(f"video on {self.topic}: FFmpeg's {self._codec} decoder refused a "
                                     f"{len(msg.data)}-byte packet ({exc}){hint}") from None
        self._deliver(frames)
        if msg.video_error is not None:
            raise MessageDecodeError(msg.video_error)

    def _damaged(self, why: str) -> None:
        """Pictures after a damaged packet reference it (until the next keyframe): they are refused too."""
        self._keyed, self._unkeyed_why = False, why

    def _deliver(self, frames: list[Any]) -> None:
        for fr in frames:
            if fr.is_corrupt:  # FFmpeg concealed part of it (a truncated packet, a missing reference)
                self._damaged("after a picture FFmpeg decoded as corrupt")
            elif fr.key_frame:
                self._keyed = True
            ref = self._waiting.pop(int(fr.pts) if fr.pts is not None else -1, None)
            m = None if ref is None else ref()
            if m is None:  # dropped already (or a picture without our sequence number)
                continue
            if fr.width > self.limits.max_image_width or fr.height > self.limits.max_image_height:
                raise LimitExceededError(
                    f"image on {self.topic} is {fr.width}x{fr.height}, over the limit of "
                    f"{self.limits.max_image_width}x{self.limits.max_image_height} "
                    "(McapLimits.max_image_width/max_image_height)",
                    detail={"topic": self.topic, "width": fr.width, "height": fr.height})
            m.width, m.height = fr.width, fr.height
            if fr.is_corrupt:
                m.video_error = f"video on {self.topic}: FFmpeg decoded this picture as corrupt"
            elif not self._keyed:
                m.video_error = (f"video on {self.topic}: picture decoded {self._unkeyed_why}; until the next "
                                 "keyframe the decoder conceals what it lacks, so the picture is not the camera's")
            else:
                m.frame = fr
        self._latest = max([self._latest, *(int(fr.pts) for fr in frames if fr.pts is not None)])
        for seq in [q for q in self._waiting if q < self._latest - _MAX_DELAY]:
            m = self._waiting.pop(seq)()
            if m is not None and m.frame is None and m.video_error is None:
                m.video_error = (f"video on {self.topic}: the decoder returned no picture for this packet (one of "
                                 "parameter sets alone, or one it skipped)")

    def drain(self) -> None:
        """Return every picture the decoder holds back, then start again (from the next keyframe)."""
        av = _av()
        try:
            frames = self._ctx.decode(None)
        except av.error.FFmpegError:
            frames = []
        self._deliver(frames)
        for ref in self._waiting.values():
            m = ref()
            if m is not None and m.frame is None and m.video_error is None:
                m.video_error = f"video on {self.topic}: the decoder returned no picture for this packet"
        self._waiting.clear()
        self._restart("after the decoder was drained (a picture was asked for before it came out)")

    def rgb(self, msg: ImageMessage) -> np.ndarray:
        """``(H, W, 3) uint8`` RGB of ``msg``'s picture (draining the decoder when it still holds it back)."""
        if msg.frame is None and msg.video_error is None:
            self.drain()
        if msg.video_error is not None:
            raise MessageDecodeError(msg.video_error)
        return np.ascontiguousarray(msg.frame.to_ndarray(format="rgb24"))


class VideoEncoder:
    """Encodes one camera's images as a video stream for the MCAP writer: one packet per image, no B-frames
    (:data:`VIDEO_ENCODERS`), a keyframe every ``keyframe_interval`` images, as camera encoders record. ``crf``
    (quality; lower is better) defaults to a near-lossless value per codec."""

    def __init__(self, topic: str, fmt: str = "h264", *, keyframe_interval: int = 30, crf: int | None = None) -> None:
        if fmt not in VIDEO_ENCODERS:
            raise BadInputError(f"video format {fmt!r} cannot be written (writable: {', '.join(VIDEO_ENCODERS)})")
        if keyframe_interval < 1:
            raise BadInputError(f"keyframe_interval must be >= 1, got {keyframe_interval}")
        self.topic, self.fmt, self.keyframe_interval = topic, fmt, int(keyframe_interval)
        self.crf = int(_CRF[fmt] if crf is None else crf)
        self._ctx: Any = None
        self._size: tuple[int, int] | None = None
        self._n = 0

    def encode(self, rgb: np.ndarray) -> bytes:
        """``(H, W, 3) uint8`` RGB -> one packet (Annex B; a keyframe carries its parameter sets)."""
        av = _av()
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise BadInputError(f"video on {self.topic}: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        if self._size is None:
            codec, options = VIDEO_ENCODERS[self.fmt]
            ctx = av.CodecContext.create(codec, "w")
            # 4:2:0 halves the chroma both ways and needs an even size; an odd one (KITTI's 1242x375) is stored 4:4:4
            ctx.width, ctx.height, ctx.pix_fmt = w, h, "yuv444p" if w % 2 or h % 2 else "yuv420p"
            ctx.time_base = Fraction(1, 1000)
            ctx.gop_size = self.keyframe_interval
            ctx.max_b_frames = 0
            ctx.options = {**options, "crf": str(self.crf)}
            if self.fmt == "vp9":
                ctx.options["b"] = "0"  # constant quality: crf alone, no bitrate target
            self._ctx, self._size = ctx, (w, h)
        elif (w, h) != self._size:
            raise BadInputError(f"video on {self.topic}: image is {w}x{h}, the stream is {self._size[0]}x"
                                f"{self._size[1]}")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self._n
        self._n += 1
        packets = self._ctx.encode(frame)
        if len(packets) != 1:  # zerolatency returns each picture at once; anything else would break the message map
            raise BadInputError(f"video on {self.topic}: the {VIDEO_ENCODERS[self.fmt][0]} encoder returned "
                                f"{len(packets)} packets for one image")
        return bytes(packets[0])


__all__ = ["VIDEO_DECODERS", "VIDEO_ENCODERS", "VideoDecoder", "VideoEncoder", "carries_picture", "video_format"]
