"""A base for source classes that wrap a sequence reader (see ``semslam_register_sources``)."""

from __future__ import annotations

from typing import Any

from semslam.types import Frame


class SequenceSource:
    """A source whose frames come from a sequence object: ``len(seq)``, ``seq.frame(i)``,
    ``seq.intrinsics``, ``seq.description`` and, if it holds files open, ``seq.close()``.

    Subclasses set ``name``, implement ``can_open`` and call :meth:`wrap` in ``__init__``.
    """

    name = ""

    def wrap(self, seq: Any) -> None:
        self.seq = seq
        self.intrinsics = seq.intrinsics
        self.description = seq.description

    def __len__(self) -> int:
        return len(self.seq)

    def frame(self, i: int) -> Frame:
        return self.seq.frame(i)

    def close(self) -> None:
        close = getattr(self.seq, "close", None)
        if close is not None:
            close()
