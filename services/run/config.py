"""The run service's settings: the [run] section of the bench config."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from ...shared.config import Section


class RunConfig(Section):
    SECTION: ClassVar[str] = "run"

    runs_dir: str = "runs"  # the run logs and the queue's file, beside the bench config
    history: int = Field(200, ge=1, le=100000)  # finished runs the queue's file keeps (their logs stay)
    # Before a run, the tracked deck against what the bench can see of itself (a simulated bench's truth):
    # tips exactly, every well's volume within this share (or 10 uL) of the truth.
    world_tolerance: float = Field(0.05, gt=0, le=1)
