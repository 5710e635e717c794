"""Training on the simulator and real frames together: :class:`MixedFrames`, a frame dataset whose draws are the
simulator's frames and, for a given share of them, real frames with a calibration.

A real frame with its dataset's calibration is a labelled sample for any perturbation of that extrinsic (as the
paper trains on KITTI): the trainer perturbs each draw afresh, so a few dozen real frames give many samples. The
real sets are few and small, so they are cycled: one epoch holds every simulator frame once and
``round(share / (1 - share) * len(base))`` real draws (at least every real frame once), taken in turn from the real
frames of all sets. Hold real sets out **by set**, not by frame: a set's frames share a rig, a place and a day, so a
frame of the same set says little about the next rig (docs/MODEL_CARD.md, "Sim-to-real").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from calibbev.data.frame import Frame
from calibbev.data.specs import ConcatFrames, FrameDataset
from calibbev.errors import BadInputError

#: ``frame.meta`` key naming where a mixed draw came from: "base" or the index of its real set.
SOURCE_KEY = "mixture_source"


def real_draws(n_base: int, n_real: int, share: float) -> int:
    """Real draws per epoch so that they are ``share`` of it: ``round(share / (1 - share) * n_base)``, and at least
    ``n_real`` (every real frame once)."""
    if not 0.0 < share < 1.0:
        raise BadInputError(f"the real share must be in (0, 1), got {share}")
    if n_base < 0 or n_real < 1:
        raise BadInputError(f"a mixture needs real frames (got {n_real}) and a base count >= 0 (got {n_base})")
    return max(n_real, round(share / (1.0 - share) * n_base))


class MixedFrames:
    """``base`` (the simulator's frames) then the frames of ``real`` (each with ``gt_rig`` set) cycled to ``share``
    of the draws. ``len`` is one epoch; index ``i < len(base)`` is ``base[i]``, the rest cycle through the real
    frames in order (every real frame is drawn as often as any other, whatever set it belongs to)."""

    def __init__(self, base: FrameDataset, real: Sequence[FrameDataset], share: float) -> None:
        if not real:
            raise BadInputError("MixedFrames needs at least one real set")
        self.base = base
        self.rig = base.rig
        self._real = ConcatFrames(list(real))
        self._set_starts = np.cumsum([0] + [len(r) for r in real[:-1]])  # each real set's first index in _real
        self.n_base = len(base)
        self.n_real = real_draws(self.n_base, len(self._real), share)

    def __len__(self) -> int:
        return self.n_base + self.n_real

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range ({len(self)})")
        if i < self.n_base:
            frame = self.base[i]
            frame.meta[SOURCE_KEY] = "base"
            return frame
        j = (i - self.n_base) % len(self._real)
        frame = self._real[j]
        frame.meta[SOURCE_KEY] = int(np.searchsorted(self._set_starts, j, side="right")) - 1
        if frame.gt_rig is None:
            raise BadInputError(f"real frame {j} of the mixture has no calibration (gt_rig); it cannot be a label")
        return frame


__all__ = ["SOURCE_KEY", "MixedFrames", "real_draws"]
